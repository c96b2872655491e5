"""A live run says when it falls behind, and why; latency figures stay real; a receiver
that is gone is counted, not reported as an error."""

from __future__ import annotations

import logging
import math
import socket
import time

import pytest

from stvision.feedback_client import FeedbackReceiver
from stvision.live import run_live
from stvision.live_timing import BehindWatch
from stvision.records import Frame
from stvision.sinks.udp import UdpSink
from stvision.sources import PacingStats, paced
from stvision.synth.sources import periodic_synthetic_clip

FPS = 120.0


@pytest.fixture(scope="module")
def clip():
    return periodic_synthetic_clip(fps=FPS, cycle_frames=24, width=640, height=360)


class _SlowSource:
    """A file-like source whose frames take ``decode_s`` each to produce (a slow decoder)."""

    def __init__(self, images, n: int, decode_s: float, fps: float = FPS) -> None:
        self.images, self.n, self.decode_s, self.fps = images, n, decode_s, fps

    def __iter__(self):
        for i in range(self.n):
            time.sleep(self.decode_s)
            yield Frame(i, i / self.fps, self.images[i % len(self.images)])


class _Paced:
    def __init__(self, frames, stats) -> None:
        self._it, self.pacing = frames, stats

    def __iter__(self):
        return iter(self._it)


class _SlowTracker:
    """A tracker taking ``extra_s`` more per frame (a CPU-bound pipeline)."""

    def __init__(self, inner, extra_s: float) -> None:
        self.inner, self.extra_s = inner, extra_s

    def track(self, frame):
        t = time.perf_counter() + self.extra_s
        while time.perf_counter() < t:  # busy, as tracking is
            pass
        return self.inner.track(frame)


def _tracker(clip):
    from stvision.track import make_tracker

    _, cam, cfg, _ = clip
    return make_tracker(cfg, camera=cam, refine=False)


def _run(clip, source, tracker, rx):
    _, cam, cfg, _ = clip
    return run_live(
        source,
        tracker,
        cfg,
        cam,
        publish=f"udp://127.0.0.1:{rx.address[1]}",
        estimator_kwargs={"rate_hz": FPS, "bandwidth_hz": 20.0},
    )


@pytest.mark.slow
def test_decode_bound_file_is_warned_once_with_its_cause(clip, caplog) -> None:
    images = clip[0]
    stats = PacingStats()
    # 25 ms to decode each frame of a 120 frames/s file: at most 40 frames/s
    src = _Paced(paced(_SlowSource(images, 110, 0.025), stats=stats), stats)
    with caplog.at_level(logging.WARNING), FeedbackReceiver() as rx:
        rep = _run(clip, src, _tracker(clip), rx)
    warnings = [r.getMessage() for r in caplog.records if "falling behind" in r.getMessage()]
    assert len(warnings) == 1, warnings
    assert rep.timing.bound == "decode-bound"
    assert rep.timing.achieved_fps < 45 and rep.timing.source_fps == pytest.approx(FPS, rel=0.01)
    assert rep.timing.decode_ms > 20 and rep.timing.process_ms < rep.timing.decode_ms
    # a frame handled more than the coasting limit (50 ms) after capture publishes nothing valid
    assert rep.timing.stale_frames > 50
    # datagrams were sent: the latency figures are real numbers, and say what they cover
    assert rep.datagrams_sent > 0
    assert math.isfinite(rep.latency_ms["median"]) and rep.latency_ms["median"] > 100
    assert "stale frames" in rep.text() and "FELL BEHIND (decode-bound" in rep.text()


@pytest.mark.slow
def test_cpu_bound_pipeline_is_named(clip, caplog) -> None:
    images = clip[0]
    stats = PacingStats()
    src = _Paced(paced(_SlowSource(images, 130, 0.0), stats=stats), stats)
    with caplog.at_level(logging.WARNING), FeedbackReceiver() as rx:
        rep = _run(clip, src, _SlowTracker(_tracker(clip), 0.025), rx)
    assert rep.timing.bound == "CPU-bound", rep.text()
    assert sum("falling behind" in r.getMessage() for r in caplog.records) == 1


@pytest.mark.slow
def test_a_run_that_keeps_up_gives_no_warning(clip, caplog) -> None:
    images = clip[0]
    stats = PacingStats()
    # 15 frames/s leaves ~66 ms per frame: kept up on any machine, loaded or not
    src = _Paced(paced(_SlowSource(images, 50, 0.0, fps=15.0), stats=stats), stats)
    with caplog.at_level(logging.WARNING), FeedbackReceiver() as rx:
        rep = _run(clip, src, _tracker(clip), rx)
    assert not any("falling behind" in r.getMessage() for r in caplog.records)
    assert rep.timing.warning == "" and rep.timing.stale_frames == 0
    assert rep.latency_scope == "steady"


def test_behind_watch_on_a_known_timeline() -> None:
    """An analytic timeline: a 100 frames/s source handled at 25 frames/s, 30 ms of each
    40 ms frame spent decoding."""
    w = BehindWatch(0.05, pacing=None)
    wall = 0.0
    for k in range(200):
        lag = wall - k * 0.01  # frame k was due at k / 100 s
        w.frame(
            k, k * 0.01, wall_s=wall, lag_s=lag, t_next_s=0.03, t_process_s=0.01, stale=lag > 0.05
        )
        wall += 0.04
    s = w.finish()
    assert s.source_fps == pytest.approx(100.0)
    assert s.achieved_fps == pytest.approx(25.0, rel=0.05)
    assert s.bound == "source-bound"  # not paced: the time in the source is not known as decoding
    assert s.decode_ms == pytest.approx(30.0) and s.process_ms == pytest.approx(10.0)
    assert "25" in s.warning and "100.0 frames/s" in s.warning


def _dead_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_nobody_listening_is_counted_and_logged_once_at_info(caplog) -> None:
    port = _dead_port()  # bound then closed: the host answers "port unreachable"
    with caplog.at_level(logging.DEBUG, logger="stvision.sinks.udp"):
        with UdpSink(f"udp://127.0.0.1:{port}", ["a"]) as sink:
            for _ in range(20):
                sink.send_bytes(b"x" * 32)
                time.sleep(0.001)
    assert sink.stats.refused > 0
    assert sink.stats.refused <= sink.stats.dropped
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    info = [r for r in caplog.records if "nobody is listening" in r.getMessage()]
    assert len(info) == 1 and info[0].levelno == logging.INFO
