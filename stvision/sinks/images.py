"""Low-rate images of the frames with the tracked targets drawn on them, for Foxglove.

:class:`FrameImages` picks frames at a fixed rate (on the frames' own time, ``t_s``),
JPEG-encodes them in a background thread (OpenCV releases the GIL while encoding, so the
pipeline goes on: the encoding never runs on the path from a frame to its datagram) and
emits, for each, a ``foxglove.CompressedImage`` and a ``foxglove.ImageAnnotations``
message (:mod:`stvision.sinks.foxglove_msgs`) on the same time stamp to its outputs (the
MCAP recording, the live Foxglove server).

Two ways in:

- live (:func:`stvision.live.run_live`): ``offer(frame, log_ns, observations)`` after the
  frame's datagram is sent; the image and its annotations go out once encoded;
- offline (``stvision extract``): ``offer(frame)`` while tracking stores the encoded
  image in a temporary spool file (not in memory), and ``annotate(frame_index, log_ns,
  observations)`` when the frame's states are written (after the smoother) emits both.

A frame offered while the encoder is still busy with the previous one is skipped and
counted (:attr:`FrameImages.skipped`): images are a view, never a backlog.
"""

from __future__ import annotations

import logging
import math
import queue
import tempfile
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from stvision.records import Frame, Observation
from stvision.sinks.foxglove_msgs import (
    TOPIC_ANNOTATIONS,
    TOPIC_IMAGE,
    annotations_message,
    image_message_json,
)

__all__ = ["FrameImages", "Emit"]

log = logging.getLogger(__name__)

#: ``emit(topic, log_ns, message)``: where the messages go (must be thread-safe); a message
#: is a JSON-ready dict or JSON already encoded (bytes).
Emit = Callable[[str, int, "dict[str, Any] | bytes"], None]


class FrameImages:
    """Frames at ``rate_hz`` as JPEG with their annotations (see module docstring).

    Parameters
    ----------
    rate_hz : float
        Images per second of the frames' time (> 0).
    names : sequence of str
        Targets annotated, in this order.
    emit : sequence of Emit
        Outputs of the messages.
    max_side_px : int
        Larger frames are scaled down to this longest side before encoding.
    quality : int
        JPEG quality (0-100).
    spool : bool
        Keep encoded images in a temporary file until :meth:`annotate` (offline).
    """

    def __init__(
        self,
        rate_hz: float,
        names: Sequence[str],
        emit: Sequence[Emit],
        *,
        max_side_px: int = 1280,
        quality: int = 80,
        spool: bool = False,
    ) -> None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"image rate must be > 0, got {rate_hz}")
        self.period_s = 1.0 / float(rate_hz)
        self.names = list(names)
        self.emit = list(emit)
        self.max_side_px = int(max_side_px)
        self.quality = int(quality)
        self.encoded = 0
        self.emitted = 0
        self.skipped = 0  # due while the encoder was busy
        self.errors = 0
        self._next_t: float | None = None
        self._q: queue.Queue[Any] = queue.Queue(maxsize=1)
        self._spool = tempfile.TemporaryFile(prefix="stvision-images-") if spool else None
        self._index: dict[int, tuple[int, int, float]] = {}  # frame -> (offset, size, scale)
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="stvision-images", daemon=True)
        self._thread.start()

    def due(self, t_s: float) -> bool:
        """Whether a frame at ``t_s`` is the next one to image (and book it if so)."""
        if not math.isfinite(t_s):
            return False
        if self._next_t is None or t_s >= self._next_t - 1e-9:
            base = (
                t_s if self._next_t is None or t_s > self._next_t + self.period_s else self._next_t
            )
            self._next_t = base + self.period_s
            return True
        return False

    def offer(
        self,
        frame: Frame,
        log_ns: int | None = None,
        observations: Mapping[str, Observation] | None = None,
    ) -> bool:
        """Take ``frame`` if it is due; True when queued for encoding. With ``observations``
        (live) the messages go out once encoded; without (offline) the image is spooled
        until :meth:`annotate`."""
        if not self.due(frame.t_s):
            return False
        item = (frame.index, frame.image, log_ns, dict(observations) if observations else None)
        if self._spool is not None:  # offline: every due frame, waiting for the encoder
            self._q.put(item)
            return True
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.skipped += 1
            return False
        return True

    def annotate(
        self, frame_index: int, log_ns: int, observations: Mapping[str, Observation] | None
    ) -> bool:
        """Emit the spooled image of ``frame_index`` with these observations, if there is one."""
        if self._spool is None:
            return False
        with self._lock:
            where = self._index.pop(frame_index, None)
            if where is None:
                return False
            off, size, scale = where
            self._spool.seek(off)
            data = self._spool.read(size)
            self._spool.seek(0, 2)
        self._send(data, scale, log_ns, observations or {})
        return True

    def wait(self) -> None:
        """Wait until every image offered is encoded (and emitted or spooled)."""
        self._q.join()

    def _encode(self, image: Any) -> tuple[bytes, float]:
        import cv2

        h, w = image.shape[:2]
        scale = min(1.0, self.max_side_px / max(h, w))
        if scale < 1.0:
            image = cv2.resize(
                image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA
            )
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise ValueError("JPEG encoding failed")
        return buf.tobytes(), scale

    def _send(self, data: bytes, scale: float, log_ns: int, obs: Mapping[str, Observation]) -> None:
        img = image_message_json(data, log_ns)
        ann = annotations_message(obs, self.names, log_ns, scale=scale)
        for out in self.emit:
            out(TOPIC_IMAGE, log_ns, img)
            out(TOPIC_ANNOTATIONS, log_ns, ann)
        self.emitted += 1

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                index, image, log_ns, obs = item
                data, scale = self._encode(image)
                self.encoded += 1
                if obs is not None and log_ns is not None:
                    self._send(data, scale, int(log_ns), obs)
                elif self._spool is not None:
                    with self._lock:
                        off = self._spool.seek(0, 2)
                        self._spool.write(data)
                        self._index[index] = (off, len(data), scale)
            except Exception as exc:  # noqa: BLE001 - a view never stops the measurement
                self.errors += 1
                if self.errors == 1:
                    log.warning("frame images: %s (images skipped from here on)", exc)
            finally:
                self._q.task_done()

    def close(self) -> None:
        """Finish the image in progress and stop the thread; idempotent."""
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join(timeout=10.0)
        if self._spool is not None and self._spool.closed is False and not self._index:
            self._spool.close()

    def discard(self) -> None:
        """Drop spooled images and stop (after :meth:`close` when spooling)."""
        self.close()
        if self._spool is not None:
            self._index.clear()
            self._spool.close()
