"""Offline runs: :func:`run_offline` (one stream) and :func:`run_offline_segments` (one
video split into segments tracked in parallel processes).

Both track frames with the same loop (:func:`track_frames`): only small per-frame arrays
are kept (:class:`~stvision.pipeline.store.ObservationStore`), never images, so memory
grows by a few hundred bytes per frame. Both then hand the whole record to
:func:`stvision.pipeline.finish.finish` (plane geometry, estimator, sinks).

Ctrl-C during tracking stops the tracking; the steps after it run on what was measured
and :attr:`ExtractResult.interrupted` is set (the CLI exits 130). Sinks are closed in a
``finally`` (a valid CSV and MCAP even on a second Ctrl-C).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import signal
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stvision.camera import CameraModel
from stvision.errors import InputError
from stvision.geometry import check_resolution
from stvision.imaging import to_grey
from stvision.pipeline.finish import SinkFactory, TrackedRun, finish
from stvision.pipeline.options import ExtractOptions
from stvision.pipeline.result import ExtractResult
from stvision.pipeline.store import ObservationStore
from stvision.records import Frame
from stvision.sources.prefetch import Prefetch
from stvision.sources.video import VideoSource
from stvision.targets import TargetsConfig
from stvision.track import make_tracker, tracker_notes

__all__ = ["TrackTiming", "track_frames", "run_offline", "run_offline_segments"]

log = logging.getLogger(__name__)


@dataclass
class TrackTiming:
    """What :func:`track_frames` spent, and whether Ctrl-C stopped it."""

    decode_s: float = 0.0
    track_s: float = 0.0
    interrupted: bool = False


def track_frames(
    frames: Iterator[Frame],
    tracker: Any,
    store: ObservationStore,
    *,
    max_frames: int | None = None,
    on_frame: Callable[[Frame], None] | None = None,
) -> TrackTiming:
    """Track frames into ``store`` until they end, ``max_frames`` are stored, or Ctrl-C.

    ``on_frame(frame)`` is called after each frame is stored. Ctrl-C is caught (it sets
    :attr:`TrackTiming.interrupted`); any other exception propagates.
    """
    timing = TrackTiming()
    try:
        while max_frames is None or store.n < max_frames:
            ta = time.perf_counter()
            try:
                frame = next(frames)
            except StopIteration:
                break
            tb = time.perf_counter()
            timing.decode_s += tb - ta
            store.append(frame, tracker.track(frame))
            timing.track_s += time.perf_counter() - tb
            if on_frame is not None:
                on_frame(frame)
    except KeyboardInterrupt:
        timing.interrupted = True
    return timing


def _seen_ids(tracker: Any, image: np.ndarray | None, family: str) -> list[int] | None:
    ids = getattr(tracker, "seen_ids", None)
    if ids is not None:
        return sorted(int(i) for i in ids)
    if image is None:
        return None
    try:
        import apriltag

        det = apriltag.apriltag(family, threads=1, maxhamming=1, decimate=2.0, blur=0.8)
        return sorted({int(d["id"]) for d in det.detect(to_grey(image))})
    except Exception:  # pragma: no cover - diagnostics only
        return None


def _check_seen(
    store: ObservationStore,
    config: TargetsConfig,
    tracker: Any,
    image: Any,
    within_s: float,
    upto: int | None = None,
) -> None:
    """Raise if a target was not seen in the first ``upto`` frames (default: all stored)."""
    seen = store.view("valid")[:upto].any(axis=0)
    missing = [config.by_name(n) for n, s in zip(store.names, seen, strict=True) if not s]
    if not missing:
        return
    ids = None
    if any(t.kind == "tag" for t in missing):
        ids = _seen_ids(tracker, image, config.family)
    parts = []
    for t in missing:
        parts.append(f"{t.name!r} (tag_id {t.tag_id})" if t.kind == "tag" else f"{t.name!r}")
    seen_txt = ""
    if ids is not None:
        seen_txt = "; tag IDs seen: " + (", ".join(map(str, ids)) if ids else "none")
    raise InputError(f"target {', '.join(parts)} never seen in the first {within_s:g} s{seen_txt}")


def _size_checked(
    frames: Iterator[Frame], camera: CameraModel | None, what: str
) -> Iterator[Frame]:
    """``frames``, the first one checked against the camera's resolution."""
    first = True
    for frame in frames:
        if first:
            h, w = frame.image.shape[:2]
            check_resolution(camera, (w, h), what)
            first = False
        yield frame


class _SeenWatch:
    """``on_frame`` of :func:`run_offline`: progress, and the check that every target was
    seen once ``check_seen_s`` have passed (on the stream's own time)."""

    def __init__(
        self,
        store: ObservationStore,
        config: TargetsConfig,
        tracker: Any,
        within_s: float,
        progress: Callable[[int], None] | None,
    ) -> None:
        self.store, self.config, self.tracker = store, config, tracker
        self.within_s = within_s
        self.progress = progress
        self.checked = False
        self.last_image: np.ndarray | None = None
        self._t0: float | None = None

    def __call__(self, frame: Frame) -> None:
        if self._t0 is None:
            self._t0 = frame.t_s
        self.last_image = frame.image
        if self.progress is not None:
            self.progress(1)
        if not self.checked and frame.t_s - self._t0 >= self.within_s:
            self.check()

    def check(self) -> None:
        self.checked = True
        _check_seen(self.store, self.config, self.tracker, self.last_image, self.within_s)


def _new_store(config: TargetsConfig) -> ObservationStore:
    return ObservationStore(config.names, corners=any(t.kind == "tag" for t in config.targets))


def run_offline(
    source: Iterable[Frame],
    tracker: Any,
    config: TargetsConfig,
    camera: CameraModel | None = None,
    *,
    options: ExtractOptions | None = None,
    sinks: SinkFactory | Sequence[Any] = (),
    progress: Callable[[int], None] | None = None,
    source_name: str = "",
) -> ExtractResult:
    """Run an offline extraction (see module docstring).

    Parameters
    ----------
    source : iterable of Frame
        Frames in time order (a :mod:`stvision.sources` source).
    tracker : Tracker
        ``track(frame) -> list[Observation]`` (one per target, reference included).
    config : TargetsConfig
        The targets file.
    camera : CameraModel, optional
        Required with a reference tag; its size must match the images.
    options : ExtractOptions
    sinks : sequence of Sink, or a callable ``(result) -> sequence of Sink``
        The callable is called once the geometry and the estimates are known (so a sink
        can write metadata first); sinks are closed at the end in any case.
    progress : callable, optional
        Called with 1 after each tracked frame.

    Returns
    -------
    ExtractResult

    Raises
    ------
    InputError
        Resolution mismatch, no frames, a target never seen in the first seconds.
    """
    opt = options or ExtractOptions()
    store = _new_store(config)
    t_wall0 = time.perf_counter()
    watch = _SeenWatch(store, config, tracker, opt.check_seen_s, progress)
    pre = Prefetch(source, opt.prefetch) if opt.prefetch > 0 else None
    frames = _size_checked(
        pre if pre is not None else iter(source), camera, f"the video {source_name}".rstrip()
    )
    try:
        timing = track_frames(frames, tracker, store, max_frames=opt.max_frames, on_frame=watch)
    finally:
        if pre is not None:
            pre.close()
    if timing.interrupted:
        log.warning("interrupted after %d frames: writing what was measured", store.n)
    if store.n == 0:
        raise InputError(f"no frame could be read from {source_name or 'the source'}")
    if not watch.checked and not timing.interrupted:
        watch.check()
    run = TrackedRun(
        store,
        source_name=source_name,
        interrupted=timing.interrupted,
        problems=list(getattr(source, "problems", []) or []) + tracker_notes(tracker),
        t_wall0_s=t_wall0,
        decode_s=pre.decode_s if pre is not None else timing.decode_s,
        track_s=timing.track_s,
    )
    return finish(run, config, camera, opt, sinks)


_SEGMENT_COUNTER: Any = None


def _init_segment_worker(counter: Any) -> None:
    global _SEGMENT_COUNTER
    _SEGMENT_COUNTER = counter


def _count_segment_frame(frame: Frame) -> None:
    if _SEGMENT_COUNTER is not None:
        with _SEGMENT_COUNTER.get_lock():
            _SEGMENT_COUNTER.value += 1


@dataclass
class _Segment:
    """A segment worker's result."""

    store: ObservationStore
    timing: TrackTiming
    problems: list[str]


def _track_segment(
    path: str,
    start: int,
    stop: int,
    t_first_s: float,
    fps: float | None,
    config: TargetsConfig,
    camera: CameraModel | None,
    tracker_options: dict[str, Any],
    t_offset_s: float = 0.0,
) -> _Segment:
    """Worker: track frames ``start .. stop-1`` of a video into a store (own process)."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    tracker = make_tracker(config, camera=camera, **tracker_options)
    store = _new_store(config)
    with VideoSource(
        path,
        fps,
        grey=True,
        start_frame=start,
        stop_frame=stop,
        t_first_s=t_first_s,
        decode_threads=1,
        t_offset_s=t_offset_s,
    ) as src:
        timing = track_frames(iter(src), tracker, store, on_frame=_count_segment_frame)
        problems = list(src.problems) + tracker_notes(tracker)
    close = getattr(tracker, "close", None)
    if close is not None:
        close()
    return _Segment(store, timing, problems)


def _wait_for_segments(
    futs: Sequence[Future[_Segment]], counter: Any, progress: Callable[[int], None] | None
) -> bool:
    """Wait for every segment, reporting progress; True when Ctrl-C came meanwhile."""
    done = 0
    interrupted = False
    try:
        while not all(f.done() for f in futs):
            time.sleep(0.05)
            if progress is not None:
                v = counter.value
                if v > done:
                    progress(v - done)
                    done = v
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted: collecting what the segments measured")
    wait(futs)
    if progress is not None and counter.value > done:
        progress(counter.value - done)
    return interrupted


def _track_segments(
    path: Path,
    bounds: np.ndarray,
    t_first: float,
    fps: float | None,
    config: TargetsConfig,
    camera: CameraModel | None,
    tracker_options: dict[str, Any],
    progress: Callable[[int], None] | None,
    t_offset_s: float = 0.0,
) -> tuple[list[_Segment], bool]:
    """Track the segments ``bounds[k] .. bounds[k+1]-1`` in one process each."""
    jobs = len(bounds) - 1
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    counter = ctx.Value("q", 0)
    with ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=ctx,
        initializer=_init_segment_worker,
        initargs=(counter,),
    ) as pool:
        futs = [
            pool.submit(
                _track_segment,
                str(path),
                int(a),
                int(b),
                t_first,
                fps,
                config,
                camera,
                tracker_options,
                t_offset_s,
            )
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]
        interrupted = _wait_for_segments(futs, counter, progress)
        return [f.result() for f in futs], interrupted


def run_offline_segments(
    path: str | Path,
    config: TargetsConfig,
    camera: CameraModel | None = None,
    *,
    jobs: int = 2,
    fps: float | None = None,
    options: ExtractOptions | None = None,
    sinks: SinkFactory | Sequence[Any] = (),
    progress: Callable[[int], None] | None = None,
    tracker_options: dict[str, Any] | None = None,
    min_frames_per_job: int = 240,
    t_offset_s: float = 0.0,
) -> ExtractResult:
    """Offline extraction of one video split into ``jobs`` consecutive segments in parallel.

    Decoding dominates the cost of a long lossless video (FFV1 720p decodes at ~40
    frames/s on one core against ~1 ms of tracking): each segment is decoded and tracked
    in its own process from its own seek point, then the per-frame observations are joined
    in frame order and the geometry (one reference pose for the whole video) and the
    zero-lag smoother run once on the whole record, exactly as in :func:`run_offline`.
    Each segment's tracker starts by detecting every tag afresh; with unbiased
    model-fitted corners the step this leaves at a segment boundary is far below the
    tracking noise. Falls back to :func:`run_offline` when the file is not frame-exactly
    seekable or too short to split.

    Parameters
    ----------
    path : path
        Video file.
    jobs : int
        Number of segments (processes).
    min_frames_per_job : int
        Do not split below this many frames per segment.
    t_offset_s : float
        Added to every time stamp (the shift to mid-exposure, see
        :func:`stvision.sources.exposure_shift`).
    Other parameters as :func:`run_offline`; ``tracker_options`` go to ``make_tracker``.
    """
    opt = options or ExtractOptions()
    topt = dict(tracker_options or {})
    path = Path(path)
    with VideoSource(path, fps, grey=True, t_offset_s=t_offset_s) as src:
        n = src.frame_count or 0
        split = jobs > 1 and n >= jobs * min_frames_per_job
        if split:
            split, t_first = src.probe_seeking()
        if not split:
            log.info("%s: not split into segments (frames %d, jobs %d)", path.name, n, jobs)
            return run_offline(
                src,
                make_tracker(config, camera=camera, **topt),
                config,
                camera,
                options=opt,
                sinks=sinks,
                progress=progress,
                source_name=src.name,
            )
        if fps is not None:
            t_first = 0.0
        if src.size is not None:
            check_resolution(camera, src.size, f"the video {src.name}")
    t_wall0 = time.perf_counter()
    bounds = np.linspace(0, n, jobs + 1).round().astype(int)
    segments, interrupted = _track_segments(
        path, bounds, t_first, fps, config, camera, topt, progress, t_offset_s
    )
    stores = [s.store for s in segments if s.store.n]
    if not stores:
        raise InputError(f"no frame could be read from {path.name}")
    store = ObservationStore.merge(stores)
    interrupted |= any(s.timing.interrupted for s in segments)
    if not interrupted:
        t = store.view("t_s")
        upto = int(np.count_nonzero(t <= t[0] + opt.check_seen_s))
        _check_seen(store, config, None, None, opt.check_seen_s, upto)
    run = TrackedRun(
        store,
        source_name=path.name,
        interrupted=interrupted,
        problems=list(dict.fromkeys(p for s in segments for p in s.problems)),
        t_wall0_s=t_wall0,
        decode_s=sum(s.timing.decode_s / jobs for s in segments),
        track_s=sum(s.timing.track_s / jobs for s in segments),
    )
    return finish(run, config, camera, opt, sinks)
