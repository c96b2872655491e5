"""The steps of an offline extraction after tracking: map to the plane, estimate, write.

:func:`finish` takes what the track loop measured (a :class:`TrackedRun`) through

1. :func:`map_to_plane`: the reference plane's pose from the reference tag averaged over
   the rest window (or the first ``pose_frames`` frames where it is seen), every
   observation mapped to mm in one vectorised pass, displacement relative to each
   target's mean over the rest window or its first valid position;
2. :func:`estimate_arrays`: the zero-lag RTS smoother per target (velocity,
   acceleration, uncertainty; NaN without the estimator, never faked), each axis
   checked against its data (an axis that fails gets its measured positions and
   derivatives from differences, and is named in the result's checks);
3. :func:`write_to_sinks`: one :class:`~stvision.records.Feedback` per frame to every
   sink, the sinks closed in a ``finally``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stvision.camera import CameraModel
from stvision.errors import ConfigError, InputError
from stvision.estimate.pool import smooth_targets, target_checks
from stvision.geometry import PlaneMapper, rest_positions
from stvision.pipeline.camera import compensation, measure_camera_motion
from stvision.pipeline.options import ExtractOptions
from stvision.pipeline.result import ExtractResult
from stvision.pipeline.store import ObservationStore
from stvision.targets import (
    TargetsConfig,
    blank_untracked_axes,
    blank_untracked_state,
    tracked_axes,
)
from stvision.track.sizes import size_consistency

__all__ = [
    "SinkFactory",
    "TrackedRun",
    "PlaneMeasurement",
    "build_mapper",
    "map_to_plane",
    "estimate_arrays",
    "write_to_sinks",
    "finish",
]

log = logging.getLogger(__name__)

#: The checks record of an axis a one-axis target is not tracked along.
NOT_TRACKED = {"passed": None, "reason": "not tracked", "fallback": "", "warning": ""}

#: Called once the geometry and the estimates are known; returns the sinks to write to.
SinkFactory = Callable[[ExtractResult], Sequence[Any]]

#: Frames mapped to the plane per vectorised call (bounds the temporary arrays).
_MAP_BLOCK_FRAMES = 20000


@dataclass
class TrackedRun:
    """What the track loop measured, with its timing.

    Attributes
    ----------
    store : ObservationStore
        The observations of every target (reference included), frame by frame.
    source_name : str
        For messages and :attr:`ExtractResult.source_name`.
    interrupted : bool
        Tracking stopped on Ctrl-C (a partial result).
    problems : list of str
        Warnings for the summary (the source's and those found on the way).
    t_wall0_s : float
        ``time.perf_counter()`` when the run started.
    decode_s, track_s : float
        Time spent decoding and tracking.
    """

    store: ObservationStore
    source_name: str = ""
    interrupted: bool = False
    problems: list[str] = field(default_factory=list)
    t_wall0_s: float = 0.0
    decode_s: float = 0.0
    track_s: float = 0.0


@dataclass
class PlaneMeasurement:
    """Measured displacement in the reference plane (N frames, T targets)."""

    mapper: PlaneMapper  # its metadata carries the camera motion's (camera_motion_*)
    t_s: np.ndarray  # (N,)
    disp_mm: np.ndarray  # (N, T, 2), relative to rest_mm
    cov_mm2: np.ndarray  # (N, T, 2, 2)
    valid: np.ndarray  # (N, T)
    rest_mm: np.ndarray  # (T, 2)
    camera_motion: Any = None  # stvision.camera_motion.CameraMotion, or None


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


def _pose_frames(store: ObservationStore, config: TargetsConfig, opt: ExtractOptions) -> np.ndarray:
    """The frames of the plane pose (the rest window, else the first ``pose_frames`` where
    the reference tag is seen; scale mode: the same frames of the start or window)."""
    t = store.view("t_s")
    ref = config.reference
    if ref is not None and store.has_corners:
        j = store.col[ref.name]
        c = store.view("corners")[:, j]
        ok = store.view("valid")[:, j] & np.all(np.isfinite(c), axis=(1, 2))
    else:
        ok = np.ones(len(t), bool)
    if opt.rest is not None:
        return ok & (t >= opt.rest[0]) & (t <= opt.rest[1])
    out = np.zeros(len(t), bool)
    out[np.flatnonzero(ok)[: opt.pose_frames]] = True
    return out


def _reference_corners(
    store: ObservationStore, config: TargetsConfig, opt: ExtractOptions
) -> np.ndarray | None:
    """The reference tag's corners in the frames used for the plane pose."""
    ref = config.reference
    if ref is None:
        return None
    if not store.has_corners:
        return np.zeros((0, 4, 2))
    return store.view("corners")[_pose_frames(store, config, opt), store.col[ref.name]]


def map_to_plane(
    store: ObservationStore,
    config: TargetsConfig,
    camera: CameraModel | None,
    opt: ExtractOptions,
    problems: list[str],
) -> PlaneMeasurement:
    """Every observation in mm in the reference plane, as displacement from rest.

    The camera's motion, measured from every reference frame by frame
    (:func:`stvision.pipeline.camera.measure_camera_motion`), is compensated when it is
    significant: each frame is mapped through the moved camera's plane pose, the motion's
    error joins the covariance, and a frame without any usable reference is invalid.
    A target not seen in the rest window is measured from its first sighting (a warning
    appended to ``problems``).
    """
    t = store.view("t_s").copy()
    valid = store.view("valid").copy()
    mapper = build_mapper(config, camera, _reference_corners(store, config, opt))
    N, T = valid.shape
    rest = _pose_frames(store, config, opt)
    motion = measure_camera_motion(store, config, mapper, rest, problems, opt.camera_motion)
    hc = add = None
    if motion is not None:
        mapper.meta.update(motion[0].metadata())
        if motion[0].active:
            hc, add = compensation(motion[0], mapper, motion[1])
            valid &= motion[0].valid[:, None]
    xy = np.full((N, T, 2), np.nan)
    cov = np.full((N, T, 2, 2), np.nan)
    uv = store.view("uv")
    covpx = store.cov_full()
    corners = store.view("corners") if store.has_corners else None
    block = _MAP_BLOCK_FRAMES if hc is None else max(1, _MAP_BLOCK_FRAMES // 5)
    for a in range(0, N, block):
        b = min(N, a + block)
        cc = None if corners is None else corners[a:b].reshape(-1, 4, 2)
        h = None if hc is None else np.repeat(hc[a:b], T, axis=0)
        x, cm = mapper.map_arrays(uv[a:b].reshape(-1, 2), cc, covpx[a:b].reshape(-1, 2, 2), h)
        xy[a:b] = x.reshape(b - a, T, 2)
        cov[a:b] = cm.reshape(b - a, T, 2, 2)
    if add is not None:
        cov += add
    valid &= np.all(np.isfinite(xy), axis=2)
    rest, n_rest = rest_positions(t, xy, valid, opt.rest)
    for j, name in enumerate(store.names):
        if n_rest[j] == 0 and np.any(valid[:, j]):
            msg = (
                f"target {name!r} not seen in the rest window; displacement from its first sighting"
            )
            problems.append(msg)
            log.warning("%s", msg)
            rest[j] = xy[np.flatnonzero(valid[:, j])[0], j]
    cm = motion[0] if motion is not None else None
    return PlaneMeasurement(mapper, t, xy - rest[None], cov, valid, rest, cm)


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
    tracked: np.ndarray | None = None,
    **kwargs: Any,
) -> tuple[dict[str, np.ndarray], bool, dict[str, list[dict[str, Any]]]]:
    """Estimate states for T targets from measured displacement arrays.

    The smoothing itself (worker processes, each target's noise fitted from its own
    data, self-checks, diagnostics) is :func:`stvision.estimate.pool.smooth_targets`.

    Parameters
    ----------
    t_s : (N,), z_mm : (N, T, 2), cov_mm2 : (N, T, 2, 2), valid : (N, T)
    positions : {"smoothed", "measured"}
        Report the smoothed positions, or keep the measured ones.
    estimate : bool
        Run the estimator (else velocity and acceleration are NaN).
    workers : int, optional
        Processes estimating targets in parallel (default: one per core, at most one per
        target; 1: in this process).
    trust_sigma : bool
        Pass the tracker's standard deviations to the estimator as absolute measurement
        noise (default False: they are relative weights whose scale the estimator fits).
    names : sequence of str, optional
        The T targets' names, for the diagnostics (logged once for all targets).
    tracked : (T, 2) bool, optional
        The axes each target is tracked along (:func:`stvision.targets.tracked_axes`;
        default all): an untracked one's checks are "not tracked" and leave the rows'
        validity alone.
    **kwargs
        Passed to :func:`stvision.estimate.smooth`.

    Returns
    -------
    state : dict of arrays
        ``x_mm, y_mm, vx_mm_s, vy_mm_s, ax_mm_s2, ay_mm_s2`` (N, T), ``std`` (N, T, 6),
        ``valid`` (N, T): measured or bridged within the coast time, and consistent with
        the data (every axis passed its self-checks, or is its measured positions).
    estimated : bool
        Whether the estimator ran (else velocity/acceleration are NaN).
    checks : dict
        Per target name, per axis (x, y): the self-checks and the noise fitted
        (:func:`stvision.estimate.pool.target_checks`); empty without the estimator.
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
    if not estimate or N < 4:
        return st, False, {}
    results, used = smooth_targets(
        t_s,
        z_mm,
        cov_mm2,
        valid,
        trust_sigma=trust_sigma,
        workers=workers,
        names=names,
        tracked=tracked,
        **kwargs,
    )
    for j, res in results.items():
        ev = np.all(np.asarray(res.valid, bool).reshape(N, -1), axis=1)
        # consistent with the data: no axis failed its checks with its estimate kept
        axes_j = np.ones(2, dtype=bool) if tracked is None else np.asarray(tracked[j], bool)
        kept_failed = res.checks is not None and bool(
            np.any(~np.asarray(res.checks.passed, bool) & (res.checks.fallback == "") & axes_j)
        )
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
        st["valid"][:, j] = used[j] & ev & (not kept_failed)
    label = (lambda j: names[j]) if names is not None else (lambda j: f"target {j}")
    checks = {label(j): axes for j, axes in target_checks(results).items()}
    for j in range(T if tracked is not None else 0):
        for d in np.flatnonzero(~np.asarray(tracked[j], bool)):
            if label(j) in checks:
                checks[label(j)][d] = dict(NOT_TRACKED)
    return st, bool(results), checks


def _metadata(
    plane: PlaneMeasurement, opt: ExtractOptions, estimated: bool, interrupted: bool
) -> dict[str, str]:
    meta = dict(plane.mapper.metadata())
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
            "frames": str(len(plane.t_s)),
            "interrupted": str(interrupted).lower(),
        }
    )
    return meta


def write_to_sinks(result: ExtractResult, sinks: SinkFactory | Sequence[Any]) -> None:
    """Write every frame's :class:`Feedback` to the sinks, then close them (always).

    The raw observations are passed only when a sink's ``wants_observations`` is true. When
    a write fails, every sink with an ``abort`` method is aborted instead of closed (no
    partial output is renamed into place) and the error propagates; a failure to close is
    raised after every sink was closed.
    """
    sink_list = list(sinks(result) if callable(sinks) else sinks)
    complete = False
    try:
        want_obs = any(getattr(s, "wants_observations", False) for s in sink_list)
        if sink_list:
            for i in range(result.n_frames):
                fb = result.feedback(i)
                obs = result.observations(i) if want_obs else None
                for s in sink_list:
                    s.write(fb, obs)
        complete = True
    finally:
        _close_sinks(sink_list, complete)


def _close_sinks(sink_list: Sequence[Any], complete: bool) -> None:
    """Close every sink (``complete``) or abort them (a write failed: no partial file is
    renamed into place); the first failure to close is raised after all were tried."""
    first: BaseException | None = None
    for s in sink_list:
        abort = getattr(s, "abort", None)
        try:
            if complete or not callable(abort):
                s.close()
            else:
                abort()
        except Exception as exc:  # keep closing the others, then raise
            log.error("closing %s failed: %s", type(s).__name__, exc)
            first = first or exc
    if first is not None and complete:
        raise first


def finish(
    run: TrackedRun,
    config: TargetsConfig,
    camera: CameraModel | None,
    opt: ExtractOptions,
    sinks: SinkFactory | Sequence[Any],
) -> ExtractResult:
    """Map, estimate and write what the track loop measured (see module docstring)."""
    store = run.store
    tg = time.perf_counter()
    plane = map_to_plane(store, config, camera, opt, run.problems)
    corners = store.view("corners") if store.has_corners else None
    run.problems += size_consistency(config, camera, store.names, corners, store.view("valid"))
    t_geom = time.perf_counter() - tg

    te = time.perf_counter()
    state, estimated, checks = estimate_arrays(
        plane.t_s,
        plane.disp_mm,
        plane.cov_mm2,
        plane.valid,
        positions=opt.positions,
        estimate=opt.estimate,
        names=store.names,
        tracked=tracked_axes(config, store.names),
        **opt.estimator_kwargs,
    )
    t_est = time.perf_counter() - te
    # one-axis targets (axes: [y] or [x]): the untracked coordinate is left empty
    blank_untracked_axes(config, store.names, plane.disp_mm, plane.cov_mm2)
    blank_untracked_state(config, store.names, state)

    ref_names = {t.name for t in config.references}
    keep = [j for j, n in enumerate(store.names) if opt.include_reference or n not in ref_names]
    disp, cov, valid, rest = plane.disp_mm, plane.cov_mm2, plane.valid, plane.rest_mm
    if len(keep) != len(store.names):
        disp, cov, valid, rest = disp[:, keep], cov[:, keep], valid[:, keep], rest[keep]
        state = {k: v[:, keep] for k, v in state.items()}
        store = store.subset(keep)
    result = ExtractResult(
        names=list(store.names),
        frame=store.view("frame").copy(),
        t_s=plane.t_s,
        t_capture_ns=store.view("t_capture_ns").copy(),
        measured_mm=disp,
        measured_cov_mm2=cov,
        measured_valid=valid,
        rest_mm=rest,
        state=state,
        metadata=_metadata(plane, opt, estimated, run.interrupted),
        timing_s={},
        interrupted=run.interrupted,
        problems=run.problems,
        estimated=estimated,
        source_name=run.source_name,
        observation_store=store,
        checks={n: checks[n] for n in store.names if n in checks},
        camera_motion=plane.camera_motion,
    )
    tw = time.perf_counter()
    write_to_sinks(result, sinks)
    t_write = time.perf_counter() - tw
    result.timing_s = {
        "wall": time.perf_counter() - run.t_wall0_s,
        "decode": run.decode_s,
        "track": run.track_s,
        "geometry": t_geom,
        "estimate": t_est,
        "write": t_write,
    }
    return result
