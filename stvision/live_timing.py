"""Whether a live run keeps up with its source: :class:`BehindWatch`.

A live run falls behind when it handles fewer frames per second than the source makes
(a file paced at its frame rate that decodes slower than that rate, a tracker slower than
the camera, a loaded machine). Its frames are then handled later and later after they were
due, and once that delay passes the coasting limit every published state is invalid (too
old). :class:`BehindWatch` measures, over windows of about one second of wall time, the
rate achieved against the source's own rate (frame indices over frame time stamps), the
delay of each frame (start of its processing minus ``t_capture_ns``), and where the time
per frame goes: the source (decoding: :class:`stvision.sources.PacingStats` when the frames
are paced, else the time spent waiting in the source's ``next``) against the pipeline
(tracking, mapping, estimation, sending). It logs one warning the first time a window falls
behind, naming the cause, and keeps counts for the run's report.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

__all__ = ["BehindWatch", "BehindSummary"]

log = logging.getLogger(__name__)

#: A window whose achieved rate is below this share of the source's rate is behind.
_BEHIND_SHARE = 0.95
#: Wall-clock length of a measurement window, s.
_WINDOW_S = 1.0


@dataclass
class BehindSummary:
    """What :class:`BehindWatch` found over a run (for :class:`stvision.live.LiveReport`)."""

    #: after the first second: processing started more than a frame interval after capture
    late_frames: int = 0
    stale_frames: int = 0  # published with every state invalid: older than the coast limit
    max_lag_ms: float = math.nan
    source_fps: float = math.nan  # the source's own rate (indices over time stamps)
    achieved_fps: float = math.nan  # frames handled per wall second, worst window
    decode_ms: float = math.nan  # per frame, in the source (decoding), mean over the run
    process_ms: float = math.nan  # per frame, in the pipeline, mean over the run
    warning: str = ""  # the falling-behind warning, when one was given
    bound: str = ""  # its cause in one word: decode-bound, source-bound, CPU-bound, load


def _cause(decode_ms: float, process_ms: float, period_ms: float, paced: bool) -> tuple[str, str]:
    """Why a window fell behind, from where its time per frame went: (text, one word)."""
    where = "decoding" if paced else "waiting for the source"
    times = (
        f"{where} takes {decode_ms:.1f} ms per frame and processing {process_ms:.1f} ms, "
        f"against {period_ms:.1f} ms between frames"
    )
    if decode_ms + process_ms < 0.9 * period_ms:
        return (
            f"neither alone: {times}; the machine is loaded (other processes) or the source "
            "delivers frames late",
            "load",
        )
    if decode_ms >= process_ms:
        hint = (
            "record or convert the video uncompressed or as mp4v/H.264 (lossless FFV1 "
            "decodes slowly), use a smaller image, or a camera (which does not decode)"
            if paced
            else "the source delivers frames slower than its stated rate"
        )
        word = "decode-bound" if paced else "source-bound"
        return f"{word}: {times} ({hint})", word
    return (
        f"CPU-bound: {times} (fewer or smaller targets, no --refine, or a faster machine)",
        "CPU-bound",
    )


class BehindWatch:
    """Per-frame timing of a live run (see module docstring).

    Parameters
    ----------
    coast_s : float
        The coasting limit: a frame handled later than this after capture publishes only
        invalid states (stale).
    pacing : PacingStats, optional
        The pacer's counters, when frames are paced (their source time is then decoding).
    """

    def __init__(self, coast_s: float, pacing: Any = None) -> None:
        self.coast_s = float(coast_s)
        self.pacing = pacing
        self.summary = BehindSummary()
        self._n = 0
        self._decode_s = 0.0
        self._process_s = 0.0
        self._win: dict[str, float] | None = None
        self._first_window = True
        self._lags: list[float] = []
        self._fetch0 = 0.0

    def _source_s(self, t_next_s: float) -> float:
        """Time this frame spent in the source: the pacer's decoding when paced."""
        if self.pacing is None:
            return t_next_s
        f = float(self.pacing.fetch_s)
        d, self._fetch0 = f - self._fetch0, f
        return d

    def frame(
        self,
        index: int,
        t_s: float,
        *,
        wall_s: float,
        lag_s: float,
        t_next_s: float,
        t_process_s: float,
        stale: bool,
    ) -> None:
        """Account one frame: its index and time stamp, the wall time at its processing
        start, its delay after capture, the time spent in the source's ``next`` and in the
        pipeline, and whether every state it published was too old."""
        s = self.summary
        src_s = self._source_s(t_next_s)
        self._n += 1
        self._decode_s += src_s
        self._process_s += t_process_s
        if stale:
            s.stale_frames += 1
        if math.isfinite(lag_s):
            self._lags.append(lag_s)
            if not math.isfinite(s.max_lag_ms) or lag_s * 1e3 > s.max_lag_ms:
                s.max_lag_ms = lag_s * 1e3
        w = self._win
        if w is None:
            self._win = {"wall": wall_s, "t": t_s, "i": index, "n": 0, "dec": 0.0, "proc": 0.0}
            return
        w["n"] += 1
        w["dec"] += src_s
        w["proc"] += t_process_s
        period = (t_s - w["t"]) / (index - w["i"]) if index > w["i"] and t_s > w["t"] else 0.0
        late = period > 0 and math.isfinite(lag_s) and lag_s > max(period, 0.002)
        if late and not self._first_window:  # the start-up's backlog is not counted
            s.late_frames += 1
        if wall_s - w["wall"] < _WINDOW_S:
            return
        self._close_window(w, wall_s, t_s, index, lag_s)
        self._win = {"wall": wall_s, "t": t_s, "i": index, "n": 0, "dec": 0.0, "proc": 0.0}

    def _close_window(
        self, w: dict[str, float], wall_s: float, t_s: float, index: int, lag_s: float
    ) -> None:
        s = self.summary
        if not (index > w["i"] and t_s > w["t"]):
            return
        source_fps = (index - w["i"]) / (t_s - w["t"])
        achieved = w["n"] / (wall_s - w["wall"])
        first, self._first_window = self._first_window, False
        if not math.isfinite(s.source_fps):
            s.source_fps = source_fps
        if first:
            return  # the start-up (first detections, the pose) is not steady
        if not math.isfinite(s.achieved_fps) or achieved < s.achieved_fps:
            s.achieved_fps = achieved
        period_s = 1.0 / source_fps
        if s.warning or achieved >= _BEHIND_SHARE * source_fps or lag_s <= period_s:
            return
        cause, s.bound = _cause(
            1e3 * w["dec"] / w["n"],
            1e3 * w["proc"] / w["n"],
            1e3 * period_s,
            self.pacing is not None,
        )
        stale = (
            f"; beyond the coasting limit ({self.coast_s * 1e3:.0f} ms) every state is "
            "published invalid (too old)"
            if lag_s > self.coast_s
            else ""
        )
        s.warning = (
            f"falling behind: {achieved:.1f} frames/s handled of the source's "
            f"{source_fps:.1f} frames/s; frames are handled {lag_s * 1e3:.0f} ms after they "
            f"were due{stale}; {cause}"
        )
        log.warning("%s", s.warning)

    def finish(self) -> BehindSummary:
        """The run's summary (means over every frame)."""
        s = self.summary
        if self._n:
            s.decode_ms = 1e3 * self._decode_s / self._n
            s.process_ms = 1e3 * self._process_s / self._n
        return s
