"""Smoothing many targets: worker processes within a memory budget, checks reported.

:func:`smooth_targets` runs :func:`stvision.estimate.smooth` once per target of an
offline extraction (all targets of a record share one time base):

- **Worker processes**: one per core, at most one per target, and no more than fit in
  3/4 of the available memory (:func:`workers_fitting_memory`, from the measured peak
  memory per target :data:`SMOOTH_BYTES_FIXED` + :data:`SMOOTH_BYTES_PER_SAMPLE` per
  sample). Each worker runs one BLAS thread (:func:`one_blas_thread`): the smoother's
  small matrix products gain nothing from BLAS threads, and N processes x N threads
  oversubscribe the cores (28 targets took 11 s in 2 processes against 7 s with one
  thread each).
- **Noise from each target's own data**: the trackers' covariances rank observations
  well but are not calibrated in absolute terms, and the error of a compressed video is
  not the tracker's at all (correlated, frame-type dependent). Each target's noise is
  fitted from its own measurements (:func:`~stvision.estimate.smooth` with
  ``sigma_scale="auto"``: the covariances as relative weights, their scale, and a
  correlated or periodic part where the innovations call for one, by maximum
  likelihood), never pooled over targets: targets differ in size, blur and position in
  the image, and a common scale makes some of them wrong (on compressed video a pooled
  scale set one floor's acceleration error to 11 % where its own fit gives 0.7 %).
- **Diagnostics once for all targets**: the axes whose fitted bandwidth hit the top of
  its search range are named in one WARNING (:func:`report_search_edges`); every axis
  that failed its self-checks is named with the reason and what its output is instead
  (:func:`report_checks`, :func:`target_checks`).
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
    "describe_fallback",
    "workers_fitting_memory",
    "one_blas_thread",
    "smooth_many",
    "report_checks",
    "report_search_edges",
    "smooth_targets",
    "target_checks",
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
    if n > 1 and not mp.current_process().daemon:  # (a daemon, e.g. a Dask worker, has none)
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


def _untracked(tracked: np.ndarray | None, j: int, d: int) -> bool:
    """Axis ``d`` of target ``j`` is not tracked (``tracked`` (T, D) bool, None: all are)."""
    return tracked is not None and not bool(np.asarray(tracked)[j, d])


def report_search_edges(
    results: Mapping[int, Any], names: Sequence[str] | None, tracked: np.ndarray | None = None
) -> None:
    """One WARNING for all target axes whose fitted bandwidth hit the top of its range
    (the axes ``tracked`` (T, D) marks False left out)."""
    hit: list[str] = []
    bw: list[float] = []
    for j, res in sorted(results.items()):
        se = getattr(res, "search_edge", None)
        edge = np.atleast_1d(np.asarray("" if se is None else se, dtype=object))
        band = np.atleast_1d(np.asarray(res.bandwidth_hz, dtype=float))
        for d in range(edge.size):
            if edge[d] == "high" and not _untracked(tracked, j, d):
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
        sum(not _untracked(tracked, j, d) for j in results for d in range(2)),
        listed,
        min(bw),
        max(bw),
    )


def _axis_label(names: Sequence[str] | None, j: int, d: int, n_axes: int) -> str:
    name = names[j] if names is not None and j < len(names) else f"target {j}"
    return f"{name}.{'xy'[d] if n_axes == 2 else d}"


def target_checks(results: Mapping[int, Any]) -> dict[int, list[dict[str, Any]]]:
    """Per target index, per axis: the self-checks (:meth:`AxisChecks.axis`) with the
    fitted noise (``model``, ``bandwidth_hz``, ``sigma_scale``, ``noise``: the measurement
    noise model in words) as plain numbers and strings (for a summary or metadata).

    An axis without checks (not run) has ``passed`` None and ``reason`` "not checked".
    """
    out: dict[int, list[dict[str, Any]]] = {}
    for j, res in sorted(results.items()):
        bw = np.atleast_1d(np.asarray(res.bandwidth_hz, dtype=float))
        scale = np.atleast_1d(np.asarray(res.sigma_scale, dtype=float))
        D = np.asarray(res.x_mm).reshape(len(res.t_s), -1).shape[1]
        axes = []
        for d in range(D):
            if res.checks is not None:
                rec = res.checks.axis(d)
            else:
                rec = {"passed": None, "reason": "not checked", "fallback": "", "warning": ""}
            rec["model"] = str(res.model)
            rec["bandwidth_hz"] = float(bw[d if bw.size > d else 0])
            rec["sigma_scale"] = float(scale[d if scale.size > d else 0])
            rec["noise"] = "white" if res.noise is None else res.noise.describe(d)
            axes.append(rec)
        out[j] = axes
    return out


def report_checks(
    results: Mapping[int, Any], names: Sequence[str] | None, tracked: np.ndarray | None = None
) -> None:
    """One WARNING naming every target axis that failed its self-checks (each with the
    reason and what its output is instead); one INFO per axis with a finding that leaves
    its estimate in place. The axes ``tracked`` (T, D) marks False are left out."""
    failed: list[str] = []
    n_axes = 0
    for j, axes in target_checks(results).items():
        for d, rec in enumerate(axes):
            if _untracked(tracked, j, d):
                continue
            n_axes += 1
            label = _axis_label(names, j, d, len(axes))
            if rec["passed"] is False:
                failed.append(f"{label}: {rec['reason']}; {describe_fallback(rec['fallback'])}")
            if rec["warning"]:
                log.info("estimator: %s: %s", label, rec["warning"])
    if failed:
        log.warning(
            "estimator: %d of %d target axes fail their self-checks:\n  %s",
            len(failed),
            n_axes,
            "\n  ".join(failed),
        )


def describe_fallback(fallback: str) -> str:
    """What the output of an axis is, in words (:attr:`AxisChecks.fallback`)."""
    return {
        "": "the estimate is kept (flagged invalid)",
        "measured": "output is the measured positions, velocity and acceleration from "
        "central differences",
        "measured, no derivatives": "output is the measured positions; velocity and "
        "acceleration empty (the motion is not resolved by the frame rate)",
    }.get(fallback, fallback)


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


def smooth_targets(
    t_s: np.ndarray,
    z_mm: np.ndarray,
    cov_mm2: np.ndarray,
    valid: np.ndarray,
    *,
    trust_sigma: bool = False,
    workers: int | None = None,
    names: Sequence[str] | None = None,
    tracked: np.ndarray | None = None,
    **kwargs: Any,
) -> tuple[dict[int, Any], dict[int, np.ndarray]]:
    """Smooth every target with at least 4 usable samples (see module docstring).

    Parameters
    ----------
    t_s : (N,), z_mm : (N, T, 2), cov_mm2 : (N, T, 2, 2), valid : (N, T)
    trust_sigma : bool
        Pass the tracker's standard deviations as absolute measurement noise (no fitted
        scale).
    workers : int, optional
        Worker processes (default: one per core; 1: in this process).
    names : sequence of str, optional
        The T targets' names, for the diagnostics.
    tracked : (T, 2) bool, optional
        The axes each target is tracked along (default all): the others are left out of
        the diagnostics.
    **kwargs
        Passed to :func:`~stvision.estimate.smooth`.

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
    report_search_edges(results, names, tracked)
    report_checks(results, names, tracked)
    for j, res in results.items():
        log.info(
            "target %d: tracker sigma calibration x%s, motion on axes %s",
            j,
            np.round(np.atleast_1d(res.sigma_scale), 2),
            np.atleast_1d(res.has_signal),
        )
    return results, {j: inputs[j][2] for j in results}
