"""The :class:`Source` base class: an iterable of frames and a context manager."""

from __future__ import annotations

import os
from collections.abc import Iterator

from stvision.records import Frame

__all__ = ["Source"]

# Quiet FFmpeg's own stderr chatter about damaged packets: the sources report problems.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


class Source:
    """Base class: an iterable of frames and a context manager.

    Subclasses implement :meth:`_frames` and :meth:`close`.
    """

    #: Image size ``(width, height)`` when known before the first frame, else None.
    size: tuple[int, int] | None = None
    #: Number of frames when known in advance (an estimate for some containers), else None.
    frame_count: int | None = None
    #: Nominal frame rate (frames per second) when known, else None.
    fps: float | None = None
    #: A short name for messages (file name, device).
    name: str = "source"

    def __init__(self) -> None:
        self.problems: list[str] = []

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[Frame]:
        return self._frames()

    def _frames(self) -> Iterator[Frame]:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        """Release the underlying file or device; idempotent."""
