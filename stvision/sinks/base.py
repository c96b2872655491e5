"""The sink interface: where estimated states go (CSV, MCAP, plot, UDP).

A sink receives one :class:`~stvision.records.Feedback` per frame, optionally with the
raw pixel observations of that frame, and must make what it has received durable on
``close()`` (also on Ctrl-C: the pipeline calls ``close`` in a ``finally``). Sinks never
block the pipeline for long (a live UDP sink drops rather than waits).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

from stvision.records import Feedback, Observation

__all__ = ["Sink", "BackgroundSink"]


@runtime_checkable
class Sink(Protocol):
    """Protocol of a sink (see module docstring)."""

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        """Record one frame's states (and, optionally, its raw observations by target name)."""
        ...

    def close(self) -> None:
        """Flush and close; idempotent."""
        ...


class BackgroundSink:
    """Run another sink's ``write`` in a worker thread, so the caller never waits on it.

    For recorders in the live path (MCAP: JSON encoding, chunk compression, disk writes):
    the frame loop hands each record to a bounded queue and goes on. If the recorder
    falls behind by more than ``max_queue`` frames, further frames are dropped and
    counted (``dropped``) rather than stalling the measurement; ``close()`` drains the
    queue, then closes the wrapped sink.

    Parameters
    ----------
    sink : Sink
        The sink to run in the background.
    max_queue : int
        Frames that may wait (e.g. 10 s at 240 frames/s).
    """

    _STOP = object()

    def __init__(self, sink: Sink, max_queue: int = 2400) -> None:
        import queue
        import threading

        self.sink = sink
        self.dropped = 0
        self._q: queue.Queue = queue.Queue(maxsize=max(1, int(max_queue)))
        self._error: BaseException | None = None
        self._closed = False
        self._t = threading.Thread(target=self._run, name="stvision-sink", daemon=True)
        self._t.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is self._STOP:
                return
            if self._error is not None:
                continue
            try:
                self.sink.write(*item)
            except BaseException as exc:  # reported on close
                self._error = exc

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        import queue

        try:
            self._q.put_nowait((feedback, observations))
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        """Drain the queue, close the wrapped sink; re-raise an error of the worker."""
        if self._closed:
            return
        self._closed = True
        self._q.put(self._STOP)
        self._t.join()
        try:
            self.sink.close()
        finally:
            if self.dropped:
                import logging

                logging.getLogger(__name__).warning(
                    "%s fell behind: %d frame(s) not recorded",
                    type(self.sink).__name__,
                    self.dropped,
                )
        if self._error is not None:
            raise self._error

    def __getattr__(self, name: str) -> object:  # e.g. path, flush of the wrapped sink
        return getattr(self.sink, name)
