"""The result of an offline extraction: :class:`ExtractResult`, :func:`lost_spans`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stvision.pipeline.store import ObservationStore
from stvision.records import Feedback, Observation, State

__all__ = ["ExtractResult", "lost_spans"]


def lost_spans(valid: np.ndarray) -> list[tuple[int, int]]:
    """Runs of ``False`` in ``valid`` as inclusive ``(first, last)`` sample indices."""
    v = np.asarray(valid, dtype=bool)
    if v.size == 0:
        return []
    d = np.diff(np.concatenate([[0], (~v).astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


@dataclass
class ExtractResult:
    """Everything an offline extraction measured (arrays over N frames and T targets).

    ``measured_mm`` is the measured displacement (NaN where not measured) and
    ``measured_cov_mm2`` its covariance; ``state`` holds the estimator's arrays
    ``x_mm, y_mm, vx_mm_s, vy_mm_s, ax_mm_s2, ay_mm_s2`` (N, T), ``std`` (N, T, 6) and
    ``valid`` (N, T) as reported. ``observation_store`` holds the raw pixel observations
    of the reported targets (:meth:`observations`).
    """

    names: list[str]
    frame: np.ndarray
    t_s: np.ndarray
    t_capture_ns: np.ndarray
    measured_mm: np.ndarray
    measured_cov_mm2: np.ndarray
    measured_valid: np.ndarray
    rest_mm: np.ndarray
    state: dict[str, np.ndarray]
    metadata: dict[str, str]
    timing_s: dict[str, float]
    interrupted: bool = False
    problems: list[str] = field(default_factory=list)
    estimated: bool = False
    source_name: str = ""
    observation_store: ObservationStore | None = None

    @property
    def n_frames(self) -> int:
        return int(len(self.frame))

    def feedback(self, i: int, seq: int | None = None) -> Feedback:
        """The :class:`Feedback` of frame ``i`` (the states as reported)."""
        s = self.state
        states = {}
        for j, name in enumerate(self.names):
            states[name] = State(
                int(self.frame[i]),
                float(self.t_s[i]),
                name,
                float(s["x_mm"][i, j]),
                float(s["y_mm"][i, j]),
                float(s["vx_mm_s"][i, j]),
                float(s["vy_mm_s"][i, j]),
                float(s["ax_mm_s2"][i, j]),
                float(s["ay_mm_s2"][i, j]),
                s["std"][i, j].copy(),
                bool(s["valid"][i, j]),
            )
        return Feedback(
            i if seq is None else seq,
            int(self.frame[i]),
            float(self.t_s[i]),
            states,
            int(self.t_capture_ns[i]),
            0,
        )

    def observations(self, i: int) -> dict[str, Observation]:
        """The raw pixel observations of frame ``i`` by target name."""
        store = self.observation_store
        if store is None:
            return {}
        return {n: store.observation(i, j) for j, n in enumerate(self.names)}

    def summary(self) -> dict[str, Any]:
        """Frames, share tracked per target, lost spans (times), processing rates."""
        per: dict[str, Any] = {}
        t = self.t_s
        for j, name in enumerate(self.names):
            v = self.measured_valid[:, j]
            spans = [(float(t[a]), float(t[b]), b - a + 1) for a, b in lost_spans(v)]
            per[name] = {
                "tracked_share": float(np.mean(v)) if len(v) else 0.0,
                "lost_frames": int(np.count_nonzero(~v)),
                "lost_spans": spans,
            }
        tm = self.timing_s
        n = self.n_frames
        rate = {k: (n / tm[k] if tm.get(k) else float("nan")) for k in ("wall", "track", "decode")}
        return {
            "frames": n,
            "duration_s": float(t[-1] - t[0]) if n else 0.0,
            "targets": per,
            "rate_fps": rate,
            "interrupted": self.interrupted,
            "geometry": self.metadata.get("geometry_mode", ""),
            "estimated": self.estimated,
            "problems": list(self.problems),
        }

    def summary_text(self) -> str:
        """A few human-readable lines (printed by the CLI at the end)."""
        s = self.summary()
        r = s["rate_fps"]
        head = f"{self.source_name}: " if self.source_name else ""
        lines = [
            f"{head}{s['frames']} frames ({s['duration_s']:.2f} s), geometry: {s['geometry']}, "
            f"velocity/acceleration: {'estimated' if s['estimated'] else 'not estimated'}"
            + (" [INTERRUPTED: partial result]" if s["interrupted"] else ""),
            f"  rate: {r['wall']:.1f} frames/s end to end, tracking {r['track']:.1f} frames/s, "
            f"decode {r['decode']:.1f} frames/s",
        ]
        for name, d in s["targets"].items():
            spans = d["lost_spans"]
            txt = ", ".join(f"{a:.2f}-{b:.2f} s ({k} fr)" for a, b, k in spans[:4])
            if len(spans) > 4:
                txt += f", ... ({len(spans)} spans)"
            lines.append(
                f"  {name:>12s}: tracked {100 * d['tracked_share']:6.2f} %"
                + (f", lost {d['lost_frames']} frames: {txt}" if spans else "")
            )
        for p in s["problems"]:
            lines.append(f"  warning: {p}")
        return "\n".join(lines)
