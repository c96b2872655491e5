"""Frame sources: video files, image sequences, cameras, the synthetic renderer, pacing.

Every source is an iterable of :class:`~stvision.records.Frame` and a context manager
(``with VideoSource(path) as src: for frame in src: ...``). Sources stream: they hold one
decoded frame at a time, so memory does not grow with the length of the recording.

``Frame.t_s`` is the time, in seconds on the source's clock, that a measurement made in
the frame refers to; the pipeline treats it as the frame's mid-exposure time. Each
source's module says where its stamps come from:

- :mod:`~stvision.sources.video` (:class:`VideoSource`): container time stamps, or
  ``index / fps``; corrupt and truncated files.
- :mod:`~stvision.sources.images` (:class:`ImageSequenceSource`): ``t0_s + index / fps``.
- :mod:`~stvision.sources.device` (:class:`CameraSource`): the monotonic grab time.
- :mod:`stvision.synth.sources` (:class:`~stvision.synth.sources.SyntheticSource`,
  ``synthetic_camera``, ``periodic_synthetic_clip``): the renderer's exact mid-exposure time
  (in the renderer's package, so that the measurement path never imports the renderer).
- :mod:`~stvision.sources.pacing` (:func:`paced`, :func:`stamped`): release frames at
  their stamps as a camera would, stamp capture times.
- :mod:`~stvision.sources.prefetch` (:class:`Prefetch`): decode ahead in a thread.
- :mod:`~stvision.sources.exposure` (:func:`exposure_shift`): where in the exposure the
  stamps fall, and the shift that makes ``t_s`` the mid-exposure time.

:func:`open_source` picks the source for a command-line argument.
"""

from __future__ import annotations

from pathlib import Path

from stvision.errors import InputError
from stvision.sources.base import Source
from stvision.sources.device import CameraSource
from stvision.sources.exposure import ExposureShift, exposure_shift
from stvision.sources.images import IMAGE_SUFFIXES, ImageSequenceSource, natural_key
from stvision.sources.pacing import PacingStats, paced, stamped
from stvision.sources.prefetch import Prefetch
from stvision.sources.video import VIDEO_SUFFIXES, VideoSource

__all__ = [
    "Source",
    "VideoSource",
    "ImageSequenceSource",
    "CameraSource",
    "Prefetch",
    "open_source",
    "natural_key",
    "paced",
    "stamped",
    "PacingStats",
    "ExposureShift",
    "exposure_shift",
    "VIDEO_SUFFIXES",
    "IMAGE_SUFFIXES",
]


def _is_camera_spec(spec: str) -> bool:
    return spec.isdigit() or spec.startswith(("/dev/video", "rtsp://", "http://", "https://"))


def open_source(
    spec: str | Path | int,
    *,
    fps: float | None = None,
    grey: bool = False,
    t_offset_s: float = 0.0,
) -> Source:
    """Open the right source for ``spec``.

    A video file -> :class:`VideoSource`; a folder or a glob pattern (``*``, ``?``, ``[``)
    -> :class:`ImageSequenceSource` (``fps`` required); a device index, ``/dev/videoN``
    or a stream URL -> :class:`CameraSource`; a single image file -> a one-image sequence.
    ``t_offset_s`` is added to the stamps of files and image sequences (the shift to
    mid-exposure: :func:`exposure_shift`); a camera's stamps are its grab times.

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
        return ImageSequenceSource(s, fps, grey=grey, t0_s=t_offset_s)
    if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
        return ImageSequenceSource(s, fps if fps else 1.0, grey=grey, t0_s=t_offset_s)
    if not p.exists():
        raise InputError(f"video not found: {p}")
    return VideoSource(p, fps, grey=grey, t_offset_s=t_offset_s)
