"""What a live run shows people besides the feed: frame images for the recording, and its
warnings as ``foxglove.Log`` messages (:func:`stvision.live.run_live` wires them).

- :class:`McapImageTap`: a sink that remembers the last frame's feedback and observations
  and, once the frame's datagram has gone out, offers the frame to a
  :class:`~stvision.sinks.images.FrameImages` attached to the recording (encoded in its
  own thread).
- :class:`EventLog`: a :class:`logging.Handler` forwarding the run's warnings and errors to
  the recording and the live view (``log_event(level, text)``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from stvision.records import Feedback, Frame, Observation

__all__ = ["McapImageTap", "EventLog"]


class McapImageTap:
    """Frames at a low rate, with the tracked targets, into the MCAP recording.

    Parameters
    ----------
    images : FrameImages
        Attached to the recording (:meth:`stvision.sinks.mcap.McapSink.attach_images`).
    log_time_ns : callable
        The recording's ``log_time`` of a frame's feedback.
    """

    #: The annotations are the observations.
    wants_observations = True

    def __init__(self, images: Any, log_time_ns: Callable[[Feedback], int]) -> None:
        self.images = images
        self.log_time_ns = log_time_ns
        self._last: tuple[Feedback, Mapping[str, Observation] | None] | None = None

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        self._last = (feedback, observations)

    def offer_frame(self, frame: Frame) -> None:
        """Called after the frame's datagram was sent."""
        if self._last is None or self._last[0].frame != frame.index:
            return
        fb, obs = self._last
        self.images.offer(frame, self.log_time_ns(fb), obs or {})

    def close(self) -> None:
        self.images.close()


class EventLog(logging.Handler):
    """Forward log records (WARNING and above) to ``log_event(level, text)`` callables."""

    def __init__(self, targets: Sequence[Callable[[str, str], None]]) -> None:
        super().__init__(level=logging.WARNING)
        self.targets = list(targets)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
        except Exception:  # noqa: BLE001 - a bad log call must not stop the run
            return
        for t in self.targets:
            try:
                t(record.levelname, text)
            except Exception:  # noqa: BLE001 - a view never stops the measurement
                pass

    def attach(self, logger: str = "stvision") -> EventLog:
        logging.getLogger(logger).addHandler(self)
        return self

    def detach(self, logger: str = "stvision") -> None:
        logging.getLogger(logger).removeHandler(self)
