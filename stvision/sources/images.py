"""Image sequences (a folder or a glob pattern): :class:`ImageSequenceSource`.

Image files carry no time stamps: ``t_s = t0_s + index / fps`` (``fps`` required).
"""

from __future__ import annotations

import glob
import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from stvision.errors import InputError
from stvision.records import Frame
from stvision.sources.base import Source

__all__ = ["ImageSequenceSource", "IMAGE_SUFFIXES", "natural_key"]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp")


def natural_key(s: str) -> list[Any]:
    """Sort key that orders ``img2`` before ``img10`` (digit runs compare as numbers)."""
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", s)]


class ImageSequenceSource(Source):
    """Frames from a folder of images or a glob pattern, in natural order.

    Parameters
    ----------
    pattern : str or Path
        A folder (every image file in it) or a glob pattern (``frames/IMG*.jpg``).
    fps : float
        Frame rate; required (image files carry no time stamps).
    grey : bool
        Yield single-channel images.
    t0_s : float
        Time of the first image.

    Unreadable images are skipped with a warning (their index stays free).
    """

    def __init__(
        self, pattern: str | Path, fps: float | None, *, grey: bool = False, t0_s: float = 0.0
    ) -> None:
        super().__init__()
        p = Path(pattern)
        if p.is_dir():
            files = [f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file()]
        else:
            files = [Path(f) for f in glob.glob(str(pattern)) if Path(f).is_file()]
        if not files:
            raise InputError(f"no images found at {pattern}")
        if fps is None or not fps > 0:
            raise InputError(f"an image sequence needs --fps (frame rate), for {pattern}")
        self.files = sorted(files, key=lambda f: natural_key(str(f)))
        self.fps = float(fps)
        self.grey = grey
        self.t0_s = float(t0_s)
        self.frame_count = len(self.files)
        self.name = str(pattern)
        self.last_good: tuple[int, float] | None = None
        self.decoded = 0
        self.skipped = 0

    def _frames(self) -> Iterator[Frame]:
        import cv2

        flag = cv2.IMREAD_GRAYSCALE if self.grey else cv2.IMREAD_COLOR
        for i, f in enumerate(self.files):
            image = cv2.imread(str(f), flag)
            if image is None:
                lg = self.last_good
                where = f"last good frame {lg[0]}" if lg else "no good frame yet"
                msg = f"cannot read image {f} ({where}); skipped"
                self.problems.append(msg)
                log.warning("%s", msg)
                self.skipped += 1
                continue
            if self.size is None:
                self.size = (image.shape[1], image.shape[0])
            t_s = self.t0_s + i / self.fps
            self.decoded += 1
            self.last_good = (i, t_s)
            yield Frame(i, t_s, image, 0)
