"""Vision in the loop: the controller's feedback measured from rendered camera frames.

:class:`VisionFeedback` is a :class:`controller.closed_loop.FeedbackProvider`. At the camera
rate ``F`` it renders frames of the synthetic shake-table scene (:mod:`stvision.synth`)
from the plant's *true* displacements, passes them through the real live pipeline and
hands the result to the controller only once the camera latency has elapsed. The
controller never sees a plant state except through a sensor a lab would have.

Which signal comes from where
-----------------------------
- ``floor1``, ``floor2`` -- **vision**: AprilTag tracking -> plane geometry (reference-tag
  pose) -> online Kalman estimator (:class:`stvision.estimate.OnlineEstimator`, model
  ``cj``, 25 Hz equivalent bandwidth). The MRAC uses their accelerations ``ax_mm_s2`` =
  ``d1''``, ``d2''`` (the regressor of eq. 1); position and velocity are published too.
  Absolute accelerations (the ground reference tag is fixed).
- ``table`` with ``table_source="sensors"`` (default) -- **the table's own sensors**: LVDT
  displacement, velocity and the table accelerometer, sampled at the control rate through
  ``table_sensor`` (a :class:`~controller.simulate.SensorModel`; default
  :data:`LAB_TABLE_SENSOR`: 2 um / 0.5 mm/s / 20 mm/s^2 RMS noise, no delay). This is the
  paper's Fig. 2: the inner loop-shaping controller closes on the table's LVDT. The MRAC of
  :mod:`controller.mrac` reads one ``table`` state for both its outer loop (reference-
  model error, integral) and its inner loop, so in this mode every table displacement the
  MRAC uses is the LVDT's.
- ``table`` with ``table_source="vision"`` -- **vision** for the table too (position,
  velocity, acceleration of the table tag): every use of the table displacement by the
  controller, inner loop included, is vision-measured (the paper's section 5.1 plan; a
  stress case here, since the inner loop then closes through the camera's delay).
- ``table_vision`` -- always the vision estimate of the table tag (an extra key, for
  logging and comparison; the built-in controllers ignore it).

Timing model
------------
Frame ``k`` integrates the exposure ``[k/F + phase_s, k/F + phase_s + exposure/F]``
(``exposure`` a fraction of the frame interval, the renderer's convention); its
measurement refers to the mid-exposure time. The frame is rendered as soon as the plant
has passed the end of its exposure, with motion blur: the plant's outputs of the last
few control periods are kept, and the table and floor displacements at the
renderer's sub-exposure times are cubic Hermite interpolations of the sampled
displacement and velocity. The frame is processed (tracking, geometry, estimator update)
and becomes visible to the controller at ``t_end + L``, ``L = latency_ms`` (readout,
transfer, processing and network counted together; ``L = 0`` is an ideal, instantaneous
vision computer). A measurement is therefore at least ``exposure/(2F) + L`` old when it
arrives, plus up to one control period of quantisation. The online estimator
compensates the age: by default (``predict="use"``) the delivered estimate is predicted
to every control instant that uses it (as a controller-side extrapolation of the
published filter state would do); ``predict="delivery"`` predicts once to the delivery
time and holds it until the next frame (like :class:`stvision.live.PredictingStage`
publishing at the send time); ``predict="none"`` holds the mid-exposure estimate.

Start-up: the camera runs before the test. Before ``t = 0`` the provider renders
``pose_frames`` frames plus ``rest_s`` of the table at rest (the plant's state before the
run), so the plane pose (averaged over ``pose_frames`` frames of the reference tag) and
each target's rest position are known and the states are valid from the first control
step. (Records from :func:`controller.motions.prepare` are not exactly at rest during
their padding -- the band-pass and baseline correction leave a slow drift of ~0.1 mm --
so a rest window inside the run would bias the displacements.) Whenever a state is not
valid (target lost, coasting beyond ``coast_s``) the last valid values are held and
flagged ``valid=False`` (zeros before any): never NaN, so a controller that does not
check validity cannot diverge on a NaN. (The MRAC ignores invalid floor states.)

Pipeline and scene
------------------
The frames come from :class:`stvision.synth.plant_scene.PlantScene` (the renderer's
default scene at ``fps = F``, target regions sized for the plant's travel: the table over
the stroke, the floors over the stroke plus ``drift_mm``; rendering mode ``render``, ``"roi"``
by default for speed, or ``"full"``; ``samples_per_px`` 3, may be lowered to 2 for speed).
The camera model given to the pipeline is the true one (a calibrated camera). The pipeline
is :class:`stvision.pipeline.LivePipeline` with :func:`stvision.track.make_tracker`
(full-frame acquisition, ROI tag tracking with edge refinement), the reference-tag plane
geometry and :class:`stvision.live.PredictingStage` wrapping one
:class:`stvision.estimate.OnlineEstimator` per target, on a simulated clock.

Command line
------------
``stvision simulate ... --feedback vision [--camera-fps F] [--latency-ms L]`` runs the
case with ``feedback=make_vision_feedback(F, L)`` (default 240 frames/s, 0 ms added
latency) and reports its NRMSE beside the same run with ideal sensors
(:func:`run_with_ideal` returns both); ``metrics.json`` gains ``"feedback": "vision"`` and
the provider's :meth:`VisionFeedback.info` (camera rate, latency, exposure, frames,
tracking share, wall time of rendering and tracking).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from controller.closed_loop import LoopDiverged
from controller.plant import HydraulicParams, PlantOutputs
from controller.simulate import IdealSensorFeedback, SensorModel
from stvision.errors import UserError
from stvision.records import Feedback, Frame, State
from stvision.synth.plant_scene import BeyondTravel, PlantScene

__all__ = [
    "LAB_TABLE_SENSOR",
    "VisionFeedback",
    "make_vision_feedback",
    "run_with_ideal",
]

log = logging.getLogger(__name__)

#: The table's own sensors (LVDT + accelerometer) sampled at the control rate.
LAB_TABLE_SENSOR = SensorModel(
    rate_hz=1e9, delay_s=0.0, noise_d_mm=0.002, noise_v_mm_s=0.5, noise_a_mm_s2=20.0, seed=7
)

_EPOCH_S = 1000.0  # simulation time 0 on the pipeline's (positive) nanosecond clock


class VisionFeedback:
    """Feedback from rendered frames through the live pipeline (see the module docstring).

    Parameters
    ----------
    camera_fps : float
        Camera frame rate ``F`` (frames/s).
    latency_ms : float
        Added latency ``L`` from the end of a frame's exposure to the moment the controller
        can use it, ms (>= 0).
    exposure : float
        Exposure as a fraction of the frame interval (0 < exposure <= 1).
    table_source : {"sensors", "vision"}
        Where the ``table`` state comes from (see the module docstring).
    table_sensor : SensorModel, optional
        The table's LVDT/accelerometer model (default :data:`LAB_TABLE_SENSOR`).
    predict : {"use", "delivery", "none"}
        To which time the vision estimates are predicted (see the module docstring).
    render : {"roi", "full"}
        Rendering mode (see the module docstring).
    samples_per_px : int
        Renderer rays per pixel along each axis in target regions.
    stroke_mm, drift_mm : float
        Travel the scene supports: the table over ``+-stroke_mm``, the floors over
        ``+-(stroke_mm + drift_mm)`` (beyond it the run stops with
        :class:`~controller.closed_loop.LoopDiverged`, a :class:`UserError`).
    bandwidth_hz, sigma_mm, model, coast_s : float, float, str, float
        Online estimator: equivalent bandwidth, nominal measurement std (sets ``q`` with
        the bandwidth), kinematic model and longest coast before a state is invalid.
    pose_frames : int
        Frames of the reference tag averaged for the plane pose.
    rest_s : float
        Displacements are relative to each target's mean position over ``rest_s`` of
        pre-roll frames (before ``t = 0``, table at rest).
    phase_s : float
        Start of frame 0's exposure on the simulation clock.
    seed : int
        Seed of the scene (textures) and of the per-frame sensor noise.
    spec_changes : mapping, optional
        Further :class:`~stvision.synth.scene.SceneSpec` fields (e.g. ``noise_sigma``).
    tracker_options : mapping, optional
        Passed to :func:`stvision.track.make_tracker`.
    record : bool
        Keep a per-control-step log of what was delivered (:meth:`log`), for tests.
    """

    def __init__(
        self,
        camera_fps: float = 240.0,
        latency_ms: float = 0.0,
        *,
        exposure: float = 0.5,
        table_source: str = "sensors",
        table_sensor: SensorModel | None = None,
        predict: str = "use",
        render: str = "roi",
        samples_per_px: int = 3,
        stroke_mm: float | None = None,
        drift_mm: float = 30.0,
        bandwidth_hz: float = 25.0,
        sigma_mm: float = 0.025,
        model: str = "cj",
        coast_s: float = 0.1,
        pose_frames: int = 10,
        rest_s: float = 0.1,
        phase_s: float = 0.0,
        seed: int = 0,
        spec_changes: Mapping[str, Any] | None = None,
        tracker_options: Mapping[str, Any] | None = None,
        record: bool = False,
    ) -> None:
        if not (camera_fps > 0 and math.isfinite(camera_fps)):
            raise UserError(f"--camera-fps must be a positive number, got {camera_fps}")
        if not (latency_ms >= 0 and math.isfinite(latency_ms)):
            raise UserError(f"--latency-ms must be >= 0, got {latency_ms}")
        if table_source not in ("sensors", "vision"):
            raise UserError(f"table_source must be 'sensors' or 'vision', got {table_source!r}")
        if predict not in ("use", "delivery", "none"):
            raise UserError(f"predict must be 'use', 'delivery' or 'none', got {predict!r}")
        if render not in ("roi", "full"):
            raise UserError(f"render must be 'roi' or 'full', got {render!r}")
        self.camera_fps = float(camera_fps)
        self.latency_s = float(latency_ms) * 1e-3
        self.exposure = float(exposure)
        self.table_source = table_source
        self.table_sensor = table_sensor or LAB_TABLE_SENSOR
        self.predict = predict
        self.render_mode = render
        self.samples_per_px = int(samples_per_px)
        self.stroke_mm = float(HydraulicParams().stroke_mm if stroke_mm is None else stroke_mm)
        self.drift_mm = float(drift_mm)
        self.estimator_kwargs = {
            "model": model,
            "bandwidth_hz": float(bandwidth_hz),
            "sigma_mm": float(sigma_mm),
            "rate_hz": self.camera_fps,
            "coast_s": float(coast_s),
        }
        self.coast_s = float(coast_s)
        self.pose_frames = int(pose_frames)
        self.rest_s = float(rest_s)
        self.phase_s = float(phase_s)
        self.seed = int(seed)
        self.spec_changes = dict(spec_changes or {})
        self.tracker_options = dict(tracker_options or {})
        self.record = bool(record)
        self.scene: PlantScene | None = None

    def _build_scene(self) -> None:
        self.scene = PlantScene(
            self.camera_fps,
            exposure=self.exposure,
            seed=self.seed,
            samples_per_px=self.samples_per_px,
            stroke_mm=self.stroke_mm,
            drift_mm=self.drift_mm,
            render=self.render_mode,
            spec_changes=self.spec_changes,
        )
        self.spec = self.scene.spec
        self.camera = self.scene.camera
        self.targets = self.scene.targets
        self.travel_mm = self.scene.travel_mm

    def reset(self, dt_s: float) -> None:
        """Start a run with simulation period ``dt_s`` (re-creates tracker and estimators)."""
        from stvision.estimate import OnlineEstimator
        from stvision.live import PredictingStage
        from stvision.pipeline import LivePipeline
        from stvision.track import make_tracker

        if self.scene is None:
            self._build_scene()
        self._now_s = 0.0
        clock = self._clock_ns
        self._est: dict[str, Any] = {}
        kw = self.estimator_kwargs

        def factory(name: str) -> Any:
            est = self._est[name] = OnlineEstimator(name, **kw)
            return est

        names = [t.name for t in self.targets.targets if t.name != self.targets.reference.name]
        self.stage = PredictingStage(
            names,
            coast_s=self.coast_s,
            predict=self.predict != "none",
            capture_offset_s=0.5 * self.spec.exposure_s,
            estimator_factory=factory,
            clock_ns=clock,
        )
        self.stage.send_allowance_s = 0.0
        tracker = make_tracker(self.targets, camera=self.camera, **self.tracker_options)
        self.pipeline = LivePipeline(
            tracker,
            self.targets,
            self.camera,
            estimator=self.stage,
            pose_frames=self.pose_frames,
            rest_s=self.rest_s,
            include_reference=False,
            clock_ns=clock,
        )
        self._table_fb = IdealSensorFeedback(self.table_sensor, has_frame=False)
        self._table_fb.reset(dt_s)
        hist = int(math.ceil(self.spec.exposure_s / dt_s)) + 4
        self._hist: deque = deque(maxlen=hist)
        self._next_frame = 0
        self._pending: deque = deque()
        self._delivered: dict[str, State] = {}
        self._held: dict[str, State] = {}
        self._last_frame = -1
        self._t_frame = 0.0
        self._seq = 0
        self._bare = False
        self.scene.reset()
        self.n_frames = 0
        self.n_delivered = 0
        self.n_valid = dict.fromkeys(names, 0)
        self.render_s = 0.0
        self.process_s = 0.0
        self.predict_s = 0.0
        self._log: list[tuple] = []

    def _clock_ns(self) -> int:
        return int(round((self._now_s + _EPOCH_S) * 1e9))

    def _render(self, k: int, at_rest: bool = False) -> np.ndarray:
        t0 = self.phase_s + k / self.camera_fps
        try:
            return self.scene.render(k, t0, None if at_rest else self._hist)
        except BeyondTravel as exc:
            raise LoopDiverged(f"vision feedback: {exc}; the loop was stopped") from None

    def observe(self, t_s: float, truth: PlantOutputs) -> None:
        """Record the plant's outputs; render every frame whose exposure has ended."""
        self._table_fb.observe(t_s, truth)
        d1, v1, d2, v2 = truth.d1_mm, truth.v1_mm_s, truth.d2_mm, truth.v2_mm_s
        if not math.isfinite(d1):  # bare table: no floors; their tags stay at rest
            self._bare = True
            d1 = v1 = d2 = v2 = 0.0
        self._hist.append((t_s, truth.d_mm, truth.v_mm_s, d1, v1, d2, v2))
        if len(self._hist) == 1:
            self._preroll()
        if len(self._hist) < 2:
            return
        f = self.camera_fps
        te = self.spec.exposure_s
        while True:
            k = self._next_frame
            t_end = self.phase_s + k / f + te
            if t_end > t_s + 1e-12:
                break
            self._pending.append((t_end + self.latency_s, self._frame(k)))
            self._next_frame += 1
            self.n_frames += 1

    def _frame(self, k: int, at_rest: bool = False) -> Frame:
        f = self.camera_fps
        te = self.spec.exposure_s
        w0 = time.perf_counter()
        img = self._render(k, at_rest)
        self.render_s += time.perf_counter() - w0
        t_end = self.phase_s + k / f + te
        # t_capture_ns: end of exposure on the simulation clock (offset: pre-roll frames
        # have negative times, and 0 means "unknown" to the pipeline)
        return Frame(k, t_end - 0.5 * te, img, int(round((t_end + _EPOCH_S) * 1e9)))

    def _preroll(self) -> None:
        """The camera runs before the test: frames of the table at rest before t = 0.

        ``pose_frames`` frames for the plane pose and ``rest_s`` for the rest positions
        (plus two), so that the states are valid from the first control step.
        """
        n = self.pose_frames + int(math.ceil(self.rest_s * self.camera_fps)) + 2
        for k in range(-n, 0):
            fr = self._frame(k, at_rest=True)
            t_avail = fr.t_capture_ns * 1e-9 - _EPOCH_S + self.latency_s
            if t_avail <= 0.0:
                self._deliver(t_avail, fr)
            else:  # still in flight at t = 0: the latency holds for these too
                self._pending.append((t_avail, fr))

    def _deliver(self, t_avail: float, frame: Frame) -> None:
        self._now_s = t_avail
        self.stage.capture_ns = frame.t_capture_ns
        w0 = time.perf_counter()
        fb = self.pipeline.process(frame)
        self.process_s += time.perf_counter() - w0
        self._delivered = dict(fb.states)
        self._last_frame = frame.index
        self._t_frame = fb.t_s
        self._seq += 1
        self.n_delivered += 1
        for name, st in fb.states.items():
            if st.valid:
                self.n_valid[name] = self.n_valid.get(name, 0) + 1

    def _vision_state(self, name: str, t_s: float) -> State:
        st = self._delivered.get(name)
        if st is not None and st.valid:
            if self.predict == "use":
                est = self._est.get(name)
                if est is not None:
                    p = est.predict(t_s, st.frame)
                    if p.valid:
                        st = p
            self._held[name] = st
            return st
        last = self._held.get(name)
        fr = self._last_frame
        if last is None:
            return State(fr, t_s, name, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.full(6, np.inf), False)
        return State(
            fr,
            last.t_s,
            name,
            last.x_mm,
            last.y_mm,
            last.vx_mm_s,
            last.vy_mm_s,
            last.ax_mm_s2,
            last.ay_mm_s2,
            last.std,
            False,
        )

    def latest(self, t_s: float) -> Feedback:
        """The feedback the controller may use at ``t_s`` (vision delivered by then)."""
        pend = self._pending
        while pend and pend[0][0] <= t_s + 1e-9:
            t_avail, frame = pend.popleft()
            self._deliver(t_avail, frame)
        w0 = time.perf_counter()
        tab = self._table_fb.latest(t_s)
        table_lvdt = tab.states["table"]
        tv = self._vision_state("table", t_s)
        states: dict[str, State] = {}
        if self.table_source == "vision":
            states["table"] = tv
            t_fb = tv.t_s if tv.valid else t_s
        else:
            states["table"] = table_lvdt
            t_fb = tab.t_s
        if not self._bare:
            states["floor1"] = self._vision_state("floor1", t_s)
            states["floor2"] = self._vision_state("floor2", t_s)
        states["table_vision"] = tv
        self.predict_s += time.perf_counter() - w0
        if self.record:
            f1 = states.get("floor1", tv)
            f2 = states.get("floor2", tv)
            self._log.append(
                (
                    t_s,
                    self._last_frame,
                    self._t_frame,
                    f1.t_s,
                    f1.x_mm,
                    f1.ax_mm_s2,
                    f1.std[4],
                    f1.valid,
                    f2.t_s,
                    f2.x_mm,
                    f2.ax_mm_s2,
                    f2.std[4],
                    f2.valid,
                    tv.x_mm,
                    tv.valid,
                )
            )
        return Feedback(self._seq, self._last_frame, t_fb, states)

    def log(self) -> dict[str, np.ndarray]:
        """Per control step (``record=True``): what the controller received.

        Keys: ``t_s``, ``frame`` (newest delivered frame, -1 before any), ``t_frame_s``
        (its mid-exposure time), per floor ``f1_t_s`` (time the state refers to),
        ``f1_x_mm``, ``f1_ax_mm_s2``, ``f1_ax_std``, ``f1_valid`` (and ``f2_...``), and the
        vision table ``tv_x_mm``, ``tv_valid``.
        """
        keys = (
            "t_s",
            "frame",
            "t_frame_s",
            "f1_t_s",
            "f1_x_mm",
            "f1_ax_mm_s2",
            "f1_ax_std",
            "f1_valid",
            "f2_t_s",
            "f2_x_mm",
            "f2_ax_mm_s2",
            "f2_ax_std",
            "f2_valid",
            "tv_x_mm",
            "tv_valid",
        )
        if not self._log:
            return {k: np.zeros(0) for k in keys}
        a = list(zip(*self._log, strict=True))
        return {k: np.asarray(v) for k, v in zip(keys, a, strict=True)}

    def info(self) -> dict[str, Any]:
        """A JSON-able summary of the run (settings, frames, tracking share, wall times)."""
        n = max(self.n_delivered, 1)
        return {
            "feedback": "vision",
            "camera_fps": self.camera_fps,
            "latency_ms": self.latency_s * 1e3,
            "exposure_s": self.spec.exposure_s if self.scene is not None else math.nan,
            "table_source": self.table_source,
            "predict": self.predict,
            "render": self.render_mode,
            "samples_per_px": self.samples_per_px,
            "resolution": [self.spec.width, self.spec.height] if self.scene is not None else [],
            "frames": self.n_frames,
            "delivered": self.n_delivered,
            "valid_share": {k: v / n for k, v in self.n_valid.items()},
            "render_wall_s": self.render_s,
            "pipeline_wall_s": self.process_s,
            "predict_wall_s": self.predict_s,
            "pipeline_ms_per_frame": 1e3 * self.process_s / n,
        }


def make_vision_feedback(
    camera_fps: float = 240.0, latency_ms: float = 0.0, **options: Any
) -> VisionFeedback:
    """The vision feedback provider for ``stvision simulate --feedback vision``.

    Parameters
    ----------
    camera_fps : float
        ``--camera-fps``: camera frame rate.
    latency_ms : float
        ``--latency-ms``: added latency from the end of exposure to use, ms.
    **options
        Keyword options of :class:`VisionFeedback`.

    Raises
    ------
    UserError
        For a non-positive rate, a negative latency or an unknown option value.
    """
    try:
        return VisionFeedback(camera_fps, latency_ms, **options)
    except TypeError as exc:  # unknown keyword
        raise UserError(f"vision feedback: {exc}") from None


def run_with_ideal(
    controller: str,
    motion: Any,
    specimen: str = "two-storey",
    mass_factor: float = 1.0,
    gain_factor: float = 1.0,
    vision: VisionFeedback | None = None,
    ideal: SensorModel | None = None,
) -> tuple[Any, Any]:
    """Run ``controller`` with vision feedback and with ideal sensors on the same case.

    Returns ``(vision_result, ideal_result)`` (:class:`controller.results.SimResult`);
    the vision result's ``info`` holds :meth:`VisionFeedback.info`. ``ideal`` defaults to
    :meth:`SensorModel.perfect` (noise- and delay-free sensors).
    """
    from controller import simulate as sim

    fb = vision or make_vision_feedback()
    w0 = time.perf_counter()
    res_v = sim.run_case(controller, motion, specimen, mass_factor, gain_factor, feedback=fb)
    res_v.info.update(fb.info())
    res_v.info["run_wall_s"] = time.perf_counter() - w0
    res_i = sim.run_case(
        controller, motion, specimen, mass_factor, gain_factor, ideal or SensorModel.perfect()
    )
    res_i.info["feedback"] = "ideal"
    return res_v, res_i
