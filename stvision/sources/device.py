"""Cameras (a device index, a device path or a stream URL): :class:`CameraSource`.

``Frame.t_s`` comes from ``time.monotonic_ns()`` when the frame was grabbed, relative to
the first frame, minus ``latency_s`` (the known delay from mid-exposure to the grab, 0 by
default); ``t_capture_ns`` is that monotonic grab time (for latency accounting).
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from stvision.errors import InputError
from stvision.imaging import to_grey
from stvision.records import Frame
from stvision.sources.base import Source

__all__ = ["CameraSource"]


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
