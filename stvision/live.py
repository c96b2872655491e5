"""Live mode glue: source -> tracker -> geometry -> online estimator -> UDP (+ MCAP).

The per-frame stages are :class:`stvision.pipeline.LivePipeline` (tracking, plane
mapping, displacement); this module adds what a live sensor needs around it:

- :class:`PredictingStage`: the online estimator (:class:`stvision.estimate.OnlineEstimator`
  by default) as a ``LivePipeline`` stage that *predicts every state to the moment its
  datagram is sent* (``t_s`` of the frame plus the time already spent since capture plus
  a small, measured send allowance), and bounds coasting: a target not measured for more
  than ``coast_s`` is published invalid.
- :func:`run_live`: wires it all, handles faults (the source ends or fails: final
  datagrams flagged end-of-stream, sinks closed, data kept) and returns a
  :class:`LiveReport` with frame counts, drops and latency.

The frame sources for live use (pacing a file at its frame rate, the synthetic camera)
are in :mod:`stvision.sources`.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stvision.estimate.online import OnlineEstimator
from stvision.live_sinks import LatencyProbe, LiveSinks, SecondarySink
from stvision.live_timing import BehindSummary, BehindWatch
from stvision.pipeline.live import LivePipeline
from stvision.records import Frame, PlanePoint, State, nan_state
from stvision.sources.deadline import Deadline, SourceSilent

__all__ = ["PredictingStage", "LiveReport", "SecondarySink", "run_live"]

log = logging.getLogger(__name__)

_FREEZE_AFTER_FRAMES = 60  # the pipeline is set up by then (pose, templates, filters)


class PredictingStage:
    """Online estimation stage with prediction to the publish time and bounded coasting.

    Parameters
    ----------
    names : sequence of str
        Targets published (LivePipeline's ``names``).
    coast_s : float
        Longest time a target is published valid without a measurement (predicted on the
        model); beyond it the state is invalid (NaN).
    predict : bool
        Predict to the publish time (else states refer to the frame's mid-exposure).
    capture_offset_s : float
        Known delay from mid-exposure to the frame's ``t_capture_ns`` (camera latency).
    estimator_factory : callable, optional
        ``name -> estimator`` with the online estimator's interface (``update(point)``,
        ``predict(t_s, frame)``); default :class:`stvision.estimate.OnlineEstimator`.
    clock_ns : callable
        Monotonic clock.
    **estimator_kwargs
        Passed to the default :class:`~stvision.estimate.OnlineEstimator` (``model``, ``rate_hz``,
        ``bandwidth_hz``...).
    """

    def __init__(
        self,
        names: Sequence[str],
        *,
        coast_s: float = 0.05,
        predict: bool = True,
        capture_offset_s: float = 0.0,
        estimator_factory: Callable[[str], Any] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        **estimator_kwargs: Any,
    ) -> None:
        self.names = list(names)
        self.coast_s = float(coast_s)
        self.predict = bool(predict)
        self.capture_offset_s = float(capture_offset_s)
        self._clock = clock_ns
        # the stvision estimator can skip building the filtered state (only the
        # prediction is published); other factories' estimators are called plainly
        self._quiet_update = estimator_factory is None
        if estimator_factory is None:
            kw = {"coast_s": self.coast_s, **estimator_kwargs}

            def estimator_factory(name: str) -> Any:
                return OnlineEstimator(name, **kw)

        self._factory = estimator_factory
        self._est: dict[str, Any] = {}
        self._last_meas: dict[str, float] = {}
        self.capture_ns = 0  # set by run_live before each frame (the frame's t_capture_ns)
        self.send_allowance_s = 50e-6  # step -> sendto, updated from measurements
        self.horizon_s = 0.0  # last prediction horizon used
        self.age_ms: dict[str, float] = {}
        self.measured: set[str] = set()

    def _target_time(self, t_s: float) -> float:
        if not self.predict or not self.capture_ns:
            self.horizon_s = 0.0
            return t_s
        spent = max(0.0, (self._clock() - self.capture_ns) * 1e-9)
        self.horizon_s = self.capture_offset_s + spent + self.send_allowance_s
        return t_s + self.horizon_s

    def step(self, t_s: float, points: Sequence[PlanePoint]) -> Mapping[str, State]:
        """Update with this frame's plane points; states predicted to the publish time."""
        by = {p.target: p for p in points}
        frame = points[0].frame if points else -1
        out: dict[str, State] = {}
        self.measured = set()
        t_pub = None
        for name in self.names:
            p = by.get(name)
            ok = p is not None and p.valid and math.isfinite(p.x_mm) and math.isfinite(p.y_mm)
            if ok:
                self._last_meas[name] = t_s
                self.measured.add(name)
            last = self._last_meas.get(name)
            age = math.inf if last is None else t_s - last
            self.age_ms[name] = age * 1e3 if math.isfinite(age) else math.nan
            est = self._est.get(name)
            if est is None:
                if not ok:
                    out[name] = nan_state(frame, t_s, name)
                    continue
                est = self._est[name] = self._factory(name)
            if p is not None:  # advances the filter; uses the point only if valid
                if self._quiet_update:
                    est.update(p, output=False)
                else:
                    est.update(p)
            if age > self.coast_s:
                out[name] = nan_state(frame, t_s, name)
                continue
            if t_pub is None:
                t_pub = self._target_time(t_s)
            st = est.predict(t_pub, frame)
            out[name] = _as_state(st, frame, t_pub, name)
        return out


def _as_state(st: Any, frame: int, t_s: float, name: str) -> State:
    """Accept a State or an estimator's own record/array as a State at ``t_s``."""
    if isinstance(st, State):
        if st.frame == frame and st.t_s == t_s and st.target == name:
            return st  # already the record wanted (the stvision estimator's prediction)
        return State(
            frame,
            t_s,
            name,
            st.x_mm,
            st.y_mm,
            st.vx_mm_s,
            st.vy_mm_s,
            st.ax_mm_s2,
            st.ay_mm_s2,
            st.std,
            st.valid,
        )
    if isinstance(st, tuple) and len(st) == 2:  # (x (6,), std (6,))
        x, s = (np.asarray(a, float).ravel() for a in st)
        return State(frame, t_s, name, *x[:6], std=s[:6], valid=bool(np.all(np.isfinite(x))))
    x = np.asarray(st, float).ravel()
    return State(frame, t_s, name, *x[:6], valid=bool(np.all(np.isfinite(x[:2]))))


@dataclass
class LiveReport:
    """What a live run did."""

    frames: int = 0
    dropped_frames: int = 0  # gaps in the source's frame indices (camera-side drops), steady
    startup_frames: int = 0  # frames until the first valid feedback (pose, first detections)
    startup_s: float = 0.0  # time from the start to the first valid feedback
    startup_dropped: int = 0  # source frames dropped during the start-up
    datagrams_sent: int = 0
    datagrams_dropped: int = 0
    mcap_messages: int = 0
    duration_s: float = 0.0
    ended_by: str = ""  # "source end", "duration", "interrupt", "source error: ..."
    latency_ms: dict[str, float] = field(default_factory=dict)  # capture -> sent, steady
    process_ms: dict[str, float] = field(default_factory=dict)  # per-frame processing, steady
    #: failures of secondary sinks (the recording): each disabled that sink, never the feed
    sink_errors: list[str] = field(default_factory=list)
    session: int = 0  # the UDP stream's session id
    #: what the latency figures cover: "steady" (after the first valid feedback) or
    #: "all frames" (no valid feedback was ever sent: every datagram is counted)
    latency_scope: str = "steady"
    #: timing of the run: late and stale frames, rates, decode vs processing time
    timing: BehindSummary = field(default_factory=BehindSummary)
    #: datagrams the receiver's host refused (nobody listening: ICMP port unreachable)
    datagrams_refused: int = 0
    camera_motion: str = ""  # the camera-stability check (stvision.camera_motion)

    def text(self) -> str:
        lat = self.latency_ms
        nan = float("nan")
        rate = self.frames / self.duration_s if self.duration_s > 0 else nan
        tm = self.timing
        scope = "" if self.latency_scope == "steady" else f" ({self.latency_scope})"
        refused = (
            f" ({self.datagrams_refused} refused: nobody listening)"
            if self.datagrams_refused
            else ""
        )
        return (
            f"{self.frames} frames in {self.duration_s:.2f} s ({rate:.1f} frames/s"
            + (f" of the source's {tm.source_fps:.1f}" if math.isfinite(tm.source_fps) else "")
            + f"); start-up {self.startup_frames} frames, {self.startup_s:.3f} s "
            f"({self.startup_dropped} dropped by the source); then "
            f"{self.dropped_frames} dropped by the source; "
            f"{self.datagrams_sent} datagrams sent, {self.datagrams_dropped} dropped{refused}; "
            f"capture->sent latency{scope} median {lat.get('median', nan):.3f} ms, "
            f"p99 {lat.get('p99', nan):.3f} ms, max {lat.get('max', nan):.3f} ms; "
            f"{tm.stale_frames} stale frames (measured but published invalid: handled more "
            f"than the coasting limit after capture), {tm.late_frames} late after the first second"
            + (
                f" (up to {tm.max_lag_ms:.0f} ms)"
                if tm.late_frames and math.isfinite(tm.max_lag_ms)
                else ""
            )
            + f"; per frame: source {tm.decode_ms:.2f} ms, processing {tm.process_ms:.2f} ms"
            f"; ended by {self.ended_by}"
            + (f"; {self.mcap_messages} MCAP messages" if self.mcap_messages else "")
            + (
                f"; FELL BEHIND ({tm.bound}: {tm.achieved_fps:.1f} of {tm.source_fps:.1f} "
                "frames/s; see the warning)"
                if tm.warning
                else ""
            )
            + "".join(f"; FAILED: {e}" for e in self.sink_errors)
            + (f"; {self.camera_motion}" if self.camera_motion else "")
        )


def _frame_loop(
    pipe: LivePipeline,
    stage: PredictingStage,
    probe: LatencyProbe,
    frames: Iterable[Frame],
    rep: LiveReport,
    t0: float,
    *,
    duration_s: float | None,
    max_frames: int | None,
    on_frame: Callable[[Any], None] | None,
    watch: BehindWatch,
    taps: Sequence[Any] = (),
) -> None:
    """Process frames until the source ends, ``duration_s`` or ``max_frames`` (sets
    ``rep.ended_by``); counts frames, source-side drops and the start-up in ``rep`` and
    each frame's timing in ``watch``. ``duration_s`` is honoured while the source delivers
    nothing (:class:`~stvision.sources.deadline.Deadline`)."""
    last_index: int | None = None
    it = iter(frames)
    ctx = _LoopContext(pipe, stage, probe, rep, t0, watch, taps, on_frame)
    with Deadline(t0, duration_s) as deadline:
        while True:
            if max_frames is not None and rep.frames >= max_frames:
                rep.ended_by = "max frames"
                return
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                rep.ended_by = "duration"
                return
            t_next = time.perf_counter_ns()
            try:
                frame = deadline.next(it)
            except StopIteration:
                rep.ended_by = "source end"
                return
            except SourceSilent:
                rep.ended_by = f"duration (no frame for the last {deadline.waited_s:.1f} s)"
                return
            last_index = _one_frame(ctx, frame, last_index, t_next)


@dataclass
class _LoopContext:
    """What :func:`_one_frame` needs from :func:`_frame_loop`."""

    pipe: LivePipeline
    stage: PredictingStage
    probe: LatencyProbe
    rep: LiveReport
    t0: float
    watch: BehindWatch
    taps: Sequence[Any]
    on_frame: Callable[[Any], None] | None


def _one_frame(c: _LoopContext, frame: Frame, last_index: int | None, t_next: int) -> int:
    """Process one frame of :func:`_frame_loop` (``t_next``: perf counter, ns, before the
    source was asked for it); returns its index."""
    pipe, stage, probe, rep = c.pipe, c.stage, c.probe, c.rep
    if last_index is not None and frame.index > last_index + 1:
        if probe.steady:
            rep.dropped_frames += frame.index - last_index - 1
        else:
            rep.startup_dropped += frame.index - last_index - 1
    stage.capture_ns = frame.t_capture_ns
    a = time.perf_counter_ns()
    lag_s = (time.monotonic_ns() - frame.t_capture_ns) * 1e-9 if frame.t_capture_ns else math.nan
    fb = pipe.process(frame)
    b = time.perf_counter_ns()
    stale = bool(stage.measured) and not any(st.valid for st in fb.states.values())
    c.watch.frame(
        frame.index,
        frame.t_s,
        wall_s=a * 1e-9,
        lag_s=lag_s,
        t_next_s=(a - t_next) * 1e-9,
        t_process_s=(b - a) * 1e-9,
        stale=stale,
    )
    for tap in c.taps:  # after the datagram went out: images for the views
        tap.offer_frame(frame)
    if probe.steady:
        probe.proc_ms.append((b - a) * 1e-6)
    elif pipe.ready and any(st.valid for st in fb.states.values()):
        # the first valid feedback ends the start-up (first detections, the
        # reference pose): latency and drops are counted from the next frame
        probe.steady = True
        rep.startup_frames = rep.frames + 1
        rep.startup_s = time.monotonic() - c.t0
    rep.frames += 1
    if rep.frames == _FREEZE_AFTER_FRAMES:
        gc.collect()
        gc.freeze()
    if c.on_frame is not None:
        c.on_frame(fb)
    return frame.index


def _close_source(source: Any) -> None:
    close = getattr(source, "close", None)
    if callable(close):
        try:
            close()
        except Exception:  # pragma: no cover - the run's outcome is already decided
            pass


def run_live(
    source: Iterable[Frame],
    tracker: Any,
    config: Any,
    camera: Any,
    *,
    publish: str,
    record: str | None = None,
    duration_s: float | None = None,
    max_frames: int | None = None,
    predict: bool = True,
    coast_s: float = 0.05,
    capture_offset_s: float = 0.0,
    pose_frames: int = 15,
    include_reference: bool = True,
    bind: str | None = None,
    extra_sinks: Sequence[Any] = (),
    estimator_factory: Callable[[str], Any] | None = None,
    estimator_kwargs: Mapping[str, Any] | None = None,
    on_frame: Callable[[Any], None] | None = None,
    clock_ns: Callable[[], int] = time.monotonic_ns,
    key: bytes | None = None,
    record_images_hz: float = 0.0,
    record_positions: bool = False,
    camera_motion: str = "auto",
) -> LiveReport:
    """Run the live pipeline until the source ends, ``duration_s``, ``max_frames`` or Ctrl-C.

    Faults: if the source raises, the end-of-stream datagrams carry
    ``FLAG_SOURCE_ERROR``, every sink is closed (the MCAP file is complete), and the
    exception propagates after that (``ended_by`` in the report says which).

    The recording and ``extra_sinks`` are secondary (:class:`SecondarySink`): a failure
    there (a full disk) is logged once, disables that sink and is listed in
    ``LiveReport.sink_errors``; the UDP feed goes on. ``key`` adds an HMAC-SHA256 tag to
    every datagram.

    ``clock_ns`` is the monotonic clock the prediction horizon is measured on (the time
    spent since a frame's ``t_capture_ns``; for tests). ``camera_motion`` (``auto``,
    ``on``, ``off``): compensation of the camera's own motion
    (:class:`~stvision.pipeline.live.LivePipeline`).

    ``record_images_hz`` adds low-rate frame images with the tracked targets to the
    recording and ``record_positions`` its plot-ready positions channel
    (:mod:`stvision.sinks.foxglove_msgs`). Sinks in ``extra_sinks`` with an
    ``offer_frame(frame)`` method (the live view, :class:`stvision.sinks.foxglove_ws.FoxgloveLive`)
    are offered every frame after its datagram went out, and sinks with
    ``log_event(level, text)`` receive the run's warnings.

    Falling behind (fewer frames handled per second than the source makes) is logged once
    as a warning naming the cause (decode-bound, CPU-bound: :mod:`stvision.live_timing`);
    a ``source`` with a ``pacing`` attribute (:class:`stvision.sources.PacingStats`) has
    its decoding time told apart from its pacing waits. ``LiveReport.timing`` counts late
    and stale frames.
    """
    names = [t.name for t in config.targets if include_reference or not t.is_reference]
    stage = PredictingStage(
        names,
        coast_s=coast_s,
        predict=predict,
        capture_offset_s=capture_offset_s,
        estimator_factory=estimator_factory,
        clock_ns=clock_ns,
        **dict(estimator_kwargs or {}),
    )
    out = LiveSinks.open(
        config,
        camera,
        names,
        stage,
        publish=publish,
        bind=bind,
        predict=predict,
        record=record,
        extra_sinks=extra_sinks,
        key=key,
        record_images_hz=record_images_hz,
        record_positions=record_positions,
    )
    pipe = LivePipeline(
        tracker,
        config,
        camera,
        out.sinks,
        estimator=stage,
        pose_frames=pose_frames,
        include_reference=include_reference,
        camera_motion=camera_motion,
    )
    rep = LiveReport()
    watch = BehindWatch(coast_s, pacing=getattr(source, "pacing", None))
    events = out.event_log()
    t0 = time.monotonic()
    error: BaseException | None = None
    # the garbage collector's full passes scan every object alive (~59 000 after importing
    # OpenCV, SciPy and the renderer: 39 ms measured, ten dropped frames at 240 frames/s).
    # Objects alive at start-up (and once the pipeline is set up) are moved out of its
    # reach (a full pass then takes 0.1 ms); per-frame garbage is freed by reference
    # counting.
    gc.collect()
    gc.freeze()
    try:
        _frame_loop(
            pipe,
            stage,
            out.probe,
            source,
            rep,
            t0,
            duration_s=duration_s,
            max_frames=max_frames,
            on_frame=on_frame,
            watch=watch,
            taps=out.taps,
        )
    except KeyboardInterrupt:
        rep.ended_by = "interrupt"
    except Exception as exc:
        error = exc
        rep.ended_by = f"source error: {type(exc).__name__}: {exc}"
        log.error("live run stopped: %s", rep.ended_by)
    finally:
        gc.unfreeze()
        rep.duration_s = time.monotonic() - t0
        rep.camera_motion = pipe.camera_motion_summary()
        if error is not None or not rep.ended_by:
            out.udp.end(error=True)
        if events is not None:
            events.detach()
        pipe.close()  # closes every sink; the UDP sink sends end-of-stream datagrams
        _close_source(source)
    out.report(rep)
    rep.timing = watch.finish()
    if error is not None:
        raise error
    return rep
