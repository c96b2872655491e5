"""Plot sink (``stvision extract --plot result.png``): time histories of every target.

One row per target, one column per quantity: displacement (mm), velocity (mm/s) and
acceleration (mm/s^2), x and y in each (columns whose values are all missing, e.g. with
``--no-estimate``, are left out). Spans where the target was not valid are shaded grey.
The fixed reference target is drawn on the scale of the moving targets (the same limits
per column), with its RMS in the label, so that its residual noise (a few thousandths of a
millimetre) is not mistaken for motion. Drawn with matplotlib's Agg backend on
:meth:`PlotSink.close` (the sink keeps a few floats per frame and target) to a temporary
file renamed into place once complete (:mod:`stvision.outputs`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stvision.outputs import OutputError, atomic_path
from stvision.records import Feedback, Observation

__all__ = ["PlotSink", "invalid_spans", "check_format", "QUANTITIES", "TIME_LABEL"]


def invalid_spans(t_s: np.ndarray, valid: np.ndarray) -> list[tuple[float, float]]:
    """Time spans ``(t_start, t_end)`` of consecutive invalid samples.

    A span reaches half a step beyond its first and last invalid sample, so a single
    invalid frame is visible.
    """
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(valid, dtype=bool)
    if len(t) == 0:
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    spans = []
    bad = ~v
    i = 0
    n = len(t)
    while i < n:
        if bad[i]:
            j = i
            while j + 1 < n and bad[j + 1]:
                j += 1
            spans.append((t[i] - 0.5 * dt, t[j] + 0.5 * dt))
            i = j + 1
        else:
            i += 1
    return spans


#: The quantities plotted: (label, unit, x field, y field).
QUANTITIES = (
    ("displacement", "mm", "x_mm", "y_mm"),
    ("velocity", "mm/s", "vx_mm_s", "vy_mm_s"),
    ("acceleration", "mm/s²", "ax_mm_s2", "ay_mm_s2"),
)
#: The one style of time axis label (plots of stvision, the controller and the loop).
TIME_LABEL = "time (s)"


class PlotSink:
    """Collect states and draw a PNG on close.

    Parameters
    ----------
    path : str or Path
        Output image (``.png``; any matplotlib format by suffix).
    target_names : sequence of str, optional
        Targets to plot in this order (None: all, in order of appearance).
    title : str
        Figure title.
    reference : str, optional
        The fixed reference target: drawn on the moving targets' scale.
    """

    #: The plot shows states only.
    wants_observations = False

    def __init__(
        self,
        path: str | os.PathLike[str],
        target_names: Sequence[str] | None = None,
        *,
        title: str = "",
        reference: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.names = list(target_names) if target_names is not None else None
        self.title = title
        self.reference = reference
        # per target: rows of (t, x, y, vx, vy, ax, ay, valid)
        self._data: dict[str, list[tuple[float, ...]]] = {}
        self._closed = False

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        names = self.names if self.names is not None else list(feedback.states)
        for name in names:
            s = feedback.states.get(name)
            if s is None:
                continue
            t = s.t_s if math.isfinite(s.t_s) else feedback.t_s
            self._data.setdefault(name, []).append(
                (t, s.x_mm, s.y_mm, s.vx_mm_s, s.vy_mm_s, s.ax_mm_s2, s.ay_mm_s2, float(s.valid))
            )

    def _arrays(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, values (n, 6) NaN where invalid, valid) of one target."""
        arr = np.array(self._data[name], dtype=np.float64).reshape(-1, 8)
        valid = arr[:, 7] > 0
        vals = np.where(valid[:, None], arr[:, 1:7], np.nan)
        return arr[:, 0], vals, valid

    def close(self) -> None:
        """Draw and save the figure; idempotent."""
        if self._closed:
            return
        self._closed = True
        fig = self.figure()
        fmt = check_format(self.path)
        with atomic_path(self.path) as tmp:  # renamed into place once complete
            fig.savefig(tmp, dpi=100, format=fmt)

    def figure(self) -> Any:
        """The matplotlib ``Figure`` of what was written so far (rows: targets; columns:
        displacement, velocity, acceleration where present)."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.figure import Figure

        names = [n for n in (self.names or list(self._data)) if n in self._data]
        data = {n: self._arrays(n) for n in names}
        # columns with any value (velocity and acceleration are absent without the estimator)
        cols = [
            q
            for q, quantity in enumerate(QUANTITIES)
            if any(np.isfinite(d[1][:, 2 * q : 2 * q + 2]).any() for d in data.values())
        ] or [0]
        rows = max(1, len(names))
        fig = Figure(figsize=(4.2 * len(cols) + 1.5, 1.0 + 1.9 * rows), layout="constrained")
        axes = fig.subplots(rows, len(cols), sharex=True, squeeze=False)
        limits = self._moving_limits(data, cols)
        for r, name in enumerate(names):
            t, vals, valid = data[name]
            is_ref = name == self.reference
            for c, q in enumerate(cols):
                ax = axes[r, c]
                label, unit, _, _ = QUANTITIES[q]
                x, y = vals[:, 2 * q], vals[:, 2 * q + 1]
                ax.plot(t, x, lw=0.9, label="x")
                ax.plot(t, y, lw=0.9, label="y")
                for a, b in invalid_spans(t, valid):
                    ax.axvspan(a, b, color="0.6", alpha=0.35, lw=0)
                ax.grid(True, lw=0.3)
                if r == 0:
                    ax.set_title(f"{label} ({unit})", fontsize="medium")
                if is_ref and limits.get(q) is not None:
                    ax.set_ylim(*limits[q])
                    rms = float(np.sqrt(np.nanmean(np.concatenate([x, y]) ** 2)))
                    ax.text(
                        0.01,
                        0.95,
                        f"reference, fixed scale: RMS {rms:.2g} {unit}",
                        transform=ax.transAxes,
                        va="top",
                        fontsize="small",
                    )
            axes[r, 0].set_ylabel(f"{name}" + (" (reference)" if is_ref else ""))
        if names:
            axes[0, 0].legend(loc="upper right", fontsize="small", ncols=2)
        else:
            axes[0, 0].text(0.5, 0.5, "no data", ha="center", va="center")
        for c in range(len(cols)):
            axes[-1, c].set_xlabel(TIME_LABEL)
        if self.title:
            fig.suptitle(self.title)
        return fig

    def _moving_limits(
        self, data: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]], cols: Sequence[int]
    ) -> dict[int, tuple[float, float] | None]:
        """Per column, the y-limits spanning every moving target (None: none moves)."""
        out: dict[int, tuple[float, float] | None] = {}
        for q in cols:
            parts = [
                d[1][:, 2 * q : 2 * q + 2].ravel() for n, d in data.items() if n != self.reference
            ]
            v = np.concatenate(parts) if parts else np.zeros(0)
            v = v[np.isfinite(v)]
            if v.size == 0 or not np.ptp(v) > 0:
                out[q] = None
                continue
            lo, hi = float(v.min()), float(v.max())
            pad = 0.05 * (hi - lo)
            out[q] = (lo - pad, hi + pad)
        return out

    def abort(self) -> None:
        """Draw nothing (an earlier file at ``path`` is untouched)."""
        self._closed = True

    def __enter__(self) -> PlotSink:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def check_format(path: str | os.PathLike[str]) -> str:
    """The matplotlib format of an image path (by suffix; ``png`` without one).

    Raises
    ------
    OutputError
        The suffix is not an image format matplotlib writes.
    """
    from matplotlib.backend_bases import FigureCanvasBase

    p = Path(path)
    fmt = p.suffix.lower().lstrip(".") or "png"
    formats = FigureCanvasBase.get_supported_filetypes()
    if fmt not in formats:
        raise OutputError(
            f"cannot write the plot {p}: {fmt!r} is not an image format (use "
            f"{', '.join('.' + k for k in sorted(formats))})"
        )
    return fmt
