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
from stvision.pipeline.live import LivePipeline
from stvision.recording import mcap_metadata
from stvision.records import Feedback, Frame, PlanePoint, State, nan_state
from stvision.sinks.mcap import McapSink
from stvision.sinks.udp import UdpSink
from stvision.stats import summary_ms

__all__ = ["PredictingStage", "LiveReport", "run_live"]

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

    def text(self) -> str:
        lat = self.latency_ms
        rate = self.frames / self.duration_s if self.duration_s > 0 else float("nan")
        return (
            f"{self.frames} frames in {self.duration_s:.2f} s ({rate:.1f} frames/s); "
            f"start-up {self.startup_frames} frames, {self.startup_s:.3f} s "
            f"({self.startup_dropped} dropped by the source); then "
            f"{self.dropped_frames} dropped by the source; "
            f"{self.datagrams_sent} datagrams sent, {self.datagrams_dropped} dropped; "
            f"capture->sent latency median {lat.get('median', float('nan')):.3f} ms, "
            f"p99 {lat.get('p99', float('nan')):.3f} ms, max {lat.get('max', float('nan')):.3f}"
            f" ms; ended by {self.ended_by}"
            + (f"; {self.mcap_messages} MCAP messages" if self.mcap_messages else "")
        )


class _LatencyProbe:
    """A sink placed after the UDP sink: records capture -> sent from its stamp."""

    #: Reads the UDP sink's send time only.
    wants_observations = False

    def __init__(self, udp: Any, stage: PredictingStage | None) -> None:
        self.udp = udp
        self.stage = stage
        self.lat_ms: list[float] = []
        self.proc_ms: list[float] = []
        self.steady = False  # latency recorded after the start-up (run_live sets it)

    def write(self, feedback: Any, observations: Any = None) -> None:
        t_sent = self.udp.last_send_ns
        if self.steady and feedback.t_capture_ns and t_sent:
            self.lat_ms.append((t_sent - feedback.t_capture_ns) * 1e-6)
        if self.stage is not None and feedback.t_publish_ns and t_sent:
            # learn how long pipeline-publish -> sendto takes, to predict to the send time
            d = max(0.0, (t_sent - feedback.t_publish_ns) * 1e-9)
            self.stage.send_allowance_s = 0.9 * self.stage.send_allowance_s + 0.1 * d

    def close(self) -> None:
        return None


@dataclass
class _LiveSinks:
    """The sinks of a live run: UDP (through the stage-aware adapter), the latency probe
    right after it, the MCAP recording and the caller's extra sinks, in that order."""

    udp: UdpSink
    probe: _LatencyProbe
    mcap: McapSink | None
    sinks: list[Any]

    @classmethod
    def open(
        cls,
        config: Any,
        camera: Any,
        names: Sequence[str],
        stage: PredictingStage,
        *,
        publish: str,
        bind: str | None,
        predict: bool,
        record: str | None,
        extra_sinks: Sequence[Any],
    ) -> _LiveSinks:
        ref = config.reference
        udp = UdpSink(
            publish,
            names,
            reference=ref.name if ref is not None else None,
            bind=bind,
            predicted=predict,
        )
        probe = _LatencyProbe(udp, stage)
        sinks: list[Any] = [_AgeAwareUdp(udp, stage), probe]
        mcap = None
        try:
            if record:
                mcap = McapSink(record, names, metadata=mcap_metadata(config, camera))
                sinks.append(mcap)
            sinks.extend(extra_sinks)
        except BaseException:
            udp.close()
            raise
        return cls(udp, probe, mcap, sinks)

    def report(self, rep: LiveReport) -> None:
        """Fill the report's datagram, recording and latency figures."""
        rep.datagrams_sent = self.udp.stats.sent
        rep.datagrams_dropped = self.udp.stats.dropped
        rep.mcap_messages = self.mcap.message_count if self.mcap is not None else 0
        rep.latency_ms = summary_ms(self.probe.lat_ms)
        rep.process_ms = summary_ms(self.probe.proc_ms)


def _frame_loop(
    pipe: LivePipeline,
    stage: PredictingStage,
    probe: _LatencyProbe,
    frames: Iterable[Frame],
    rep: LiveReport,
    t0: float,
    *,
    duration_s: float | None,
    max_frames: int | None,
    on_frame: Callable[[Any], None] | None,
) -> None:
    """Process frames until the source ends, ``duration_s`` or ``max_frames`` (sets
    ``rep.ended_by``); counts frames, source-side drops and the start-up in ``rep``."""
    last_index: int | None = None
    it = iter(frames)
    while True:
        if max_frames is not None and rep.frames >= max_frames:
            rep.ended_by = "max frames"
            return
        if duration_s is not None and time.monotonic() - t0 >= duration_s:
            rep.ended_by = "duration"
            return
        try:
            frame = next(it)
        except StopIteration:
            rep.ended_by = "source end"
            return
        if last_index is not None and frame.index > last_index + 1:
            if probe.steady:
                rep.dropped_frames += frame.index - last_index - 1
            else:
                rep.startup_dropped += frame.index - last_index - 1
        last_index = frame.index
        stage.capture_ns = frame.t_capture_ns
        a = time.perf_counter_ns()
        fb = pipe.process(frame)
        if probe.steady:
            probe.proc_ms.append((time.perf_counter_ns() - a) * 1e-6)
        elif pipe.ready and any(st.valid for st in fb.states.values()):
            # the first valid feedback ends the start-up (first detections, the
            # reference pose): latency and drops are counted from the next frame
            probe.steady = True
            rep.startup_frames = rep.frames + 1
            rep.startup_s = time.monotonic() - t0
        rep.frames += 1
        if rep.frames == _FREEZE_AFTER_FRAMES:
            gc.collect()
            gc.freeze()
        if on_frame is not None:
            on_frame(fb)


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
) -> LiveReport:
    """Run the live pipeline until the source ends, ``duration_s``, ``max_frames`` or Ctrl-C.

    Faults: if the source raises, the end-of-stream datagrams carry
    ``FLAG_SOURCE_ERROR``, every sink is closed (the MCAP file is complete), and the
    exception propagates after that (``ended_by`` in the report says which).

    ``clock_ns`` is the monotonic clock the prediction horizon is measured on (the time
    spent since a frame's ``t_capture_ns``; for tests).
    """
    ref = config.reference
    names = [
        t.name for t in config.targets if include_reference or ref is None or t.name != ref.name
    ]
    stage = PredictingStage(
        names,
        coast_s=coast_s,
        predict=predict,
        capture_offset_s=capture_offset_s,
        estimator_factory=estimator_factory,
        clock_ns=clock_ns,
        **dict(estimator_kwargs or {}),
    )
    out = _LiveSinks.open(
        config,
        camera,
        names,
        stage,
        publish=publish,
        bind=bind,
        predict=predict,
        record=record,
        extra_sinks=extra_sinks,
    )
    pipe = LivePipeline(
        tracker,
        config,
        camera,
        out.sinks,
        estimator=stage,
        pose_frames=pose_frames,
        include_reference=include_reference,
    )
    rep = LiveReport()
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
        if error is not None or not rep.ended_by:
            out.udp.end(error=True)
        pipe.close()  # closes every sink; the UDP sink sends end-of-stream datagrams
        _close_source(source)
    out.report(rep)
    if error is not None:
        raise error
    return rep


class _AgeAwareUdp:
    """UDP sink adapter: passes the stage's measured set and coasting ages, predicted t_s."""

    #: Passed on to the UDP sink.
    wants_observations = True

    def __init__(self, udp: Any, stage: PredictingStage) -> None:
        self.udp = udp
        self.stage = stage

    def write(self, feedback: Any, observations: Any = None) -> None:
        ts = [s.t_s for s in feedback.states.values() if s.valid and math.isfinite(s.t_s)]
        if ts and max(ts) != feedback.t_s:
            feedback = Feedback(
                feedback.seq,
                feedback.frame,
                max(ts),
                feedback.states,
                feedback.t_capture_ns,
                feedback.t_publish_ns,
            )
        self.udp.write(
            feedback,
            observations,
            age_ms=self.stage.age_ms,
            measured=sorted(self.stage.measured),
        )

    def close(self) -> None:
        self.udp.close()
