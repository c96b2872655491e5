"""Frame sources: video files, image sequences, cameras and the synthetic renderer.

Every source is an iterable of :class:`~stvision.records.Frame` and a context manager
(``with VideoSource(path) as src: for frame in src: ...``). Sources stream: they hold one
decoded frame at a time, so memory does not grow with the length of the recording.

Time stamps
-----------
``Frame.t_s`` is the time, in seconds on the source's clock, that a measurement made in
the frame refers to; the pipeline treats it as the frame's mid-exposure time.

- :class:`VideoSource`: the container's presentation time stamp of the frame
  (``CAP_PROP_POS_MSEC``, exact on variable-rate files), relative to the first frame's
  stamp. Containers do not record exposure, so the stamp is taken as the mid-exposure time;
  ``t_offset_s`` adds a known constant (e.g. half the exposure when the camera stamps the
  exposure start). A constant offset does not change displacement histories. With
  ``fps`` given (the CLI's ``--fps``), ``t_s = index / fps`` instead (for files whose
  stamps are missing or wrong, e.g. high-speed footage stored at a playback rate).
- :class:`ImageSequenceSource`: ``t_s = t0_s + index / fps`` (``fps`` required).
- :class:`CameraSource`: ``t_s`` from ``time.monotonic_ns()`` when the frame was grabbed,
  relative to the first frame, minus ``latency_s`` (the known delay from mid-exposure to
  the grab, 0 by default); ``t_capture_ns`` is that monotonic grab time (for latency
  accounting).
- :class:`SyntheticSource`: the renderer's own (exact) mid-exposure time.

Corrupt or truncated files: :class:`VideoSource` keeps every frame that decodes, skips
undecodable frames (their index is kept free, so indices stay aligned with the file), and
logs a warning naming the last good frame; :attr:`VideoSource.problems` lists them.
"""

from __future__ import annotations

import glob as _glob
import logging
import os
import re
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from stvision.errors import InputError
from stvision.imaging import to_grey
from stvision.records import Frame

__all__ = [
    "Source",
    "VideoSource",
    "ImageSequenceSource",
    "CameraSource",
    "SyntheticSource",
    "open_source",
    "natural_key",
    "VIDEO_SUFFIXES",
    "IMAGE_SUFFIXES",
]

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mkv", ".mp4", ".avi", ".mov", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp")

# Quiet FFmpeg's own stderr chatter about damaged packets: we report problems ourselves.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


def natural_key(s: str) -> list[Any]:
    """Sort key that orders ``img2`` before ``img10`` (digit runs compare as numbers)."""
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", s)]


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
        skipped_at: list[int] = []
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
                skipped_at.append(index)
                self.skipped += bad_run
                index += bad_run
                self._warn_skip(bad_run)
                bad_run = 0
            if self._fps_override is not None:
                t_s = index / self._fps_override
            else:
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
                        "%s: non-increasing container time stamps at frame %d; "
                        "using index / %.6g fps",
                        self.name,
                        index,
                        self.container_fps,
                    )
                    self._fps_override = self.container_fps
                    self.timestamps = "nominal fps (container stamps unusable)"
                    t_s = index / self._fps_override
            t_prev = t_s
            if self.grey:
                image = to_grey(image)
            self.decoded += 1
            self.last_good = (index, t_s)
            yield Frame(index, t_s + self.t_offset_s, image, 0)
            index += 1
        if self.stop_frame is None:
            self._check_end(index)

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
            files = [Path(f) for f in _glob.glob(str(pattern)) if Path(f).is_file()]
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


class CameraSource(Source):
    """Frames from a camera: a device index, a device path or a stream URL.

    Parameters
    ----------
    device : int or str
        ``0`` (first camera), ``/dev/video2``, ``rtsp://...``.
    width, height, fps : optional
        Requested capture mode (the driver may not honour it).
    grey : bool
        Yield single-channel images.
    latency_s : float
        Known delay from mid-exposure to the grab, subtracted from ``t_s``.
    max_frames : int, optional
        Stop after this many frames.
    """

    def __init__(
        self,
        device: int | str,
        *,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        grey: bool = False,
        latency_s: float = 0.0,
        max_frames: int | None = None,
    ) -> None:
        import cv2

        super().__init__()
        self.name = f"camera {device}"
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            self._cap.release()
            raise InputError(f"cannot open camera {device!r}")
        if width:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if fps:
            self._cap.set(cv2.CAP_PROP_FPS, fps)
        f = self._cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(f) if f and f > 0 else fps
        self.grey = grey
        self.latency_s = float(latency_s)
        self.max_frames = max_frames

    def _frames(self) -> Iterator[Frame]:
        cap = self._cap
        t0_ns: int | None = None
        index = 0
        while cap is not None and (self.max_frames is None or index < self.max_frames):
            if not cap.grab():
                break
            t_ns = time.monotonic_ns()
            ok, image = cap.retrieve()
            if not ok or image is None:
                break
            if t0_ns is None:
                t0_ns = t_ns
            if self.grey:
                image = to_grey(image)
            if self.size is None:
                self.size = (image.shape[1], image.shape[0])
            yield Frame(index, (t_ns - t0_ns) / 1e9 - self.latency_s, image, t_ns)
            index += 1
            cap = self._cap

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class SyntheticSource(Source):
    """Frames rendered on the fly by :func:`stvision.synth.iter_frames`.

    Parameters
    ----------
    spec : object
        The renderer's scene specification (passed to ``iter_frames``).
    realtime : bool
        Pace frames at their time stamps on the monotonic clock (a stand-in for a live
        camera); ``t_capture_ns`` is then the time each frame was released.
    grey : bool
        Yield single-channel images.
    frames : iterable, optional
        Use this iterable instead of calling the renderer (items: :class:`Frame`,
        ``(t_s, image)`` pairs or images, in which case ``fps`` is required).
    fps : float, optional
        Frame rate for bare images.
    """

    def __init__(
        self,
        spec: Any = None,
        *,
        realtime: bool = False,
        grey: bool = False,
        frames: Iterable[Any] | None = None,
        fps: float | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        super().__init__()
        if frames is None:
            try:
                try:
                    from stvision.synth import iter_frames  # type: ignore[attr-defined]
                except ImportError:
                    from stvision.synth.render import iter_frames
            except ImportError:
                msg = "the synthetic renderer (stvision.synth) is not available"
                raise InputError(msg) from None
            frames = iter_frames(spec)
        self._items = frames
        self.realtime = realtime
        self.grey = grey
        self.fps = fps
        self.name = "synthetic"
        self._clock = clock_ns

    def _frames(self) -> Iterator[Frame]:
        t0_ns: int | None = None
        t0_s = 0.0
        for i, item in enumerate(self._items):
            if isinstance(item, tuple) and item and isinstance(item[0], Frame):
                item = item[0]  # the renderer's (frame, truth rows)
            if isinstance(item, Frame):
                fr = item
            elif isinstance(item, tuple) and len(item) >= 2:
                fr = Frame(i, float(item[0]), np.asarray(item[1]), 0)
            else:
                if not self.fps:
                    raise InputError("SyntheticSource needs fps for bare images")
                fr = Frame(i, i / self.fps, np.asarray(item), 0)
            image = to_grey(fr.image) if self.grey else fr.image
            t_cap = fr.t_capture_ns
            if self.realtime:
                if t0_ns is None:
                    t0_ns, t0_s = self._clock(), fr.t_s
                due = t0_ns + int(round((fr.t_s - t0_s) * 1e9))
                now = self._clock()
                if due > now:
                    time.sleep((due - now) / 1e9)
                t_cap = self._clock()
            if image is not fr.image or t_cap != fr.t_capture_ns:
                fr = Frame(fr.index, fr.t_s, image, t_cap)
            yield fr

    def close(self) -> None:
        close = getattr(self._items, "close", None)
        if callable(close):
            close()


def _is_camera_spec(spec: str) -> bool:
    return spec.isdigit() or spec.startswith(("/dev/video", "rtsp://", "http://", "https://"))


def open_source(
    spec: str | Path | int,
    *,
    fps: float | None = None,
    grey: bool = False,
) -> Source:
    """Open the right source for ``spec``.

    A video file -> :class:`VideoSource`; a folder or a glob pattern (``*``, ``?``, ``[``)
    -> :class:`ImageSequenceSource` (``fps`` required); a device index, ``/dev/videoN``
    or a stream URL -> :class:`CameraSource`; a single image file -> a one-image sequence.

    Raises
    ------
    InputError
        If nothing can be opened at ``spec``.
    """
    if isinstance(spec, int):
        return CameraSource(spec, grey=grey, fps=fps)
    s = str(spec)
    if _is_camera_spec(s) and not Path(s).is_file():
        return CameraSource(int(s) if s.isdigit() else s, grey=grey, fps=fps)
    p = Path(s)
    if p.is_dir() or (any(c in s for c in "*?[") and not p.exists()):
        return ImageSequenceSource(s, fps, grey=grey)
    if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
        return ImageSequenceSource(s, fps if fps else 1.0, grey=grey)
    if not p.exists():
        raise InputError(f"video not found: {p}")
    return VideoSource(p, fps, grey=grey)
