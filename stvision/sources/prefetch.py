"""Decode ahead in a background thread: :class:`Prefetch`."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterable
from typing import Any

from stvision.records import Frame

__all__ = ["Prefetch"]


class Prefetch:
    """Frames of ``source`` decoded ahead in a thread (bounded queue: constant memory).

    OpenCV's decoder and the trackers release the GIL, so on two cores decoding overlaps
    tracking. An exception raised by the source is re-raised to the consumer after the
    frames decoded before it.

    Parameters
    ----------
    source : iterable of Frame
    depth : int
        Frames held decoded ahead (at least 1).

    Attributes
    ----------
    decode_s : float
        Time spent producing frames (s), accumulated by the thread.
    """

    _END = object()

    def __init__(self, source: Iterable[Frame], depth: int = 4) -> None:
        self._q: queue.Queue[Any] = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self.decode_s = 0.0
        self._err: BaseException | None = None
        self._it = iter(source)
        self._t = threading.Thread(target=self._run, name="stvision-decode", daemon=True)
        self._t.start()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                t = time.perf_counter()
                try:
                    fr = next(self._it)
                except StopIteration:
                    break
                self.decode_s += time.perf_counter() - t
                if not self._put(fr):
                    return
        except BaseException as exc:  # handed to the consumer
            self._err = exc
        self._put(self._END)

    def __iter__(self) -> Prefetch:
        return self

    def __next__(self) -> Frame:
        item = self._q.get()
        if item is self._END:
            if self._err is not None:
                raise self._err
            raise StopIteration
        return item

    def close(self) -> None:
        """Stop the thread (waits up to 5 s for it)."""
        self._stop.set()
        self._t.join(timeout=5.0)
