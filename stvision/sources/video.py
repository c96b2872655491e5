"""Video files decoded by OpenCV (FFmpeg backend): :class:`VideoSource`.

``Frame.t_s`` is the container's presentation time stamp of the frame
(``CAP_PROP_POS_MSEC``, exact on variable-rate files), relative to the first frame's
stamp, plus ``t_offset_s``. Containers do not record exposure; a camera's recording is
usually stamped at the start of each exposure, so ``t_offset_s`` = half the exposure makes
``t_s`` the mid-exposure time (:func:`stvision.sources.exposure_shift`, from the camera
file's ``exposure_s`` or ``--exposure-ms``); without it the stamp is taken as the
mid-exposure time. A constant offset does not change displacement histories. With ``fps``
given (the CLI's ``--fps``), ``t_s = index / fps`` instead (for files whose stamps are
missing or wrong, e.g. high-speed footage stored at a playback rate).

Corrupt or truncated files: every frame that decodes is kept, undecodable frames are
skipped (their index is kept free, so indices stay aligned with the file), and a warning
names the last good frame; :attr:`VideoSource.problems` lists them.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from stvision.errors import InputError
from stvision.imaging import to_grey
from stvision.records import Frame
from stvision.sources.base import Source

__all__ = ["VideoSource", "VIDEO_SUFFIXES"]

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mkv", ".mp4", ".avi", ".mov", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")


def _quiet_open(path: str, threads: int | None = None) -> Any:
    """``cv2.VideoCapture(path)`` without OpenCV's own warnings (we report problems).

    ``threads`` sets the decoder's thread count (None: FFmpeg's default).
    """
    import cv2

    lg = getattr(getattr(cv2, "utils", None), "logging", None)
    old = None
    if lg is not None:
        try:
            old = lg.getLogLevel()
            lg.setLogLevel(lg.LOG_LEVEL_ERROR)
        except Exception:  # pragma: no cover - logging API absent
            old = None
    try:
        params = [] if threads is None else [cv2.CAP_PROP_N_THREADS, int(threads)]
        return cv2.VideoCapture(path, cv2.CAP_FFMPEG, params)
    finally:
        if old is not None:
            lg.setLogLevel(old)


_GREY_FOURCCS = {"Y800", "GREY", "Y8  "}


def _codec_is_grey(cap: Any) -> bool:
    """Whether the decoder's output pixel format is single-channel grey."""
    import cv2

    code = int(cap.get(cv2.CAP_PROP_CODEC_PIXEL_FORMAT) or 0)
    fourcc = "".join(chr((code >> (8 * k)) & 0xFF) for k in range(4))
    return fourcc in _GREY_FOURCCS


class VideoSource(Source):
    """Frames of a video file decoded by OpenCV (FFmpeg backend).

    Parameters
    ----------
    path : str or Path
        Video file (mkv, mp4, avi, ...).
    fps : float, optional
        Override: ``t_s = index / fps`` instead of the container's time stamps.
    grey : bool
        Yield single-channel ``uint8`` images (trackers work on grey).
    t_offset_s : float
        Constant added to every time stamp (see module docstring).
    max_bad_frames : int
        Consecutive undecodable frames tolerated before the file is considered to end.
    start_frame, stop_frame : int, optional
        Read only frames ``start_frame .. stop_frame - 1`` (a segment, for parallel
        extraction: see :func:`stvision.pipeline.run_offline_segments`). Frame indices and
        times stay those of the whole file.
    t_first_s : float, optional
        Container stamp (s) of the file's frame 0, the origin of ``t_s``; needed when
        ``start_frame > 0`` (see :meth:`probe_seeking`).
    decode_threads : int, optional
        Decoder threads (None: FFmpeg's default); 1 when several processes share the cores.

    Raises
    ------
    InputError
        If the file is missing or cannot be opened as a video.
    """

    def __init__(
        self,
        path: str | Path,
        fps: float | None = None,
        *,
        grey: bool = False,
        t_offset_s: float = 0.0,
        max_bad_frames: int = 50,
        start_frame: int = 0,
        stop_frame: int | None = None,
        t_first_s: float | None = None,
        decode_threads: int | None = None,
    ) -> None:
        import cv2

        super().__init__()
        if start_frame < 0 or (stop_frame is not None and stop_frame <= start_frame):
            raise InputError(f"bad frame range {start_frame}:{stop_frame}")
        if start_frame > 0 and t_first_s is None and fps is None:
            raise InputError("a segment starting after frame 0 needs t_first_s (or fps)")
        self.start_frame = int(start_frame)
        self.stop_frame = stop_frame
        self._t_first_s = t_first_s
        self.path = Path(path)
        self.name = self.path.name
        if not self.path.exists():
            raise InputError(f"video not found: {self.path}")
        if not self.path.is_file():
            raise InputError(f"not a video file: {self.path}")
        if not os.access(self.path, os.R_OK):
            raise InputError(f"cannot read video {self.path}: permission denied")
        if fps is not None and not fps > 0:
            raise InputError(f"--fps must be > 0, got {fps}")
        self._cap = _quiet_open(str(self.path), decode_threads)
        if not self._cap.isOpened():
            self._cap.release()
            raise InputError(
                f"cannot open video {self.path} (not a video, or corrupt/truncated beyond repair)"
            )
        self._fps_override = fps
        self.grey = grey
        if grey and _codec_is_grey(self._cap):
            # a grey video is otherwise expanded to BGR by FFmpeg and converted back here
            self._cap.set(cv2.CAP_PROP_CONVERT_RGB, 0.0)
        self.t_offset_s = float(t_offset_s)
        self.max_bad_frames = int(max_bad_frames)
        n = self._cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self.frame_count = int(n) if n and n > 0 else None
        nominal = self._cap.get(cv2.CAP_PROP_FPS)
        self.container_fps = float(nominal) if nominal and nominal > 0 else None
        self.fps = fps if fps is not None else self.container_fps
        w, h = (
            int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )
        self.size = (w, h) if w > 0 and h > 0 else None
        self.decoded = 0
        self.skipped = 0
        self.last_good: tuple[int, float] | None = None
        self.timestamps = "fps override" if fps is not None else "container"

    @property
    def decodes_grey(self) -> bool:
        """Whether the decoder itself outputs single-channel grey (no BGR expansion)."""
        return self._cap is not None and _codec_is_grey(self._cap)

    def _snap(self, index: int, t_s: float, t_ms: float) -> float:
        """Undo the container's time-stamp quantisation on constant-rate stretches.

        Matroska and most muxers store stamps in whole milliseconds: at 120 frames/s the
        steps alternate 8, 8, 9 ms, a +-0.5 ms jitter that a Kalman filter turns into
        acceleration noise (0.5 ms at 300 mm/s is 0.15 mm). While every stamp is a whole
        number of milliseconds and lies within half a millisecond of the nominal-rate grid
        through the last anchor, the grid time is used; a stamp off the grid (a variable
        frame rate, a dropped frame) becomes the new anchor, so real timing is kept.
        """
        fps = self.container_fps
        whole_ms = abs(t_ms - round(t_ms)) < 1e-6
        if fps is None or not whole_ms:
            self._anchor = None
            return t_s
        if self._anchor is not None:
            i0, t0 = self._anchor
            grid = t0 + (index - i0) / fps
            if abs(grid - t_s) <= 0.5e-3 + 1e-9:
                if not self._snapping:
                    self._snapping = True
                    log.info(
                        "%s: millisecond time stamps snapped to the %.6g fps grid", self.name, fps
                    )
                    self.timestamps = "container, ms quantisation removed (nominal-rate grid)"
                return grid
        self._anchor = (index, t_s)
        return t_s

    def _frames(self) -> Iterator[Frame]:
        import cv2

        self._anchor: tuple[int, float] | None = None
        self._snapping = False

        cap = self._cap
        if cap is None:
            return
        index = self.start_frame
        if index > 0:
            cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            if int(round(cap.get(cv2.CAP_PROP_POS_FRAMES))) != index:
                raise InputError(f"{self.name}: cannot seek to frame {index}")
            # the whole file's millisecond grid through frame 0 (see _snap)
            self._anchor = (0, 0.0)
        bad_run = 0
        t_first: float | None = self._t_first_s
        t_prev = -np.inf
        while self.stop_frame is None or index < self.stop_frame:
            ok, image = cap.read()
            if not ok or image is None:
                # a failed read either is the end or an undecodable frame: retry a little
                if self.frame_count is not None and index + bad_run >= self.frame_count:
                    break
                bad_run += 1
                if bad_run > self.max_bad_frames:
                    break
                continue
            if bad_run:
                self.skipped += bad_run
                index += bad_run
                self._warn_skip(bad_run)
                bad_run = 0
            t_s, t_first = self._stamp(cap, index, t_first, t_prev)
            t_prev = t_s
            if self.grey:
                image = to_grey(image)
            self.decoded += 1
            self.last_good = (index, t_s)
            yield Frame(index, t_s + self.t_offset_s, image, 0)
            index += 1
        if self.stop_frame is None:
            self._check_end(index)

    def _stamp(
        self, cap: Any, index: int, t_first: float | None, t_prev: float
    ) -> tuple[float, float | None]:
        """``(t_s, t_first)`` of the frame just read: its container stamp relative to the
        first one (snapped, see :meth:`_snap`), or ``index / fps`` with an fps override or
        once the container's stamps stop increasing."""
        import cv2

        if self._fps_override is not None:
            return index / self._fps_override, t_first
        t_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
        t_raw = t_ms / 1000.0
        if t_first is None:
            t_first = t_raw
        t_s = self._snap(index, t_raw - t_first, t_ms)
        if not t_s > t_prev and index > 0:
            # container without usable stamps: fall back to the nominal rate
            if self.container_fps is None:
                raise InputError(
                    f"{self.path}: the container has no frame time stamps and no "
                    "frame rate; give --fps"
                )
            log.warning(
                "%s: non-increasing container time stamps at frame %d; using index / %.6g fps",
                self.name,
                index,
                self.container_fps,
            )
            self._fps_override = self.container_fps
            self.timestamps = "nominal fps (container stamps unusable)"
            t_s = index / self._fps_override
        return t_s, t_first

    def probe_seeking(self) -> tuple[bool, float]:
        """``(seekable, t_first_s)``: whether frame-exact seeking works on this file (seek to
        the middle, read, check the frame position and time stamp) and frame 0's stamp."""
        import cv2

        probe = _quiet_open(str(self.path), 1)
        try:
            probe.grab()
            t0 = probe.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            n = self.frame_count
            if n is None or n < 3:
                return False, t0
            k = n // 2
            probe.set(cv2.CAP_PROP_POS_FRAMES, k)
            ok = probe.grab()
            at = int(round(probe.get(cv2.CAP_PROP_POS_FRAMES)))
            t_ms = probe.get(cv2.CAP_PROP_POS_MSEC)
        finally:
            probe.release()
        fps = self.container_fps
        on_time = fps is None or abs(t_ms / 1000.0 - (k / fps + t0)) < 0.75 / fps
        return bool(ok and at == k + 1 and on_time), t0

    def _warn_skip(self, n: int) -> None:
        lg = self.last_good
        where = f"after frame {lg[0]} (t={lg[1]:.3f} s)" if lg else "at the start"
        msg = f"{self.name}: skipped {n} undecodable frame(s) {where}"
        self.problems.append(msg)
        log.warning("%s", msg)

    def _check_end(self, index: int) -> None:
        expected = self.frame_count
        # FRAME_COUNT is an estimate from the duration for some containers: allow 1 frame
        if expected is not None and index < expected - 1:
            lg = self.last_good
            if lg is None:
                msg = f"{self.name}: no frame could be decoded (corrupt or truncated video)"
            else:
                msg = (
                    f"{self.name}: video ends early (truncated or corrupt): last good frame "
                    f"{lg[0]} (t={lg[1]:.3f} s) of {expected} expected; keeping the "
                    f"{self.decoded} decoded frames"
                )
            self.problems.append(msg)
            log.warning("%s", msg)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
