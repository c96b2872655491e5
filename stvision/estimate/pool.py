"""Smoothing many targets: worker processes within a memory budget, pooled noise scale.

:func:`smooth_targets` runs :func:`stvision.estimate.smooth` once per target of an
offline extraction (all targets of a record share one time base):

- **Worker processes**: one per core, at most one per target, and no more than fit in
  3/4 of the available memory (:func:`workers_fitting_memory`, from the measured peak
  memory per target :data:`SMOOTH_BYTES_FIXED` + :data:`SMOOTH_BYTES_PER_SAMPLE` per
  sample). Each worker runs one BLAS thread (:func:`one_blas_thread`): the smoother's
  small matrix products gain nothing from BLAS threads, and N processes x N threads
  oversubscribe the cores (28 targets took 11 s in 2 processes against 7 s with one
  thread each).
- **Pooled tracker calibration**: the trackers' covariances rank observations well but
  are not calibrated in absolute terms (x0.1-x0.4 of the true error on synthetic
  truth). Unless told to trust them they are relative weights whose scale the estimator
  fits per axis by maximum likelihood. That scale is one number for the tracker and the
  scene, so it is pooled (median over all axes of all targets); an axis whose own fit
  strays from the pool by more than x3 has explained motion as noise (a short or
  under-sampled record) and is refitted with the pooled scale.
- **Diagnostics once for all targets**: the axes whose fitted bandwidth hit the top of
  its search range are named in one WARNING (:func:`report_search_edges`).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from stvision.estimate.offline import smooth

__all__ = [
    "SMOOTH_BYTES_FIXED",
    "SMOOTH_BYTES_PER_SAMPLE",
    "available_memory_bytes",
    "workers_fitting_memory",
    "one_blas_thread",
    "smooth_many",
    "report_search_edges",
    "smooth_targets",
]

log = logging.getLogger(__name__)

#: Peak memory of the smoother for one target (both axes): a fixed part and a part per
#: sample, fitted with a margin to measurements of the process' maximum resident set
#: (30 000 samples: 0.14 GB; an hour at 120 frames/s, 432 000 samples: 0.31 GB, of which
#: 0.13 GB interpreter, numpy/scipy and inputs; the smoother keeps no per-step covariance).
SMOOTH_BYTES_FIXED = 140e6
SMOOTH_BYTES_PER_SAMPLE = 450.0

#: A target's smoother inputs: positions (N, 2) with NaN where unused, standard
#: deviations (N, 2) or None (unusable: the estimator fits the noise), samples used (N,).
TargetInputs = tuple[np.ndarray, np.ndarray | None, np.ndarray]


def one_blas_thread() -> None:
    """Worker initializer: a single BLAS thread in this process (see module docstring)."""
    import scipy.linalg  # noqa: F401 - load scipy's own BLAS first: only loaded ones are limited
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


def available_memory_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (Linux), else None."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def workers_fitting_memory(n_samples: int, available: int | None = None) -> int:
    """How many targets may be smoothed at once within 3/4 of the available memory (>= 1).

    ``available`` (bytes) defaults to :func:`available_memory_bytes`; unknown: no limit.
    """
    avail = available_memory_bytes() if available is None else available
    if avail is None:
        return 1 << 30
    need = SMOOTH_BYTES_FIXED + max(1, n_samples) * SMOOTH_BYTES_PER_SAMPLE
    n = int(0.75 * avail // need)
    if n < 1:
        log.warning(
            "smoothing %d samples needs about %.1f GB per target, more than the %.1f GB "
            "available; it may swap",
            n_samples,
            need / 1e9,
            avail / 1e9,
        )
    return max(1, n)


def _smooth_one(args: tuple[Any, ...]) -> Any:
    t_s, z, sig, ok, kw = args
    try:
        return smooth(t_s, z, sig, ok, **kw)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return exc


def smooth_many(
    t_s: np.ndarray,
    inputs: Mapping[int, TargetInputs],
    jobs: Mapping[int, dict[str, Any]],
    workers: int | None,
) -> dict[int, Any]:
    """:func:`~stvision.estimate.smooth` for each target of ``jobs`` (keyword arguments by
    target index), in worker processes when there are several targets and cores.

    A target whose smoother fails is logged and left out of the result.
    """
    keys = list(jobs)
    work = [(t_s, *inputs[j], jobs[j]) for j in keys]
    n = min(len(keys), workers if workers is not None else (os.cpu_count() or 1))
    n = min(n, workers_fitting_memory(len(t_s)))
    if n > 1:
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(
            max_workers=n, mp_context=ctx, initializer=one_blas_thread
        ) as pool:
            got = list(pool.map(_smooth_one, work))
    else:
        got = [_smooth_one(w) for w in work]
    out: dict[int, Any] = {}
    for j, r in zip(keys, got, strict=True):
        if isinstance(r, Exception):
            log.warning("estimator failed for target %d: %s", j, r)
        else:
            out[j] = r
    return out


def report_search_edges(results: Mapping[int, Any], names: Sequence[str] | None) -> None:
    """One WARNING for all target axes whose fitted bandwidth hit the top of its range."""
    hit: list[str] = []
    bw: list[float] = []
    for j, res in sorted(results.items()):
        se = getattr(res, "search_edge", None)
        edge = np.atleast_1d(np.asarray("" if se is None else se, dtype=object))
        band = np.atleast_1d(np.asarray(res.bandwidth_hz, dtype=float))
        for d in range(edge.size):
            if edge[d] == "high":
                name = names[j] if names is not None and j < len(names) else f"target {j}"
                hit.append(f"{name}.{'xy'[d] if edge.size == 2 else d}")
                bw.append(float(band[d if band.size > d else 0]))
    if not hit:
        return
    listed = ", ".join(hit[:6]) + (f" and {len(hit) - 6} more" if len(hit) > 6 else "")
    log.warning(
        "estimator: for %d of %d target axes (%s) the fitted bandwidth is at the top of its "
        "search range (%.3g-%.3g Hz): velocity and acceleration there are hardly smoothed; "
        "the motion is not resolved by the frame rate, or the tracker's noise is under-stated",
        len(hit),
        2 * len(results),
        listed,
        min(bw),
        max(bw),
    )


def _target_inputs(
    z_mm: np.ndarray, cov_mm2: np.ndarray, valid: np.ndarray
) -> dict[int, TargetInputs]:
    """The smoother's inputs of every target with at least 4 usable samples."""
    inputs: dict[int, TargetInputs] = {}
    for j in range(valid.shape[1]):
        ok = valid[:, j] & np.all(np.isfinite(z_mm[:, j]), axis=1)
        if np.count_nonzero(ok) < 4:
            continue
        z = np.where(ok[:, None], z_mm[:, j], np.nan)
        with np.errstate(invalid="ignore"):
            sig = np.sqrt(np.stack([cov_mm2[:, j, 0, 0], cov_mm2[:, j, 1, 1]], axis=1))
        usable = bool(np.all(np.isfinite(sig[ok])) and np.all(sig[ok] > 0))
        inputs[j] = (z, sig if usable else None, ok)
    return inputs


def _stray_refits(
    results: Mapping[int, Any], inputs: Mapping[int, TargetInputs], kwargs: Mapping[str, Any]
) -> dict[int, dict[str, Any]]:
    """Smoother arguments of the targets to refit with the pooled noise scale."""
    fitted = [
        np.atleast_1d(np.asarray(r.sigma_scale, float))
        for j, r in results.items()
        if inputs[j][1] is not None
    ]
    scales = np.concatenate(fitted) if fitted else np.zeros(0)
    scales = scales[np.isfinite(scales) & (scales > 0)]
    if not scales.size:
        return {}
    pooled = float(np.median(scales))
    redo: dict[int, dict[str, Any]] = {}
    for j, r in results.items():
        own = np.atleast_1d(np.asarray(r.sigma_scale, float))
        if inputs[j][1] is None or not np.any(np.abs(np.log(own / pooled)) > np.log(3.0)):
            continue
        log.info(
            "target %d: noise fit x%s strays from the pooled tracker calibration x%.2f: "
            "refitted with it",
            j,
            np.round(own, 2),
            pooled,
        )
        redo[j] = {"report": False, **kwargs, "sigma_scale": pooled}
    return redo


def smooth_targets(
    t_s: np.ndarray,
    z_mm: np.ndarray,
    cov_mm2: np.ndarray,
    valid: np.ndarray,
    *,
    trust_sigma: bool = False,
    workers: int | None = None,
    names: Sequence[str] | None = None,
    **kwargs: Any,
) -> tuple[dict[int, Any], dict[int, np.ndarray]]:
    """Smooth every target with at least 4 usable samples (see module docstring).

    Parameters
    ----------
    t_s : (N,), z_mm : (N, T, 2), cov_mm2 : (N, T, 2, 2), valid : (N, T)
    trust_sigma : bool
        Pass the tracker's standard deviations as absolute measurement noise (no fitted,
        no pooled scale).
    workers : int, optional
        Worker processes (default: one per core; 1: in this process).
    names : sequence of str, optional
        The T targets' names, for the diagnostics.
    **kwargs
        Passed to :func:`~stvision.estimate.smooth`; a ``sigma_scale`` given here is not
        pooled.

    Returns
    -------
    results : dict
        :func:`~stvision.estimate.smooth`'s result by target index.
    used : dict
        The samples (N,) each smoothed target was fitted to, by target index.
    """
    inputs = _target_inputs(z_mm, cov_mm2, valid)
    scale = kwargs.get("sigma_scale", 1.0 if trust_sigma else "auto")
    jobs = {
        j: {
            "report": False,
            **kwargs,
            "sigma_scale": scale if inputs[j][1] is not None else "auto",
        }
        for j in inputs
    }
    results = smooth_many(t_s, inputs, jobs, workers)
    if "sigma_scale" not in kwargs and not trust_sigma:
        redo = _stray_refits(results, inputs, kwargs)
        results.update(smooth_many(t_s, inputs, redo, workers))
    report_search_edges(results, names)
    for j, res in results.items():
        log.info(
            "target %d: tracker sigma calibration x%s, motion on axes %s",
            j,
            np.round(np.atleast_1d(res.sigma_scale), 2),
            np.atleast_1d(res.has_signal),
        )
    return results, {j: inputs[j][2] for j in results}
