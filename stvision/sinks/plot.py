"""Plot sink (``stvision extract --plot result.png``): displacement time histories.

One panel per target (x and y displacement in mm against time), spans where the target
was not valid shaded grey. Drawn with matplotlib's Agg backend on :meth:`PlotSink.close`
(the sink only keeps a few floats per frame and target).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from stvision.records import Feedback, Observation

__all__ = ["PlotSink", "invalid_spans"]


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
    """

    #: The plot shows states only.
    wants_observations = False

    def __init__(
        self,
        path: str | os.PathLike[str],
        target_names: Sequence[str] | None = None,
        *,
        title: str = "",
    ) -> None:
        self.path = Path(path)
        self.names = list(target_names) if target_names is not None else None
        self.title = title
        self._data: dict[str, list[tuple[float, float, float, bool]]] = {}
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
            self._data.setdefault(name, []).append((t, s.x_mm, s.y_mm, bool(s.valid)))

    def close(self) -> None:
        """Draw and save the figure; idempotent."""
        if self._closed:
            return
        self._closed = True
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.figure import Figure

        names = [n for n in (self.names or list(self._data)) if n in self._data]
        if not names:
            names = []
        rows = max(1, len(names))
        fig = Figure(figsize=(10, 1.0 + 1.8 * rows), layout="constrained")
        axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
        for ax, name in zip(axes, names, strict=False):
            arr = np.array([d[:3] for d in self._data[name]], dtype=np.float64)
            valid = np.array([d[3] for d in self._data[name]], dtype=bool)
            t, x, y = arr[:, 0], arr[:, 1], arr[:, 2]
            ax.plot(t, np.where(valid, x, np.nan), lw=0.9, label="x")
            ax.plot(t, np.where(valid, y, np.nan), lw=0.9, label="y")
            for a, b in invalid_spans(t, valid):
                ax.axvspan(a, b, color="0.6", alpha=0.35, lw=0)
            ax.set_ylabel(f"{name}\nmm")
            ax.grid(True, lw=0.3)
        if names:
            axes[0].legend(loc="upper right", fontsize="small", ncols=2)
        else:
            axes[0].text(0.5, 0.5, "no data", ha="center", va="center")
        axes[-1].set_xlabel("time (s)")
        if self.title:
            fig.suptitle(self.title)
        if self.path.parent and not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(self.path, dpi=100)

    def __enter__(self) -> PlotSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
