"""The sinks of a live run around the UDP feed: :class:`LiveSinks` opens them in order
(the UDP sink through :class:`AgeAwareUdp`, :class:`LatencyProbe` right after it, then the
recording, its images and the caller's extra sinks, each a :class:`SecondarySink` whose
failure never stops the feed); :func:`stvision.live.run_live` drives them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from stvision.live_views import EventLog, McapImageTap
from stvision.recording import mcap_metadata
from stvision.records import Feedback, Frame
from stvision.sinks.images import FrameImages
from stvision.sinks.mcap import McapSink
from stvision.sinks.udp import UdpSink
from stvision.stats import summary_ms

__all__ = ["LatencyProbe", "LiveSinks", "SecondarySink", "AgeAwareUdp"]

log = logging.getLogger(__name__)

_MAX_ALL_LATENCIES = 200_000  # latencies kept for the fallback figures (~1.6 MB)


class LatencyProbe:
    """A sink placed after the UDP sink: records capture -> sent from its stamp."""

    #: Reads the UDP sink's send time only.
    wants_observations = False

    def __init__(self, udp: Any, stage: Any) -> None:
        self.udp = udp
        self.stage = stage
        self.lat_ms: list[float] = []
        #: every datagram's latency, start-up included (bounded: the report falls back to
        #: it when no valid feedback was ever sent, so the figures are never empty)
        self.all_lat_ms: list[float] = []
        self.proc_ms: list[float] = []
        self.steady = False  # latency recorded after the start-up (run_live sets it)
        self._sent = 0

    def write(self, feedback: Any, observations: Any = None) -> None:
        t_sent = self.udp.last_send_ns
        sent = self.udp.stats.sent
        fresh, self._sent = sent > self._sent, sent  # this frame's datagram went out
        if fresh and feedback.t_capture_ns and t_sent:
            lat = (t_sent - feedback.t_capture_ns) * 1e-6
            if self.steady:
                self.lat_ms.append(lat)
            if len(self.all_lat_ms) < _MAX_ALL_LATENCIES:
                self.all_lat_ms.append(lat)
        if self.stage is not None and feedback.t_publish_ns and t_sent:
            # learn how long pipeline-publish -> sendto takes, to predict to the send time
            d = max(0.0, (t_sent - feedback.t_publish_ns) * 1e-9)
            self.stage.send_allowance_s = 0.9 * self.stage.send_allowance_s + 0.1 * d

    def close(self) -> None:
        return None


@dataclass
class LiveSinks:
    """The sinks of a live run: UDP (through the stage-aware adapter), the latency probe
    right after it, the MCAP recording and the caller's extra sinks, in that order."""

    udp: UdpSink
    probe: LatencyProbe
    mcap: McapSink | None
    sinks: list[Any]
    #: sinks offered each frame after its datagram went out (images)
    taps: list[Any] = field(default_factory=list)

    @classmethod
    def open(
        cls,
        config: Any,
        camera: Any,
        names: Sequence[str],
        stage: Any,
        *,
        publish: str,
        bind: str | None,
        predict: bool,
        record: str | None,
        extra_sinks: Sequence[Any],
        key: bytes | None = None,
        record_images_hz: float = 0.0,
        record_positions: bool = False,
    ) -> LiveSinks:
        ref = config.reference
        udp = UdpSink(
            publish,
            names,
            reference=ref.name if ref is not None else None,
            bind=bind,
            predicted=predict,
            key=key,
        )
        probe = LatencyProbe(udp, stage)
        sinks: list[Any] = [AgeAwareUdp(udp, stage), probe]
        mcap = None
        try:
            if record:
                mcap = McapSink(
                    record,
                    names,
                    metadata=mcap_metadata(config, camera),
                    positions=record_positions,
                )
                sinks.append(SecondarySink(mcap, "the MCAP recording"))
                if record_images_hz > 0:
                    images = FrameImages(record_images_hz, names, [])
                    mcap.attach_images(images)
                    sinks.append(SecondarySink(McapImageTap(images, mcap.log_time_ns), "images"))
            sinks.extend(SecondarySink(x, type(x).__name__) for x in extra_sinks)
        except BaseException:
            udp.close()
            if mcap is not None:
                mcap.abort()
            raise
        taps = [
            s for s in sinks if callable(getattr(getattr(s, "sink", None), "offer_frame", None))
        ]
        return cls(udp, probe, mcap, sinks, taps)

    def event_log(self) -> EventLog | None:
        """A handler forwarding the run's warnings to the sinks that log events."""
        targets = [
            s.sink.log_event
            for s in self.sinks
            if callable(getattr(getattr(s, "sink", None), "log_event", None))
        ]
        return EventLog(targets).attach() if targets else None

    def report(self, rep: Any) -> None:
        """Fill the report's datagram, recording and latency figures."""
        rep.datagrams_sent = self.udp.stats.sent
        rep.datagrams_dropped = self.udp.stats.dropped
        rep.mcap_messages = self.mcap.message_count if self.mcap is not None else 0
        rep.sink_errors = [s.error for s in self.sinks if getattr(s, "error", "")]
        rep.session = self.udp.encoder.session
        rep.datagrams_refused = self.udp.stats.refused
        if self.probe.lat_ms or not self.probe.all_lat_ms:
            rep.latency_ms = summary_ms(self.probe.lat_ms)
            rep.latency_scope = "steady"
        else:  # no valid feedback was ever sent: the latency of every datagram sent
            rep.latency_ms = summary_ms(self.probe.all_lat_ms)
            rep.latency_scope = "all frames: no valid feedback was sent"
        rep.process_ms = summary_ms(self.probe.proc_ms)


class SecondarySink:
    """A sink whose failure must never stop the feed (the recording, extra sinks).

    The first exception of its ``write`` or ``close`` is logged once, the sink is disabled
    (a recording keeps its ``NAME.part``, whose complete chunks ``stvision recover`` reads)
    and :attr:`error` says what happened; the UDP stream goes on.
    """

    def __init__(self, sink: Any, label: str) -> None:
        self.sink = sink
        self.label = label
        self.error = ""
        self.wants_observations = bool(getattr(sink, "wants_observations", False))

    def _fail(self, exc: BaseException) -> None:
        part = getattr(self.sink, "part_path", None)
        keep = f" ({part} keeps what was written)" if part is not None else ""
        self.error = f"{self.label} stopped: {exc}{keep}; the feed went on"
        log.error("%s", self.error)
        abort = getattr(self.sink, "abort", None)
        try:
            if callable(abort):
                try:
                    abort(keep_part=True)
                except TypeError:
                    abort()
        except Exception:  # noqa: BLE001 - already failed; nothing more to do
            pass

    def write(self, feedback: Any, observations: Any = None) -> None:
        if self.error:
            return
        try:
            self.sink.write(feedback, observations)
        except Exception as exc:  # noqa: BLE001 - any failure disables this sink only
            self._fail(exc)

    def close(self) -> None:
        if self.error:
            return
        try:
            self.sink.close()
        except Exception as exc:  # noqa: BLE001
            self._fail(exc)

    def offer_frame(self, frame: Frame) -> None:
        """Forward a frame to a sink that takes frames (images), while it works."""
        if self.error:
            return
        try:
            self.sink.offer_frame(frame)
        except Exception as exc:  # noqa: BLE001
            self._fail(exc)


class AgeAwareUdp:
    """UDP sink adapter: passes the stage's measured set and coasting ages, predicted t_s."""

    #: Passed on to the UDP sink.
    wants_observations = True

    def __init__(self, udp: Any, stage: Any) -> None:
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
