"""Frame pacing for live use: release frames at their time stamps, stamp capture times.

- :func:`paced`: release each frame at its time stamp on the monotonic clock, as a camera
  would deliver it (``stvision live --realtime`` for files, the synthetic camera, and
  :class:`~stvision.synth.sources.SyntheticSource` with ``realtime=True``).
- :func:`stamped`: set ``t_capture_ns`` to the time a frame became available when the
  source has none.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from stvision.records import Frame

__all__ = ["paced", "stamped", "PacingStats"]


@dataclass
class PacingStats:
    """What :func:`paced` measured: how long reading the underlying source took (decoding
    a file, rendering a synthetic frame) against how long it waited for due times.

    Attributes
    ----------
    frames : int
        Frames released.
    fetch_s : float
        Time spent in the underlying source (decoding), s.
    wait_s : float
        Time spent waiting for frames' due times (sleep and spin), s.
    late : int
        Frames released more than 1 ms after their due time (the consumer or the decoding
        was too slow).
    max_lag_s : float
        Largest delay of a release after its due time, s.
    """

    frames: int = 0
    fetch_s: float = 0.0
    wait_s: float = 0.0
    late: int = 0
    max_lag_s: float = 0.0


def stamped(
    frames: Iterable[Frame], clock_ns: Callable[[], int] = time.monotonic_ns
) -> Iterator[Frame]:
    """Frames with ``t_capture_ns`` set to the time they became available if unset."""
    for fr in frames:
        if fr.t_capture_ns:
            yield fr
        else:
            yield Frame(fr.index, fr.t_s, fr.image, clock_ns())


def paced(
    frames: Iterable[Frame],
    clock_ns: Callable[[], int] = time.monotonic_ns,
    *,
    spin_s: float = 0.0008,
    drop_late: bool = False,
    buffer_frames: int = 1,
    stats: PacingStats | None = None,
) -> Iterator[Frame]:
    """Release frames at their time stamps (sleep, then a short spin for precision).

    ``t_capture_ns`` of each frame is its due time (when a camera would have delivered
    it), so time a slow consumer keeps a frame waiting counts as latency. A consumer slower
    than the frame rate does not make the source wait: late frames are released at once
    (the lag shows as latency) or, with ``drop_late``, dropped as a camera with
    ``buffer_frames`` frame buffers drops them: a frame is lost once ``buffer_frames``
    newer frames are due (overwritten); :func:`stvision.live.run_live` counts the skipped
    frames from the gaps in frame indices. (OpenCV's V4L2 capture, for one, queues 4
    buffers.) ``stats``, when given, accumulates what pacing measured (:class:`PacingStats`).
    """
    st = stats if stats is not None else PacingStats()
    depth = max(1, int(buffer_frames))
    t0_ns: int | None = None
    t0_s = 0.0
    it = iter(frames)
    ahead: deque[Frame] = deque()  # frames after the current one, read ahead

    def fill(k: int) -> None:
        while len(ahead) < k:
            a = time.perf_counter()
            f = next(it, None)
            st.fetch_s += time.perf_counter() - a
            if f is None:
                return
            ahead.append(f)

    def due_ns(f: Frame) -> int:
        return t0_ns + int(round((f.t_s - t0_s) * 1e9))  # type: ignore[operator]

    fill(1)
    while ahead:
        fr = ahead.popleft()
        if t0_ns is None:
            t0_ns, t0_s = clock_ns(), fr.t_s
        if drop_late:
            # the buffers hold the newest `depth` due frames: older ones were overwritten
            fill(depth)
            while len(ahead) >= depth and due_ns(ahead[depth - 1]) <= clock_ns():
                fr = ahead.popleft()
                fill(depth)
        due = due_ns(fr)
        now = clock_ns()
        if now - due > 1_000_000:  # more than 1 ms after its due time
            st.late += 1
            st.max_lag_s = max(st.max_lag_s, (now - due) * 1e-9)
        a = time.perf_counter()
        if due - now > spin_s * 1e9:
            time.sleep((due - now) / 1e9 - spin_s)
        while clock_ns() < due:
            pass
        st.wait_s += time.perf_counter() - a
        st.frames += 1
        # available at its due time (a late consumer's wait counts as latency); the next
        # frame is read when the consumer asks for it, so its decoding never delays this one
        yield Frame(fr.index, fr.t_s, fr.image, due)
        fill(1)
