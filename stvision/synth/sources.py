"""Synthetic frames: the renderer as a source and as a live camera.

- :class:`SyntheticSource`: frames rendered on the fly by
  :func:`stvision.synth.render.iter_frames` (or any iterable of frames), with the
  renderer's own (exact) mid-exposure time as ``t_s``; ``realtime=True`` paces them.
- :func:`periodic_synthetic_clip`: a seamless periodic clip of the default four-tag scene
  rendered once; :func:`synthetic_camera` replays it in a loop as a live camera
  (``stvision live --source synthetic``).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stvision.errors import InputError
from stvision.imaging import to_grey
from stvision.records import Frame
from stvision.sources.base import Source
from stvision.sources.pacing import paced, stamped

__all__ = ["SyntheticSource", "periodic_synthetic_clip", "synthetic_camera"]


class SyntheticSource(Source):
    """Frames rendered on the fly by :func:`stvision.synth.render.iter_frames`.

    Parameters
    ----------
    spec : object
        The renderer's scene specification (passed to ``iter_frames``).
    realtime : bool
        Pace frames at their time stamps on the monotonic clock with :func:`paced` (a
        stand-in for a live camera); ``t_capture_ns`` is then each frame's due time.
    grey : bool
        Yield single-channel images.
    frames : iterable, optional
        Use this iterable instead of calling the renderer (items: :class:`Frame`,
        ``(t_s, image)`` pairs or images, in which case ``fps`` is required).
    fps : float, optional
        Frame rate for bare images.
    clock_ns : callable
        Monotonic clock used for pacing.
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
            from stvision.synth.render import iter_frames

            frames = iter_frames(spec)
        self._items = frames
        self.realtime = realtime
        self.grey = grey
        self.fps = fps
        self.name = "synthetic"
        self._clock = clock_ns

    def _frames(self) -> Iterator[Frame]:
        frames = self._converted()
        return paced(frames, self._clock) if self.realtime else frames

    def _converted(self) -> Iterator[Frame]:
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
            if image is not fr.image:
                fr = Frame(fr.index, fr.t_s, image, fr.t_capture_ns)
            yield fr

    def close(self) -> None:
        close = getattr(self._items, "close", None)
        if callable(close):
            close()


def periodic_synthetic_clip(
    *,
    fps: float = 240.0,
    cycle_frames: int = 120,
    width: int = 1280,
    height: int = 720,
    amplitude_mm: float = 20.0,
    seed: int = 0,
    tmp_dir: str | None = None,
    **spec_changes: Any,
) -> tuple[list[np.ndarray], Any, Any, Any]:
    """Render a seamless periodic clip of the default four-tag scene.

    The table and floors move rigidly along x by one sine period over ``cycle_frames``
    frames, so replaying the clip in a loop is a continuous motion.

    Returns
    -------
    images, camera, targets, truth : list of ndarray, CameraModel, TargetsConfig, list
        ``truth[i][name]``: the renderer's truth row (``x_mm, vx_mm_s, ax_mm_s2``...) of
        clip frame ``i`` (frame ``k`` of a replay shows clip frame ``k % cycle_frames``).
    """
    from stvision.synth.render import SynthSource
    from stvision.synth.scene import MotionSpec, SceneSpec

    period = cycle_frames / fps
    with tempfile.TemporaryDirectory(dir=tmp_dir) as d:
        csv = Path(d) / "motion.csv"
        t = np.arange(0, 3 * period + 1.0 / fps, 1.0 / (4 * fps))
        x = amplitude_mm * np.sin(2 * np.pi * t / period)
        csv.write_text(
            "time_s,disp_mm\n" + "\n".join(f"{a:.9f},{b:.9f}" for a, b in zip(t, x, strict=True))
        )
        spec = SceneSpec(
            width=width,
            height=height,
            fps=fps,
            duration_s=(cycle_frames + 1) / fps,
            seed=seed,
            motion=MotionSpec(csv=str(csv), rigid=True),
            **spec_changes,
        )
        src = SynthSource(spec)
        images, truth = [], []
        for i in range(cycle_frames):
            fr, rows = src.frame(i)
            images.append(fr.image)
            truth.append({r.target: r for r in rows})
        targets = src.scene.targets_config()
    return images, spec.camera(), targets, truth


def synthetic_camera(
    images: Sequence[np.ndarray],
    fps: float,
    *,
    n_frames: int | None = None,
    realtime: bool = True,
    drop_late: bool = True,
    buffer_frames: int = 4,
    clock_ns: Callable[[], int] = time.monotonic_ns,
) -> Iterator[Frame]:
    """Replay ``images`` in a loop as a live camera at ``fps`` (``n_frames`` or forever).

    Like a camera, it drops frames a slow consumer did not take in time (``drop_late``):
    those overwritten in its ``buffer_frames`` buffers (4, as OpenCV's V4L2 capture
    queues; 1: only the newest frame is kept).
    """

    def gen() -> Iterator[Frame]:
        i = 0
        n = len(images)
        while n_frames is None or i < n_frames:
            yield Frame(i, i / fps, images[i % n], 0)
            i += 1

    if not realtime:
        return stamped(gen(), clock_ns)
    return paced(gen(), clock_ns, drop_late=drop_late, buffer_frames=buffer_frames)
