"""The per-frame pipeline for live use: :class:`LivePipeline`, :class:`OnlineStage`.

Per frame: track, map (after the pose warm-up), displacement, an online (causal)
estimator when one is given, publish to sinks. A moving camera is compensated frame by
frame from the references (:class:`stvision.camera_motion.online.OnlineCameraMotion`, set
up from the warm-up frames; its gains are re-learned between frames). Latency accounting: every
:class:`~stvision.records.Feedback` carries the frame's ``t_capture_ns`` and its
``t_publish_ns``; :meth:`LivePipeline.latency_ms` summarises publish minus capture.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from stvision.camera import CameraModel
from stvision.camera_motion import ImageModel, fixed_points
from stvision.camera_motion.online import OnlineCameraMotion
from stvision.geometry import PlaneMapper, check_resolution
from stvision.pipeline.finish import build_mapper
from stvision.records import Feedback, Frame, Observation, PlanePoint, State, nan_state
from stvision.stats import summary_ms
from stvision.targets import TargetsConfig, blank_untracked_live

__all__ = ["OnlineStage", "LivePipeline", "live_tracker_options"]

log = logging.getLogger(__name__)

#: Latencies kept for :meth:`LivePipeline.latency_ms` (the oldest half is dropped beyond).
_MAX_LATENCIES = 100000


class OnlineStage(Protocol):
    """A causal estimator stage for :class:`LivePipeline`.

    :class:`stvision.estimate.OnlineBank` (``update(points) -> {name: State}``) is accepted
    as well. ``step(t_s, points)`` takes the frame's plane points (displacements, one per target)
    and returns one :class:`State` per target name, possibly predicted ahead.
    """

    def step(self, t_s: float, points: Sequence[PlanePoint]) -> Mapping[str, State]: ...


def live_tracker_options(config: TargetsConfig) -> dict[str, Any]:
    """Tracker options for live use that depend on the references.

    With three or more references their centres alone determine the camera's rotation and
    distance (a similarity over the view), so they are tracked by the cheaper translation
    warp; with one or two, by an affine warp (the tracker's default for references), whose
    corners show the camera's roll and distance change.
    """
    if len(config.references) >= 3:
        return {"reference_warp": "translation"}
    return {}


def _measured_state(frame: Frame, name: str, p: PlanePoint | None) -> State:
    """The measured displacement as a state (velocity and acceleration NaN)."""
    if p is None or not p.valid:
        return nan_state(frame.index, frame.t_s, name)
    std = np.full(6, np.nan)
    std[0:2] = np.sqrt(np.clip(np.diag(p.cov_mm2), 0, None))
    return State(frame.index, frame.t_s, name, p.x_mm, p.y_mm, std=std)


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
    camera_motion : {"auto", "on", "off"}
        Camera motion compensation from the references (see
        :class:`~stvision.camera_motion.online.OnlineCameraMotion`).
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
        camera_motion: str = "auto",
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
        self.names = [t.name for t in config.targets if include_reference or not t.is_reference]
        self.mapper: PlaneMapper | None = None
        if ref is None:
            self.mapper = build_mapper(config, camera, None)
        self._ref_corners: list[np.ndarray] = []
        self.camera_motion_mode = camera_motion
        self.camera_motion: OnlineCameraMotion | None = None
        self._warm: list[tuple[float, dict[str, Observation]]] = []
        self._xy0: dict[str, np.ndarray] = {}
        self._cm_cov: dict[str, np.ndarray] = {}
        self._cm_every = 0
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

    def _update_pose(self, t_s: float, by_name: Mapping[str, Observation]) -> None:
        """Collect the reference tag's corners until the plane pose can be fixed, and the
        warm-up frames of the camera motion."""
        ref = self.config.reference
        if self.camera_motion is None and self._warm is not None:
            self._warm.append((t_s, dict(by_name)))
        if self.mapper is None and ref is not None:
            o = by_name.get(ref.name)
            if o is not None and o.valid and o.corners_px is not None:
                self._ref_corners.append(np.asarray(o.corners_px, float).reshape(4, 2))
            if len(self._ref_corners) >= self.pose_frames:
                self.mapper = build_mapper(self.config, self.camera, np.stack(self._ref_corners))
        if (
            self.mapper is not None
            and self._warm is not None
            and (ref is not None or len(self._warm) >= self.pose_frames)
        ):
            self._start_camera_motion()

    def _start_camera_motion(self) -> None:
        """The references' fixed points and the targets' rest places from the warm-up."""
        warm, self._warm = self._warm, None  # type: ignore[assignment]
        refs = [t for t in self.config.references]
        mapper = self.mapper
        if not refs or not warm or mapper is None:
            return
        n, R = len(warm), len(refs)
        uv = np.full((n, R, 2), np.nan)
        corners = np.full((n, R, 4, 2), np.nan)
        valid = np.zeros((n, R), bool)
        for i, (_, obs) in enumerate(warm):
            for r, t in enumerate(refs):
                o = obs.get(t.name)
                if o is not None and o.valid:
                    uv[i, r] = o.u_px, o.v_px
                    valid[i, r] = True
                    if o.corners_px is not None:
                        corners[i, r] = o.corners_px
        G0 = mapper.plane_matrix() if mapper.pose is not None else None
        pts = fixed_points(
            [t.name for t in refs],
            uv,
            corners,
            valid,
            np.ones(n, bool),
            ImageModel(self.camera),
            plane_G=G0,
            sizes_mm=[t.size_mm if t.kind == "tag" else None for t in refs],
        )
        if pts is None:
            return
        for name in self.names:
            c = [
                (o.u_px, o.v_px) for _, obs in warm if (o := obs.get(name)) is not None and o.valid
            ]
            if c:
                self._xy0[name] = mapper.rest_normalised(np.array(c)).mean(axis=0)
        moving = [self._xy0[t.name] for t in self.config.moving if t.name in self._xy0]
        X_t = pts.on_plane(np.array(moving)) if moving else np.zeros((0, 3))
        dt = np.diff([t for t, _ in warm])
        fs = 1.0 / float(np.median(dt)) if len(dt) and np.median(dt) > 0 else 30.0
        self.camera_motion = OnlineCameraMotion(
            pts, mapper.plane_matrix(), X_t, fs, mode=self.camera_motion_mode
        )
        self._cm_every = max(1, int(round(0.5 * fs)))
        log.info(
            "camera motion: %s model from references %s",
            self.camera_motion.model,
            ", ".join(pts.names),
        )

    def _plane_points(self, by_name: Mapping[str, Observation]) -> list[PlanePoint]:
        """The published targets' displacements from rest (none before the pose)."""
        if self.mapper is None:
            return []
        points: list[PlanePoint] = []
        hc, ok = None, True
        cm = self.camera_motion
        if cm is not None:
            hc, ok = cm.step(by_name)
        mapped = self.mapper.map_observations([by_name[n] for n in self.names if n in by_name], hc)
        for p in mapped:
            if p.valid and not ok:  # no usable reference while the camera moves
                p = PlanePoint(p.frame, p.t_s, p.target, p.x_mm, p.y_mm, p.cov_mm2, False)
            elif p.valid and hc is not None and p.target in self._cm_cov:
                p = PlanePoint(
                    p.frame, p.t_s, p.target, p.x_mm, p.y_mm, p.cov_mm2 + self._cm_cov[p.target]
                )
            if p.valid:
                r = self._rest(p.target, p.t_s, np.array([p.x_mm, p.y_mm]))
                p = PlanePoint(
                    p.frame, p.t_s, p.target, p.x_mm - r[0], p.y_mm - r[1], p.cov_mm2, True
                )
            points.append(p)
        return points

    def _states(self, frame: Frame, points: list[PlanePoint]) -> dict[str, State]:
        """One state per published target: the estimator's, else the measured one."""
        if self.estimator is not None and points:
            if hasattr(self.estimator, "step"):
                states = dict(self.estimator.step(frame.t_s, points))
            else:  # stvision.estimate.OnlineBank: update(points) -> {name: State}
                states = dict(self.estimator.update(points))
        else:
            by_pt = {p.target: p for p in points}
            states = {n: _measured_state(frame, n, by_pt.get(n)) for n in self.names}
        out = {
            n: states[n] if n in states else nan_state(frame.index, frame.t_s, n)
            for n in self.names
        }
        return blank_untracked_live(self.config, out)  # one-axis targets: the other empty

    def process(self, frame: Frame) -> Feedback:
        """Process one frame; publish and return its :class:`Feedback`."""
        if not self._checked_size:
            h, w = frame.image.shape[:2]
            check_resolution(self.camera, (w, h), "the camera image")
            self._checked_size = True
        by_name = {o.target: o for o in self.tracker.track(frame)}
        self._update_pose(frame.t_s, by_name)
        states = self._states(frame, self._plane_points(by_name))
        t_pub = self._clock()
        fb = Feedback(self.seq, frame.index, frame.t_s, states, frame.t_capture_ns, t_pub)
        self.seq += 1
        if frame.t_capture_ns:
            self._lat_ms.append((t_pub - frame.t_capture_ns) / 1e6)
            if len(self._lat_ms) > _MAX_LATENCIES:
                del self._lat_ms[: _MAX_LATENCIES // 2]
        for s in self.sinks:
            s.write(fb, by_name)
        if self._deferred:
            self.tracker.run_deferred()
        if self.camera_motion is not None and self.seq % self._cm_every == 0:
            self._update_camera_motion()
        return fb

    def _update_camera_motion(self) -> None:
        """Re-learn the camera motion's gains (after the frame is published)."""
        cm = self.camera_motion
        if cm is None or not cm.update() or self.mapper is None:
            return
        names = list(self._xy0)
        if names:
            xy0 = np.array([self._xy0[n] for n in names])
            J = self.mapper.rest_jacobian(xy0)
            add = np.einsum("tab,tbc,tdc->tad", J, cm.target_cov(xy0), J)
            self._cm_cov = {n: add[i] for i, n in enumerate(names)}

    def camera_motion_summary(self) -> str:
        """The camera-stability check (empty without references)."""
        return "" if self.camera_motion is None else self.camera_motion.summary()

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
        """Close every sink (a failing one is logged, the others still closed)."""
        for s in self.sinks:
            try:
                s.close()
            except Exception as exc:  # pragma: no cover
                log.error("closing %s failed: %s", type(s).__name__, exc)
