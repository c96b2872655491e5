"""A run's duration honoured while the frame source delivers nothing.

:class:`Deadline` wraps the ``next`` of a frame loop: from ``t0 + duration_s`` on, a source
that blocks (a camera that stopped sending, a pacing loop that cannot keep up) is
interrupted with :class:`SourceSilent`, so ``stvision live --duration-s`` ends on time.

References
----------
POSIX.1-2017, ``setitimer`` and ``sigaction`` (``SA_RESTART``); Python's PEP 475 (system
calls interrupted by a signal are retried after its handler runs).
"""

from __future__ import annotations

import time
from typing import Any

__all__ = ["Deadline", "SourceSilent"]


class SourceSilent(Exception):
    """Raised inside a blocked source when the run's duration is over (:class:`Deadline`)."""


class Deadline:
    """End a run at ``t0 + duration_s`` even while the source delivers no frame.

    In the main thread, a ``SIGALRM`` interval timer fires from the deadline on every 0.1 s;
    its handler raises :class:`SourceSilent` only while the loop waits in the source's
    ``next`` (never inside the pipeline or a sink). The signal restarts interrupted system
    calls (``SA_RESTART``), so a source blocked in C (a camera read) is stopped when that read
    returns; one waiting in Python (pacing, a queue) at once. Elsewhere (another thread, no
    duration) it is a plain ``next``.
    """

    def __init__(self, t0: float, duration_s: float | None) -> None:
        self.t0, self.duration_s = t0, duration_s
        self.waiting = False
        self.waited_s = 0.0
        self._t_wait = 0.0
        self._old: Any = None
        self._armed = False

    def __enter__(self) -> Deadline:
        import signal
        import threading

        if (
            self.duration_s is None
            or threading.current_thread() is not threading.main_thread()
            or not hasattr(signal, "setitimer")
        ):
            return self
        remaining = max(1e-3, self.t0 + self.duration_s - time.monotonic())
        self._old = signal.signal(signal.SIGALRM, self._on_alarm)
        signal.siginterrupt(signal.SIGALRM, False)
        signal.setitimer(signal.ITIMER_REAL, remaining, 0.1)
        self._armed = True
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        if self._armed:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, self._old)
            self._armed = False

    def _on_alarm(self, signum: int, frame: Any) -> None:
        if self.waiting and time.monotonic() - self.t0 >= self.duration_s:  # type: ignore[operator]
            self.waiting = False
            self.waited_s = time.monotonic() - self._t_wait
            raise SourceSilent

    def next(self, it: Any) -> Any:
        """``next(it)``, interrupted by the deadline (:class:`SourceSilent`)."""
        self._t_wait = time.monotonic()
        self.waiting = True
        try:
            return next(it)
        finally:
            self.waiting = False
