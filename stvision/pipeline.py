"""The measurement pipeline: source -> tracker -> geometry -> estimator -> sinks.

One set of stages serves both modes:

Offline (:func:`run_offline`, ``stvision extract``)
    1. Track every frame as it streams from the source; only small per-frame arrays are
       kept (pixel centre, tag corners, covariance, quality, validity per target), never
       images, so memory grows by a few hundred bytes per frame.
    2. Geometry: the reference plane's pose from the reference tag averaged over the rest
       window (or the first ``pose_frames`` frames where it is seen), then every
       observation mapped to mm in one vectorised pass; displacement relative to each
       target's first valid position or its mean over the rest window.
    3. Estimation: the zero-lag RTS smoother of :mod:`stvision.estimate` per target
       (velocity, acceleration, uncertainty). Without the estimator velocity and
       acceleration are NaN (empty CSV cells), never faked.
    4. Sinks: one :class:`~stvision.records.Feedback` per frame to every sink.

    Ctrl-C during tracking stops the tracking; steps 2-4 then run on what was measured and
    :attr:`ExtractResult.interrupted` is set (the CLI exits 130). Sinks are closed in a
    ``finally`` (a valid CSV and MCAP even on a second Ctrl-C).

Live (:class:`LivePipeline`)
    Per frame: track, map (after the pose warm-up), displacement, an online (causal)
    estimator when one is given, publish to sinks. Latency accounting: every
    :class:`Feedback` carries the frame's ``t_capture_ns`` and its ``t_publish_ns``;
    :meth:`LivePipeline.latency_ms` summarises publish minus capture.

Validity in the output: a state is valid where the tracker measured the target *and* the
estimator's estimate is valid. Where a target was not measured but the smoother bridges a
short gap, the smoothed value is kept and flagged ``valid = False``; farther from a
measurement the values are NaN.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from stvision.camera import CameraModel
from stvision.errors import ConfigError, InputError
from stvision.geometry import PlaneMapper, check_resolution, rest_positions
from stvision.records import Feedback, Frame, Observation, PlanePoint, State
from stvision.stats import summary_ms
from stvision.targets import TargetsConfig

__all__ = [
    "ExtractOptions",
    "ExtractResult",
    "run_offline",
    "build_mapper",
    "estimate_arrays",
    "LivePipeline",
    "OnlineStage",
    "lost_spans",
]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- options
@dataclass
class ExtractOptions:
    """Options of an offline extraction.

    Attributes
    ----------
    rest : (t0_s, t1_s), optional
        Rest window: displacement relative to each target's mean position over it, and the
        reference pose averaged over it. None: relative to the first valid frame.
    pose_frames : int
        Without a rest window, frames (where the reference is seen) averaged for the pose.
    check_seen_s : float
        A target not seen at all within this many seconds from the start is an error.
    include_reference : bool
        Output the reference target too (its displacement is a stability check).
    estimate : bool
        Run the state estimator (velocity, acceleration, smoothing).
    positions : {"smoothed", "measured"}
        Report the estimator's zero-lag smoothed positions or the raw measured ones.
    estimator_kwargs : dict
        Passed to :func:`stvision.estimate.smooth` (e.g. ``model``, ``coast_s``).
    max_frames : int, optional
        Stop after this many frames.
    prefetch : int
        Frames decoded ahead in a background thread (0: decode in the calling thread).
    """

    rest: tuple[float, float] | None = None
    pose_frames: int = 30
    check_seen_s: float = 2.0
    include_reference: bool = True
    estimate: bool = True
    positions: str = "smoothed"
    estimator_kwargs: dict[str, Any] = field(default_factory=dict)
    max_frames: int | None = None
    prefetch: int = 4


# ---------------------------------------------------------------------------- prefetch
class _Prefetch:
    """Decode ahead in a thread (bounded queue: constant memory).

    OpenCV's decoder and the trackers release the GIL, so on two cores decoding overlaps
    tracking. ``decode_s`` accumulates the time spent producing frames.
    """

    _END = object()

    def __init__(self, source: Iterable[Frame], depth: int = 4) -> None:
        import queue
        import threading

        self._q: Any = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self.decode_s = 0.0
        self._err: BaseException | None = None
        self._it = iter(source)
        self._t = threading.Thread(target=self._run, name="stvision-decode", daemon=True)
        self._t.start()

    def _put(self, item: Any) -> bool:
        import queue

        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                t = time.perf_counter()
                try:
                    fr = next(self._it)
                except StopIteration:
                    break
                self.decode_s += time.perf_counter() - t
                if not self._put(fr):
                    return
        except BaseException as exc:  # handed to the consumer
            self._err = exc
        self._put(self._END)

    def __iter__(self) -> _Prefetch:
        return self

    def __next__(self) -> Frame:
        item = self._q.get()
        if item is self._END:
            if self._err is not None:
                raise self._err
            raise StopIteration
        return item

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=5.0)


# ---------------------------------------------------------------------------- storage
class _Store:
    """Growable per-frame arrays (doubling capacity): small per frame, no images."""

    def __init__(self, names: Sequence[str], corners: bool) -> None:
        self.names = list(names)
        self.col = {n: j for j, n in enumerate(self.names)}
        self.n = 0
        self._cap = 0
        self._has_corners = corners
        self._alloc(1024)

    def _alloc(self, cap: int) -> None:
        T = len(self.names)
        new = {
            "frame": np.zeros(cap, np.int64),
            "t_s": np.zeros(cap, np.float64),
            "t_capture_ns": np.zeros(cap, np.int64),
            "uv": np.full((cap, T, 2), np.nan),
            "cov": np.full((cap, T, 3), np.nan, np.float32),  # cuu, cuv, cvv
            "quality": np.full((cap, T), np.nan, np.float32),
            "valid": np.zeros((cap, T), bool),
        }
        if self._has_corners:
            new["corners"] = np.full((cap, T, 4, 2), np.nan)
        for k, a in new.items():
            if self._cap:
                a[: self.n] = getattr(self, k)[: self.n]
            setattr(self, k, a)
        self._cap = cap

    def append(self, frame: Frame, observations: Iterable[Observation]) -> None:
        if self.n == self._cap:
            self._alloc(2 * self._cap)
        i = self.n
        self.frame[i] = frame.index
        self.t_s[i] = frame.t_s
        self.t_capture_ns[i] = frame.t_capture_ns
        for o in observations:
            j = self.col.get(o.target)
            if j is None:
                continue
            ok = bool(o.valid) and math.isfinite(o.u_px) and math.isfinite(o.v_px)
            self.valid[i, j] = ok
            self.quality[i, j] = o.quality
            if not ok:
                continue
            self.uv[i, j] = (o.u_px, o.v_px)
            c = np.asarray(o.cov_px2, dtype=np.float64).reshape(2, 2)
            self.cov[i, j] = (c[0, 0], c[0, 1], c[1, 1])
            if self._has_corners and o.corners_px is not None:
                self.corners[i, j] = np.asarray(o.corners_px, dtype=np.float64).reshape(4, 2)
        self.n += 1

    def view(self, key: str) -> np.ndarray:
        return getattr(self, key)[: self.n]

    def cov_full(self) -> np.ndarray:
        c = self.view("cov").astype(np.float64)
        out = np.empty(c.shape[:2] + (2, 2))
        out[..., 0, 0] = c[..., 0]
        out[..., 0, 1] = out[..., 1, 0] = c[..., 1]
        out[..., 1, 1] = c[..., 2]
        return out

    def observation(self, i: int, j: int) -> Observation:
        name = self.names[j]
        ok = bool(self.valid[i, j])
        c = self.cov[i, j].astype(np.float64)
        cov = np.array([[c[0], c[1]], [c[1], c[2]]])
        corners = None
        if self._has_corners and np.all(np.isfinite(self.corners[i, j])):
            corners = self.corners[i, j].copy()
        u, v = self.uv[i, j]
        return Observation(
            int(self.frame[i]),
            float(self.t_s[i]),
            name,
            float(u),
            float(v),
            cov,
            corners,
            float(self.quality[i, j]),
            ok,
        )


# ---------------------------------------------------------------------------- result
def lost_spans(valid: np.ndarray) -> list[tuple[int, int]]:
    """Runs of ``False`` in ``valid`` as inclusive ``(first, last)`` sample indices."""
    v = np.asarray(valid, dtype=bool)
    if v.size == 0:
        return []
    d = np.diff(np.concatenate([[0], (~v).astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


@dataclass
class ExtractResult:
    """Everything an offline extraction measured (arrays over N frames and T targets).

    ``measured_mm`` is the measured displacement (NaN where not measured) and
    ``measured_cov_mm2`` its covariance; ``state`` holds the estimator's arrays
    ``x_mm, y_mm, vx_mm_s, vy_mm_s, ax_mm_s2, ay_mm_s2`` (N, T), ``std`` (N, T, 6) and
    ``valid`` (N, T) as reported.
    """

    names: list[str]
    frame: np.ndarray
    t_s: np.ndarray
    t_capture_ns: np.ndarray
    measured_mm: np.ndarray
    measured_cov_mm2: np.ndarray
    measured_valid: np.ndarray
    rest_mm: np.ndarray
    state: dict[str, np.ndarray]
    metadata: dict[str, str]
    timing_s: dict[str, float]
    interrupted: bool = False
    problems: list[str] = field(default_factory=list)
    estimated: bool = False
    source_name: str = ""
    _store: _Store | None = None

    @property
    def n_frames(self) -> int:
        return int(len(self.frame))

    def feedback(self, i: int, seq: int | None = None) -> Feedback:
        """The :class:`Feedback` of frame ``i`` (the states as reported)."""
        s = self.state
        states = {}
        for j, name in enumerate(self.names):
            states[name] = State(
                int(self.frame[i]),
                float(self.t_s[i]),
                name,
                float(s["x_mm"][i, j]),
                float(s["y_mm"][i, j]),
                float(s["vx_mm_s"][i, j]),
                float(s["vy_mm_s"][i, j]),
                float(s["ax_mm_s2"][i, j]),
                float(s["ay_mm_s2"][i, j]),
                s["std"][i, j].copy(),
                bool(s["valid"][i, j]),
            )
        return Feedback(
            i if seq is None else seq,
            int(self.frame[i]),
            float(self.t_s[i]),
            states,
            int(self.t_capture_ns[i]),
            0,
        )

    def observations(self, i: int) -> dict[str, Observation]:
        """The raw pixel observations of frame ``i`` by target name."""
        if self._store is None:
            return {}
        return {n: self._store.observation(i, j) for j, n in enumerate(self.names)}

    def summary(self) -> dict[str, Any]:
        """Frames, share tracked per target, lost spans (times), processing rates."""
        per: dict[str, Any] = {}
        t = self.t_s
        for j, name in enumerate(self.names):
            v = self.measured_valid[:, j]
            spans = [(float(t[a]), float(t[b]), b - a + 1) for a, b in lost_spans(v)]
            per[name] = {
                "tracked_share": float(np.mean(v)) if len(v) else 0.0,
                "lost_frames": int(np.count_nonzero(~v)),
                "lost_spans": spans,
            }
        tm = self.timing_s
        n = self.n_frames
        rate = {k: (n / tm[k] if tm.get(k) else float("nan")) for k in ("wall", "track", "decode")}
        return {
            "frames": n,
            "duration_s": float(t[-1] - t[0]) if n else 0.0,
            "targets": per,
            "rate_fps": rate,
            "interrupted": self.interrupted,
            "geometry": self.metadata.get("geometry_mode", ""),
            "estimated": self.estimated,
            "problems": list(self.problems),
        }

    def summary_text(self) -> str:
        """A few human-readable lines (printed by the CLI at the end)."""
        s = self.summary()
        r = s["rate_fps"]
        head = f"{self.source_name}: " if self.source_name else ""
        lines = [
            f"{head}{s['frames']} frames ({s['duration_s']:.2f} s), geometry: {s['geometry']}, "
            f"velocity/acceleration: {'estimated' if s['estimated'] else 'not estimated'}"
            + (" [INTERRUPTED: partial result]" if s["interrupted"] else ""),
            f"  rate: {r['wall']:.1f} frames/s end to end, tracking {r['track']:.1f} frames/s, "
            f"decode {r['decode']:.1f} frames/s",
        ]
        for name, d in s["targets"].items():
            spans = d["lost_spans"]
            txt = ", ".join(f"{a:.2f}-{b:.2f} s ({k} fr)" for a, b, k in spans[:4])
            if len(spans) > 4:
                txt += f", ... ({len(spans)} spans)"
            lines.append(
                f"  {name:>12s}: tracked {100 * d['tracked_share']:6.2f} %"
                + (f", lost {d['lost_frames']} frames: {txt}" if spans else "")
            )
        for p in s["problems"]:
            lines.append(f"  warning: {p}")
        return "\n".join(lines)


# ---------------------------------------------------------------------------- stages
def build_mapper(
    config: TargetsConfig,
    camera: CameraModel | None,
    reference_corners_px: np.ndarray | None,
) -> PlaneMapper:
    """The px -> mm map for this targets file: reference-tag pose, else scale.

    Parameters
    ----------
    reference_corners_px : ndarray, (M, 4, 2), optional
        The reference tag's corners over the pose frames (reference mode).

    Raises
    ------
    ConfigError
        Reference mode without a camera.
    InputError
        The reference tag was never seen with its corners in the pose frames.
    """
    ref = config.reference
    if ref is not None:
        if camera is None:
            raise ConfigError(
                "a reference tag needs the camera file (--camera); without one, give "
                "scale_mm_per_px in the targets file and no reference"
            )
        c = None if reference_corners_px is None else np.asarray(reference_corners_px)
        if c is None or c.size == 0 or not np.any(np.all(np.isfinite(c), axis=(-1, -2))):
            raise InputError(
                f"reference tag {ref.name!r} (tag_id {ref.tag_id}) was not seen in the "
                "frames used for the plane pose (start or rest window)"
            )
        return PlaneMapper.from_reference(
            camera, c, float(ref.size_mm), reference_name=ref.name, tag_id=ref.tag_id
        )
    assert config.scale_mm_per_px is not None
    return PlaneMapper.from_scale(camera, config.scale_mm_per_px)


def _estimator() -> Callable[..., Any] | None:
    try:
        from stvision.estimate import smooth
    except ImportError:  # pragma: no cover - the estimator is part of the package
        return None
    return smooth


def _one_blas_thread() -> None:
    """Worker initializer: a single BLAS thread per process (the smoother's small matrix
    products gain nothing from BLAS threads, and N processes x N threads oversubscribe the
    cores: 28 targets took 11 s in 2 processes against 7 s with this)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a declared dependency
        return
    import scipy.linalg  # noqa: F401 - load scipy's own BLAS first: only loaded ones are limited

    threadpool_limits(limits=1, user_api="blas")


def _smooth_one(args: tuple[Any, ...]) -> Any:
    smooth, t_s, z, sig, ok, kw = args
    try:
        return smooth(t_s, z, sig, ok, **kw)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return exc


#: Peak memory of the smoother for one target (both axes): a fixed part and a part per
#: sample, fitted with a margin to measurements of the process' maximum resident set
#: (30 000 samples: 0.14 GB; an hour at 120 frames/s, 432 000 samples: 0.31 GB, of which
#: 0.13 GB interpreter, numpy/scipy and inputs; the smoother keeps no per-step covariance).
SMOOTH_BYTES_FIXED = 140e6
SMOOTH_BYTES_PER_SAMPLE = 450.0


def _available_memory_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (Linux), else None."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _workers_fitting_memory(n_samples: int, available: int | None = None) -> int:
    """How many targets may be smoothed at once within 3/4 of the available memory (>= 1)."""
    avail = _available_memory_bytes() if available is None else available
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


def _smooth_many(
    smooth: Callable[..., Any],
    t_s: np.ndarray,
    inputs: Mapping[int, tuple[np.ndarray, np.ndarray | None, np.ndarray]],
    jobs: Mapping[int, dict[str, Any]],
    workers: int | None,
) -> dict[int, Any]:
    """Run ``smooth`` for each target of ``jobs`` (in worker processes when worth it)."""
    import os

    keys = list(jobs)
    work = [(smooth, t_s, *inputs[j], jobs[j]) for j in keys]
    n = min(len(keys), workers if workers is not None else (os.cpu_count() or 1))
    n = min(n, _workers_fitting_memory(len(t_s)))
    if n > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(
            max_workers=n, mp_context=ctx, initializer=_one_blas_thread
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


def _report_search_edges(results: Mapping[int, Any], names: Sequence[str] | None) -> None:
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


def estimate_arrays(
    t_s: np.ndarray,
    z_mm: np.ndarray,
    cov_mm2: np.ndarray,
    valid: np.ndarray,
    *,
    positions: str = "smoothed",
    estimate: bool = True,
    trust_sigma: bool = False,
    workers: int | None = None,
    names: Sequence[str] | None = None,
    **kwargs: Any,
) -> tuple[dict[str, np.ndarray], bool]:
    """Estimate states for T targets from measured displacement arrays.

    Parameters
    ----------
    t_s : (N,), z_mm : (N, T, 2), cov_mm2 : (N, T, 2, 2), valid : (N, T)
    workers : int, optional
        Processes estimating targets in parallel (default: one per core, at most one per
        target; 1: in this process).
    trust_sigma : bool
        Pass the tracker's standard deviations to the estimator as absolute measurement
        noise (default False: they are relative weights whose scale the estimator fits).
    names : sequence of str, optional
        The T targets' names, for the diagnostics (logged once for all targets).

    Returns
    -------
    state : dict of arrays
        ``x_mm, y_mm, vx_mm_s, vy_mm_s, ax_mm_s2, ay_mm_s2`` (N, T), ``std`` (N, T, 6),
        ``valid`` (N, T).
    estimated : bool
        Whether the estimator ran (else velocity/acceleration are NaN).
    """
    N, T = valid.shape
    nan = np.full((N, T), np.nan)
    st = {k: nan.copy() for k in ("x_mm", "y_mm", "vx_mm_s", "vy_mm_s", "ax_mm_s2", "ay_mm_s2")}
    st["std"] = np.full((N, T, 6), np.nan)
    st["valid"] = valid.copy()
    st["x_mm"] = np.where(valid, z_mm[..., 0], np.nan)
    st["y_mm"] = np.where(valid, z_mm[..., 1], np.nan)
    with np.errstate(invalid="ignore"):
        st["std"][..., 0] = np.sqrt(cov_mm2[..., 0, 0])
        st["std"][..., 1] = np.sqrt(cov_mm2[..., 1, 1])
    smooth = _estimator() if estimate else None
    if smooth is None or N < 4:
        return st, False
    # The trackers' covariances rank observations well but are not calibrated in absolute
    # terms (measured x0.1-x0.4 of the true error on synthetic truth). Unless told to trust
    # them they are relative weights: the estimator fits their scale per axis by maximum
    # likelihood. That fit is one number for the tracker and the scene, so it is pooled
    # (median over all axes of all targets); an axis whose own fit strays from the pool by
    # more than x3 has explained motion as noise (a short or under-sampled record) and is
    # refitted with the pooled scale.
    inputs: dict[int, tuple[np.ndarray, np.ndarray | None, np.ndarray]] = {}
    for j in range(T):
        ok = valid[:, j] & np.all(np.isfinite(z_mm[:, j]), axis=1)
        if np.count_nonzero(ok) < 4:
            continue
        z = np.where(ok[:, None], z_mm[:, j], np.nan)
        with np.errstate(invalid="ignore"):
            sig = np.sqrt(np.stack([cov_mm2[:, j, 0, 0], cov_mm2[:, j, 1, 1]], axis=1))
        usable = bool(np.all(np.isfinite(sig[ok])) and np.all(sig[ok] > 0))
        inputs[j] = (z, sig if usable else None, ok)
    scale = kwargs.get("sigma_scale", 1.0 if trust_sigma else "auto")
    jobs = {
        j: {
            "report": False,
            **kwargs,
            "sigma_scale": scale if inputs[j][1] is not None else "auto",
        }
        for j in inputs
    }
    results = _smooth_many(smooth, t_s, inputs, jobs, workers)
    pool = "sigma_scale" not in kwargs and not trust_sigma
    fitted = [
        np.atleast_1d(np.asarray(r.sigma_scale, float))
        for j, r in results.items()
        if pool and inputs[j][1] is not None
    ]
    scales = np.concatenate(fitted) if fitted else np.zeros(0)
    scales = scales[np.isfinite(scales) & (scales > 0)]
    if scales.size:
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
        results.update(_smooth_many(smooth, t_s, inputs, redo, workers))
    _report_search_edges(results, names)
    any_done = False
    for j, res in results.items():
        ok = inputs[j][2]
        any_done = True
        log.info(
            "target %d: tracker sigma calibration x%s, motion on axes %s",
            j,
            np.round(np.atleast_1d(res.sigma_scale), 2),
            np.atleast_1d(res.has_signal),
        )
        ev = np.all(np.asarray(res.valid, bool).reshape(N, -1), axis=1)
        xs, vs, as_ = (
            np.asarray(a, float).reshape(N, 2) for a in (res.x_mm, res.v_mm_s, res.a_mm_s2)
        )
        if positions == "smoothed":
            st["x_mm"][:, j] = np.where(ev, xs[:, 0], np.nan)
            st["y_mm"][:, j] = np.where(ev, xs[:, 1], np.nan)
            st["std"][:, j, 0:2] = np.where(
                ev[:, None], np.asarray(res.x_std_mm).reshape(N, 2), np.nan
            )
        st["vx_mm_s"][:, j] = np.where(ev, vs[:, 0], np.nan)
        st["vy_mm_s"][:, j] = np.where(ev, vs[:, 1], np.nan)
        st["ax_mm_s2"][:, j] = np.where(ev, as_[:, 0], np.nan)
        st["ay_mm_s2"][:, j] = np.where(ev, as_[:, 1], np.nan)
        st["std"][:, j, 2:4] = np.where(
            ev[:, None], np.asarray(res.v_std_mm_s).reshape(N, 2), np.nan
        )
        st["std"][:, j, 4:6] = np.where(
            ev[:, None], np.asarray(res.a_std_mm_s2).reshape(N, 2), np.nan
        )
        st["valid"][:, j] = ok & ev
    return st, any_done


def _seen_ids(tracker: Any, image: np.ndarray | None, family: str) -> list[int] | None:
    ids = getattr(tracker, "seen_ids", None)
    if ids is not None:
        return sorted(int(i) for i in ids)
    if image is None:
        return None
    try:
        import apriltag

        from stvision.imaging import to_grey

        det = apriltag.apriltag(family, threads=1, maxhamming=1, decimate=2.0, blur=0.8)
        return sorted({int(d["id"]) for d in det.detect(to_grey(image))})
    except Exception:  # pragma: no cover - diagnostics only
        return None


def _check_seen(
    store: _Store,
    config: TargetsConfig,
    tracker: Any,
    image: Any,
    within_s: float,
    upto: int | None = None,
) -> None:
    """Raise if a target was not seen in the first ``upto`` frames (default: all stored)."""
    seen = store.view("valid")[:upto].any(axis=0)
    missing = [config.by_name(n) for n, s in zip(store.names, seen, strict=True) if not s]
    if not missing:
        return
    ids = None
    if any(t.kind == "tag" for t in missing):
        ids = _seen_ids(tracker, image, config.family)
    parts = []
    for t in missing:
        parts.append(f"{t.name!r} (tag_id {t.tag_id})" if t.kind == "tag" else f"{t.name!r}")
    seen_txt = ""
    if ids is not None:
        seen_txt = "; tag IDs seen: " + (", ".join(map(str, ids)) if ids else "none")
    raise InputError(f"target {', '.join(parts)} never seen in the first {within_s:g} s{seen_txt}")


SinkFactory = Callable[["ExtractResult"], Sequence[Any]]


def run_offline(
    source: Iterable[Frame],
    tracker: Any,
    config: TargetsConfig,
    camera: CameraModel | None = None,
    *,
    options: ExtractOptions | None = None,
    sinks: SinkFactory | Sequence[Any] = (),
    progress: Callable[[int], None] | None = None,
    source_name: str = "",
) -> ExtractResult:
    """Run an offline extraction (see module docstring).

    Parameters
    ----------
    source : iterable of Frame
        Frames in time order (a :mod:`stvision.sources` source).
    tracker : Tracker
        ``track(frame) -> list[Observation]`` (one per target, reference included).
    config : TargetsConfig
        The targets file.
    camera : CameraModel, optional
        Required with a reference tag; its size must match the images.
    options : ExtractOptions
    sinks : sequence of Sink, or a callable ``(result) -> sequence of Sink``
        The callable is called once the geometry and the estimates are known (so a sink
        can write metadata first); sinks are closed at the end in any case.
    progress : callable, optional
        Called with 1 after each tracked frame.

    Returns
    -------
    ExtractResult

    Raises
    ------
    InputError
        Resolution mismatch, no frames, a target never seen in the first seconds.
    """
    opt = options or ExtractOptions()
    names = list(config.names)
    any_tag = any(t.kind == "tag" for t in config.targets)
    store = _Store(names, corners=any_tag)
    t_wall0 = time.perf_counter()
    t_decode = t_track = 0.0
    interrupted = False
    checked = False
    last_image = None
    t0: float | None = None
    pre = _Prefetch(source, opt.prefetch) if opt.prefetch > 0 else None
    it = pre if pre is not None else iter(source)
    try:
        while opt.max_frames is None or store.n < opt.max_frames:
            ta = time.perf_counter()
            try:
                frame = next(it)
            except StopIteration:
                break
            tb = time.perf_counter()
            t_decode += tb - ta
            if t0 is None:
                t0 = frame.t_s
                h, w = frame.image.shape[:2]
                check_resolution(camera, (w, h), f"the video {source_name}".rstrip())
            last_image = frame.image
            obs = tracker.track(frame)
            store.append(frame, obs)
            t_track += time.perf_counter() - tb
            if progress is not None:
                progress(1)
            if not checked and frame.t_s - t0 >= opt.check_seen_s:
                checked = True
                _check_seen(store, config, tracker, last_image, opt.check_seen_s)
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted after %d frames: writing what was measured", store.n)
    finally:
        if pre is not None:
            pre.close()
            t_decode = pre.decode_s
    if store.n == 0:
        raise InputError(f"no frame could be read from {source_name or 'the source'}")
    if not checked and not interrupted:
        _check_seen(store, config, tracker, last_image, opt.check_seen_s)
    problems = list(getattr(source, "problems", []) or [])
    return _finish(
        store,
        config,
        camera,
        opt,
        sinks,
        t_wall0,
        t_decode,
        t_track,
        interrupted,
        problems,
        source_name,
    )


# ---------------------------------------------------------------------------- segments
def _merge(stores: Sequence[_Store]) -> _Store:
    """Concatenate segment stores (in frame order) into one."""
    out = _Store(stores[0].names, stores[0]._has_corners)
    n = sum(s.n for s in stores)
    out._alloc(max(n, 1))
    keys = ["frame", "t_s", "t_capture_ns", "uv", "cov", "quality", "valid"]
    if out._has_corners:
        keys.append("corners")
    i = 0
    for st in stores:
        for k in keys:
            getattr(out, k)[i : i + st.n] = st.view(k)
        i += st.n
    out.n = n
    return out


_SEGMENT_COUNTER: Any = None


def _init_segment_worker(counter: Any) -> None:
    global _SEGMENT_COUNTER
    _SEGMENT_COUNTER = counter


def _track_segment(
    path: str,
    start: int,
    stop: int,
    t_first_s: float,
    fps: float | None,
    config: TargetsConfig,
    camera: CameraModel | None,
    tracker_options: dict[str, Any],
) -> tuple[_Store, float, float, bool, list[str]]:
    """Worker: track frames ``start .. stop-1`` of a video into a store (own process)."""
    import signal

    from stvision.sources import VideoSource
    from stvision.track import make_tracker

    signal.signal(signal.SIGINT, signal.default_int_handler)
    tracker = make_tracker(config, camera=camera, **tracker_options)
    store = _Store(list(config.names), any(t.kind == "tag" for t in config.targets))
    t_decode = t_track = 0.0
    interrupted = False
    with VideoSource(
        path,
        fps,
        grey=True,
        start_frame=start,
        stop_frame=stop,
        t_first_s=t_first_s,
        decode_threads=1,
    ) as src:
        it = iter(src)
        try:
            while True:
                ta = time.perf_counter()
                try:
                    frame = next(it)
                except StopIteration:
                    break
                tb = time.perf_counter()
                store.append(frame, tracker.track(frame))
                t_decode += tb - ta
                t_track += time.perf_counter() - tb
                if _SEGMENT_COUNTER is not None:
                    with _SEGMENT_COUNTER.get_lock():
                        _SEGMENT_COUNTER.value += 1
        except KeyboardInterrupt:
            interrupted = True
        problems = list(src.problems)
    close = getattr(tracker, "close", None)
    if close is not None:
        close()
    return store, t_decode, t_track, interrupted, problems


def run_offline_segments(
    path: str | Path,
    config: TargetsConfig,
    camera: CameraModel | None = None,
    *,
    jobs: int = 2,
    fps: float | None = None,
    options: ExtractOptions | None = None,
    sinks: SinkFactory | Sequence[Any] = (),
    progress: Callable[[int], None] | None = None,
    tracker_options: dict[str, Any] | None = None,
    min_frames_per_job: int = 240,
) -> ExtractResult:
    """Offline extraction of one video split into ``jobs`` consecutive segments in parallel.

    Decoding dominates the cost of a long lossless video (FFV1 720p decodes at ~40
    frames/s on one core against ~1 ms of tracking): each segment is decoded and tracked
    in its own process from its own seek point, then the per-frame observations are joined
    in frame order and the geometry (one reference pose for the whole video) and the
    zero-lag smoother run once on the whole record, exactly as in :func:`run_offline`.
    Each segment's tracker starts by detecting every tag afresh; with unbiased
    model-fitted corners the step this leaves at a segment boundary is far below the
    tracking noise. Falls back to :func:`run_offline` when the file is not frame-exactly
    seekable or too short to split.

    Parameters
    ----------
    path : path
        Video file.
    jobs : int
        Number of segments (processes).
    min_frames_per_job : int
        Do not split below this many frames per segment.
    Other parameters as :func:`run_offline`; ``tracker_options`` go to ``make_tracker``.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from stvision.sources import VideoSource
    from stvision.track import make_tracker

    opt = options or ExtractOptions()
    topt = dict(tracker_options or {})
    path = Path(path)
    with VideoSource(path, fps, grey=True) as src:
        n = src.frame_count or 0
        size = src.size
        split = jobs > 1 and n >= jobs * min_frames_per_job
        if split:
            split, t_first = src.probe_seeking()
        if not split:
            log.info("%s: not split into segments (frames %d, jobs %d)", path.name, n, jobs)
            return run_offline(
                src,
                make_tracker(config, camera=camera, **topt),
                config,
                camera,
                options=opt,
                sinks=sinks,
                progress=progress,
                source_name=src.name,
            )
        if fps is not None:
            t_first = 0.0
        if size is not None:
            check_resolution(camera, size, f"the video {src.name}")
    t_wall0 = time.perf_counter()
    bounds = np.linspace(0, n, jobs + 1).round().astype(int)
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    counter = ctx.Value("q", 0)
    stores: list[_Store] = []
    t_decode = t_track = 0.0
    interrupted = False
    problems: list[str] = []
    with ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=ctx,
        initializer=_init_segment_worker,
        initargs=(counter,),
    ) as pool:
        futs = [
            pool.submit(
                _track_segment,
                str(path),
                int(a),
                int(b),
                t_first,
                fps,
                config,
                camera,
                topt,
            )
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]
        done = 0
        try:
            while not all(f.done() for f in futs):
                time.sleep(0.05)
                if progress is not None:
                    v = counter.value
                    if v > done:
                        progress(v - done)
                        done = v
        except KeyboardInterrupt:
            interrupted = True
            log.warning("interrupted: collecting what the segments measured")
        for f in futs:
            st, td, tt, intr, probs = f.result()
            if st.n:
                stores.append(st)
            t_decode += td / jobs
            t_track += tt / jobs
            interrupted |= intr
            problems += probs
        if progress is not None and counter.value > done:
            progress(counter.value - done)
    if not stores:
        raise InputError(f"no frame could be read from {path.name}")
    store = _merge(stores)
    if not interrupted:
        t = store.view("t_s")
        upto = int(np.count_nonzero(t <= t[0] + opt.check_seen_s))
        _check_seen(store, config, None, None, opt.check_seen_s, upto)
    return _finish(
        store,
        config,
        camera,
        opt,
        sinks,
        t_wall0,
        t_decode,
        t_track,
        interrupted,
        problems,
        path.name,
    )


def _finish(
    store: _Store,
    config: TargetsConfig,
    camera: CameraModel | None,
    opt: ExtractOptions,
    sinks: SinkFactory | Sequence[Any],
    t_wall0: float,
    t_decode: float,
    t_track: float,
    interrupted: bool,
    problems: list[str],
    source_name: str,
) -> ExtractResult:
    tg = time.perf_counter()
    t = store.view("t_s").copy()
    valid = store.view("valid").copy()
    names = store.names
    ref = config.reference
    ref_corners = None
    if ref is not None:
        j = store.col[ref.name]
        c = store.view("corners")[:, j] if store._has_corners else np.zeros((0, 4, 2))
        ok = valid[:, j] & np.all(np.isfinite(c), axis=(1, 2))
        if opt.rest is not None:
            ok &= (t >= opt.rest[0]) & (t <= opt.rest[1])
            ref_corners = c[ok]
        else:
            ref_corners = c[ok][: opt.pose_frames]
    mapper = build_mapper(config, camera, ref_corners)
    N, T = valid.shape
    xy = np.full((N, T, 2), np.nan)
    cov = np.full((N, T, 2, 2), np.nan)
    uv = store.view("uv")
    covpx = store.cov_full()
    corners = store.view("corners") if store._has_corners else None
    block = 20000
    for a in range(0, N, block):
        b = min(N, a + block)
        cc = None if corners is None else corners[a:b].reshape(-1, 4, 2)
        x, cm = mapper.map_arrays(uv[a:b].reshape(-1, 2), cc, covpx[a:b].reshape(-1, 2, 2))
        xy[a:b] = x.reshape(b - a, T, 2)
        cov[a:b] = cm.reshape(b - a, T, 2, 2)
    valid &= np.all(np.isfinite(xy), axis=2)
    rest, n_rest = rest_positions(t, xy, valid, opt.rest)
    for j, name in enumerate(names):
        if n_rest[j] == 0 and np.any(valid[:, j]):
            msg = (
                f"target {name!r} not seen in the rest window; displacement from its first sighting"
            )
            problems.append(msg)
            log.warning("%s", msg)
            rest[j] = xy[np.flatnonzero(valid[:, j])[0], j]
    disp = xy - rest[None]
    t_geom = time.perf_counter() - tg

    te = time.perf_counter()
    state, estimated = estimate_arrays(
        t,
        disp,
        cov,
        valid,
        positions=opt.positions,
        estimate=opt.estimate,
        names=names,
        **opt.estimator_kwargs,
    )
    t_est = time.perf_counter() - te

    meta = dict(mapper.metadata())
    meta.update(
        {
            "displacement": "relative to the mean over the rest window "
            f"{opt.rest[0]:g}-{opt.rest[1]:g} s"
            if opt.rest
            else "relative to the first valid frame",
            "positions": opt.positions if estimated else "measured",
            "velocity_acceleration": "RTS smoother (stvision.estimate)"
            if estimated
            else "not estimated",
            "frames": str(N),
            "interrupted": str(interrupted).lower(),
        }
    )
    keep = [j for j, n in enumerate(names) if opt.include_reference or ref is None or n != ref.name]
    if len(keep) != len(names):
        names = [names[j] for j in keep]
        disp, cov, valid, rest = disp[:, keep], cov[:, keep], valid[:, keep], rest[keep]
        state = {k: v[:, keep] for k, v in state.items()}
        # observations for the kept targets only
        sub = _Store(names, store._has_corners)
        for k in ("frame", "t_s", "t_capture_ns"):
            setattr(sub, k, store.view(k))
        for k in ("uv", "cov", "quality", "valid") + (("corners",) if store._has_corners else ()):
            setattr(sub, k, store.view(k)[:, keep])
        sub.n = store.n
        store = sub
    result = ExtractResult(
        names=list(names),
        frame=store.view("frame").copy(),
        t_s=t,
        t_capture_ns=store.view("t_capture_ns").copy(),
        measured_mm=disp,
        measured_cov_mm2=cov,
        measured_valid=valid,
        rest_mm=rest,
        state=state,
        metadata=meta,
        timing_s={},
        interrupted=interrupted,
        problems=problems,
        estimated=estimated,
        source_name=source_name,
        _store=store,
    )
    tw = time.perf_counter()
    sink_list = list(sinks(result) if callable(sinks) else sinks)
    try:
        want_obs = any(
            getattr(s, "wants_observations", type(s).__name__ == "McapSink") for s in sink_list
        )
        if sink_list:
            for i in range(N):
                fb = result.feedback(i)
                obs = result.observations(i) if want_obs else None
                for s in sink_list:
                    s.write(fb, obs)
    finally:
        for s in sink_list:
            try:
                s.close()
            except Exception as exc:  # pragma: no cover - keep closing the others
                log.error("closing %s failed: %s", type(s).__name__, exc)
    t_write = time.perf_counter() - tw
    result.timing_s = {
        "wall": time.perf_counter() - t_wall0,
        "decode": t_decode,
        "track": t_track,
        "geometry": t_geom,
        "estimate": t_est,
        "write": t_write,
    }
    return result


# ---------------------------------------------------------------------------- live
class OnlineStage(Protocol):
    """A causal estimator stage for :class:`LivePipeline`.

    :class:`stvision.estimate.OnlineBank` (``update(points) -> {name: State}``) is accepted
    as well. ``step(t_s, points)`` takes the frame's plane points (displacements, one per target)
    and returns one :class:`State` per target name, possibly predicted ahead.
    """

    def step(self, t_s: float, points: Sequence[PlanePoint]) -> Mapping[str, State]: ...


class LivePipeline:
    """Per-frame pipeline for live use: track, map, displacement, online estimate, publish.

    Parameters
    ----------
    tracker : Tracker
    config : TargetsConfig
    camera : CameraModel, optional
    sinks : sequence of Sink
        Receive one :class:`Feedback` per frame (with its observations).
    estimator : OnlineStage, optional
        Causal estimator; None publishes the measured displacement (velocity and
        acceleration NaN).
    pose_frames : int
        Frames of the reference tag averaged for the plane pose before publishing valid
        states (states are published invalid until then).
    rest_s : float
        Displacement relative to each target's mean over its first ``rest_s`` seconds of
        sightings after the pose is known (0: its first sighting).
    include_reference : bool
    defer_checks : bool
        Trackers that support it (``run_deferred``) run their periodic identity checks
        after the frame's feedback is written to the sinks, not before (latency).
    clock_ns : callable
        Monotonic clock (for tests).
    """

    def __init__(
        self,
        tracker: Any,
        config: TargetsConfig,
        camera: CameraModel | None = None,
        sinks: Sequence[Any] = (),
        *,
        estimator: OnlineStage | None = None,
        pose_frames: int = 15,
        rest_s: float = 0.0,
        include_reference: bool = True,
        defer_checks: bool = True,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.tracker = tracker
        self._deferred = bool(defer_checks) and callable(getattr(tracker, "run_deferred", None))
        if self._deferred:
            tracker.defer_checks = True
        self.config = config
        self.camera = camera
        self.sinks = list(sinks)
        self.estimator = estimator
        self.pose_frames = int(pose_frames)
        self.rest_s = float(rest_s)
        ref = config.reference
        self.names = [
            t.name for t in config.targets if include_reference or ref is None or t.name != ref.name
        ]
        self.mapper: PlaneMapper | None = None
        if ref is None:
            self.mapper = build_mapper(config, camera, None)
        self._ref_corners: list[np.ndarray] = []
        self._rest_sum: dict[str, np.ndarray] = {}
        self._rest_n: dict[str, int] = {}
        self._rest_t0: dict[str, float] = {}
        self.seq = 0
        self._clock = clock_ns
        self._lat_ms: list[float] = []
        self._checked_size = False

    @property
    def ready(self) -> bool:
        """True once the plane geometry is known."""
        return self.mapper is not None

    def _rest(self, name: str, t_s: float, xy: np.ndarray) -> np.ndarray:
        if name not in self._rest_n:
            self._rest_sum[name] = xy.copy()
            self._rest_n[name] = 1
            self._rest_t0[name] = t_s
        elif self.rest_s > 0 and t_s - self._rest_t0[name] <= self.rest_s:
            self._rest_sum[name] += xy
            self._rest_n[name] += 1
        return self._rest_sum[name] / self._rest_n[name]

    def process(self, frame: Frame) -> Feedback:
        """Process one frame; publish and return its :class:`Feedback`."""
        if not self._checked_size:
            h, w = frame.image.shape[:2]
            check_resolution(self.camera, (w, h), "the camera image")
            self._checked_size = True
        obs = self.tracker.track(frame)
        by_name = {o.target: o for o in obs}
        ref = self.config.reference
        if self.mapper is None and ref is not None:
            o = by_name.get(ref.name)
            if o is not None and o.valid and o.corners_px is not None:
                self._ref_corners.append(np.asarray(o.corners_px, float).reshape(4, 2))
            if len(self._ref_corners) >= self.pose_frames:
                self.mapper = build_mapper(self.config, self.camera, np.stack(self._ref_corners))
        points: list[PlanePoint] = []
        if self.mapper is not None:
            mapped = self.mapper.map_observations([by_name[n] for n in self.names if n in by_name])
            for p in mapped:
                if p.valid:
                    r = self._rest(p.target, p.t_s, np.array([p.x_mm, p.y_mm]))
                    p = PlanePoint(
                        p.frame, p.t_s, p.target, p.x_mm - r[0], p.y_mm - r[1], p.cov_mm2, True
                    )
                points.append(p)
        by_pt = {p.target: p for p in points}
        if self.estimator is not None and points:
            if hasattr(self.estimator, "step"):
                states = dict(self.estimator.step(frame.t_s, points))
            else:  # stvision.estimate.OnlineBank: update(points) -> {name: State}
                states = dict(self.estimator.update(points))
        else:
            states = {}
            for n in self.names:
                p = by_pt.get(n)
                if p is None or not p.valid:
                    from stvision.records import nan_state

                    states[n] = nan_state(frame.index, frame.t_s, n)
                else:
                    std = np.full(6, np.nan)
                    std[0:2] = np.sqrt(np.clip(np.diag(p.cov_mm2), 0, None))
                    states[n] = State(frame.index, frame.t_s, n, p.x_mm, p.y_mm, std=std)
        for n in self.names:
            if n not in states:
                from stvision.records import nan_state

                states[n] = nan_state(frame.index, frame.t_s, n)
        t_pub = self._clock()
        fb = Feedback(
            self.seq,
            frame.index,
            frame.t_s,
            {n: states[n] for n in self.names},
            frame.t_capture_ns,
            t_pub,
        )
        self.seq += 1
        if frame.t_capture_ns:
            self._lat_ms.append((t_pub - frame.t_capture_ns) / 1e6)
            if len(self._lat_ms) > 100000:
                del self._lat_ms[:50000]
        for s in self.sinks:
            s.write(fb, by_name)
        if self._deferred:
            self.tracker.run_deferred()
        return fb

    def run(self, source: Iterable[Frame], max_frames: int | None = None) -> int:
        """Process frames until the source ends, ``max_frames`` or Ctrl-C; closes sinks.

        Returns the number of frames processed (Ctrl-C propagates after closing).
        """
        n = 0
        try:
            for frame in source:
                self.process(frame)
                n += 1
                if max_frames is not None and n >= max_frames:
                    break
        finally:
            self.close()
        return n

    def latency_ms(self) -> dict[str, float]:
        """Publish minus capture time (ms), summarised by :func:`stvision.stats.summary_ms`."""
        return summary_ms(self._lat_ms)

    def close(self) -> None:
        for s in self.sinks:
            try:
                s.close()
            except Exception as exc:  # pragma: no cover
                log.error("closing %s failed: %s", type(s).__name__, exc)
