"""The result of an offline extraction: :class:`ExtractResult`, :func:`lost_spans`."""

from __future__ import annotations

import json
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
    of the reported targets (:meth:`observations`). ``checks`` holds the estimator's
    self-checks per target name and axis (x, y) (:func:`stvision.estimate.pool.target_checks`;
    empty when the estimator did not run).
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
    checks: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    #: the camera's measured motion (:class:`stvision.camera_motion.CameraMotion`), or None
    camera_motion: Any = None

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
            "camera_motion": self.metadata.get("camera_motion", ""),
            "estimated": self.estimated,
            "checks": {n: [dict(a) for a in axes] for n, axes in self.checks.items()},
            "problems": list(self.problems),
        }

    def failed_axes(self) -> list[tuple[str, dict[str, Any]]]:
        """``("target.axis", checks)`` of every axis that failed its self-checks."""
        return [
            (f"{n}.{_axis(d, len(axes))}", a)
            for n, axes in self.checks.items()
            for d, a in enumerate(axes)
            if a.get("passed") is False
        ]

    def estimator_metadata(self) -> dict[str, str]:
        """The self-checks as a metadata record (``target.axis``: JSON of its checks, and
        ``failed``: the failed axes), e.g. for an MCAP ``estimator`` record."""
        meta = {
            "estimated": str(self.estimated).lower(),
            "failed": ", ".join(k for k, _ in self.failed_axes()),
            "valid": "measured or bridged within the coast time, and every axis consistent "
            "with its data (checks passed, or the measured positions)"
            if self.estimated
            else "tracked (not checked: no estimator)",
        }
        for n, axes in self.checks.items():
            for d, a in enumerate(axes):
                meta[f"{n}.{_axis(d, len(axes))}"] = json.dumps(_json_safe(a))
        return meta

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
        lines += self._checks_lines()
        if s["camera_motion"]:
            lines.append(f"  {s['camera_motion']}")
        for p in s["problems"]:
            lines.append(f"  warning: {p}")
        return "\n".join(lines)

    def _checks_lines(self) -> list[str]:
        """The estimator's self-checks: a count, each failed axis, each finding."""
        if not self.checks:
            return []
        axes = [
            (f"{n}.{_axis(d, len(ax))}", a)
            for n, ax in self.checks.items()
            for d, a in enumerate(ax)
        ]
        failed = [(k, a) for k, a in axes if a.get("passed") is False]
        checked = [k for k, a in axes if a.get("passed") is not None]
        lines = [
            f"  estimator checks: {len(checked) - len(failed)} of {len(checked)} target axes "
            "consistent with their data"
        ]
        for k, a in failed:
            what = {
                "measured": "measured positions, velocity/acceleration from differences",
                "measured, no derivatives": "measured positions, no velocity/acceleration",
                "": "estimate kept, rows invalid",
            }.get(a.get("fallback", ""), a.get("fallback", ""))
            lines.append(f"  FAILED {k}: {a.get('reason', '')}; output: {what}")
        for k, a in axes:
            if a.get("warning"):
                lines.append(f"  note {k}: {a['warning']}")
        return lines


def _axis(d: int, n_axes: int) -> str:
    return "xy"[d] if n_axes == 2 else str(d)


def _json_safe(v: Any) -> Any:
    """``v`` with numpy values as plain ones and non-finite numbers as None (strict JSON)."""
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v
