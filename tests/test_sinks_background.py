"""BackgroundSink: a recorder off the frame loop."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from stvision.records import Feedback
from stvision.sinks.base import BackgroundSink


class _Slow:
    def __init__(self, delay_s: float = 0.0, fail_at: int | None = None) -> None:
        self.got: list[int] = []
        self.closed = False
        self.delay_s = delay_s
        self.fail_at = fail_at
        self.gate = threading.Event()

    def write(self, feedback, observations=None) -> None:
        self.gate.wait(5.0)
        time.sleep(self.delay_s)
        if self.fail_at is not None and feedback.seq == self.fail_at:
            raise OSError("disk full")
        self.got.append(feedback.seq)

    def close(self) -> None:
        self.closed = True


def _fb(i: int) -> Feedback:
    return Feedback(i, i, i / 240, {})


def test_order_kept_and_close_drains() -> None:
    inner = _Slow()
    inner.gate.set()
    s = BackgroundSink(inner)
    for i in range(500):
        s.write(_fb(i))
    s.close()
    assert inner.got == list(range(500)) and inner.closed and s.dropped == 0
    s.close()  # idempotent


def test_never_blocks_the_caller_and_counts_drops() -> None:
    inner = _Slow()  # blocked until the gate opens
    s = BackgroundSink(inner, max_queue=10)
    t0 = time.perf_counter()
    for i in range(100):
        s.write(_fb(i))
    assert time.perf_counter() - t0 < 0.5  # the writer is stuck, the caller is not
    inner.gate.set()
    s.close()
    assert s.dropped == 100 - len(inner.got) and 10 <= len(inner.got) <= 11
    assert np.all(np.diff(inner.got) > 0)


def test_worker_error_is_raised_on_close_and_sink_still_closed() -> None:
    inner = _Slow(fail_at=3)
    inner.gate.set()
    s = BackgroundSink(inner)
    for i in range(10):
        s.write(_fb(i))
    with pytest.raises(OSError, match="disk full"):
        s.close()
    assert inner.closed and inner.got == [0, 1, 2]
