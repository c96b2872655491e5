"""The record of a closed-loop run and its files: metrics.json, timeseries.csv, plot.png.

``timeseries.csv`` has one row per control period and the columns :data:`TIMESERIES_LEADING`
(``time_s``, the reference ``ref_d_mm``, ``ref_v_mm_s``, ``ref_a_mm_s2``), the plant's true
outputs :data:`OUTPUT_NAMES`, :data:`COMMAND_NAMES` (``d_cmd_mm``, ``u_V``), then the
controller's diagnostics and any extra columns of the runner (e.g. the real-time loop's
vision term and tick timing), written with six significant digits.
:func:`write_timeseries` writes it and :func:`read_timeseries` reads it back.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.metrics import nrmse_pct, peak

__all__ = [
    "COMMAND_NAMES",
    "OUTPUT_NAMES",
    "REFERENCE_NAMES",
    "TIMESERIES_LEADING",
    "SimResult",
    "read_timeseries",
    "write_metrics",
    "write_timeseries",
]

#: Plant outputs logged by the runners, in column order (table, floor 1, floor 2).
OUTPUT_NAMES = (
    "d_mm",
    "v_mm_s",
    "a_mm_s2",
    "d1_mm",
    "v1_mm_s",
    "a1_mm_s2",
    "d2_mm",
    "v2_mm_s",
    "a2_mm_s2",
)
#: The reference's signals (keys of :attr:`SimResult.ref`; columns ``ref_<name>``).
REFERENCE_NAMES = ("d_mm", "v_mm_s", "a_mm_s2")
#: The controller's command columns.
COMMAND_NAMES = ("d_cmd_mm", "u_V")
#: The first columns of ``timeseries.csv``.
TIMESERIES_LEADING = ("time_s", *(f"ref_{k}" for k in REFERENCE_NAMES))

_NRMSE_KEYS = {"displacement": "d_mm", "velocity": "v_mm_s", "acceleration": "a_mm_s2"}


@dataclass
class SimResult:
    """Outcome of a closed-loop run. Arrays are sampled at the control period."""

    controller: str
    specimen: str
    motion: str
    dt_s: float
    t_s: np.ndarray
    ref: dict[str, np.ndarray]
    out: dict[str, np.ndarray]
    u_V: np.ndarray
    d_cmd_mm: np.ndarray
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    wall_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def nrmse_pct(self) -> dict[str, float]:
        """NRMSE of eq. (17) in percent, reference vs achieved (true plant outputs)."""
        return {k: nrmse_pct(self.ref[key], self.out[key]) for k, key in _NRMSE_KEYS.items()}

    @property
    def peaks(self) -> dict[str, float]:
        p = {f"ref_{k}": peak(v) for k, v in self.ref.items()}
        p.update({k: peak(v) for k, v in self.out.items() if np.all(np.isfinite(v))})
        p["u_V"] = peak(self.u_V)
        return p

    def metrics(self) -> dict[str, Any]:
        """The ``metrics.json`` document.

        Keys: ``controller``, ``specimen``, ``motion``, ``nrmse_pct`` (``displacement``,
        ``velocity``, ``acceleration``), ``peak`` (absolute peaks of the reference, of the
        finite outputs and of ``u_V``), ``dt_s``, ``wall_s``, then the entries of
        :attr:`info`.
        """
        return {
            "controller": self.controller,
            "specimen": self.specimen,
            "motion": self.motion,
            "nrmse_pct": self.nrmse_pct,
            "peak": self.peaks,
            "dt_s": self.dt_s,
            "wall_s": self.wall_s,
            **self.info,
        }

    def columns(self) -> dict[str, np.ndarray]:
        """The ``timeseries.csv`` columns of this record (see the module docstring)."""
        cols: dict[str, np.ndarray] = {"time_s": self.t_s}
        for k, v in self.ref.items():
            cols[f"ref_{k}"] = v
        cols.update(self.out)
        cols["d_cmd_mm"] = self.d_cmd_mm
        cols["u_V"] = self.u_V
        cols.update(self.diagnostics)
        return cols

    def write(self, out: str | Path, *, plot: bool = True) -> None:
        """Write ``metrics.json``, ``timeseries.csv`` and (``plot``) ``plot.png`` to ``out``."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_metrics(out / "metrics.json", self.metrics())
        write_timeseries(out / "timeseries.csv", self.columns())
        if plot:
            self.plot(out / "plot.png")

    def plot(self, path: str | Path) -> None:
        """Displacement, velocity and acceleration: the reference and the table achieved,
        and each floor (where logged), one panel per quantity (PNG)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7.5))
        labels = ("displacement d (mm)", "velocity v (mm/s)", "acceleration a (mm/s²)")
        floors = (("d1_mm", "v1_mm_s", "a1_mm_s2"), ("d2_mm", "v2_mm_s", "a2_mm_s2"))
        for q, (ax, key, lab) in enumerate(zip(axes, REFERENCE_NAMES, labels, strict=True)):
            ax.plot(self.t_s, self.ref[key], "k-", lw=1.0, label="reference")
            ax.plot(self.t_s, self.out[key], "r--", lw=0.8, label="table achieved")
            for i, names in enumerate(floors):
                if names[q] in self.out:
                    ax.plot(self.t_s, self.out[names[q]], lw=0.7, alpha=0.8, label=f"floor {i + 1}")
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize="small", ncols=2)
        n = self.nrmse_pct
        axes[0].set_title(
            f"{self.controller}, {self.specimen}, {self.motion}: table NRMSE d / v / a "
            f"{n['displacement']:.2f} / {n['velocity']:.2f} / {n['acceleration']:.2f} %"
        )
        axes[-1].set_xlabel("time (s)")
        fig.tight_layout()
        fig.savefig(path, dpi=90)
        plt.close(fig)


def write_metrics(path: str | Path, metrics: Any) -> None:
    """Write a ``metrics.json`` document (indented; numpy scalars as floats)."""
    Path(path).write_text(json.dumps(metrics, indent=2, default=float) + "\n")


def write_timeseries(path: str | Path, columns: Mapping[str, np.ndarray]) -> None:
    """Write ``timeseries.csv``: a header of the column names, then ``%.6g`` values."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[k], float) for k in names])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.6g")


def read_timeseries(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``timeseries.csv`` back: column name -> values (float)."""
    path = Path(path)
    with path.open() as f:
        names = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {nm: data[:, i] for i, nm in enumerate(names)}
