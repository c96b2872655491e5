"""What a real-time run reports: :class:`Progress`, :class:`WatchdogEvent` and
:class:`RealtimeResult`.

Also the target names of the feedback stream the real-time loop uses (:data:`TABLE`,
:data:`FLOORS`) and the order of the watchdog's elements (:data:`TERM_NAMES`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.results import SimResult, write_metrics, write_timeseries

__all__ = [
    "FLOORS",
    "TABLE",
    "TERM_NAMES",
    "Progress",
    "RealtimeResult",
    "WatchdogEvent",
]

TABLE = "table"
FLOORS = ("floor1", "floor2")
#: order of the watchdog's elements: x, vx, ax of floor1, then of floor2
TERM_NAMES = ("x1_mm", "v1_mm_s", "a1_mm_s2", "x2_mm", "v2_mm_s", "a2_mm_s2")


@dataclass(frozen=True)
class Progress:
    """A periodic status report of the running loop."""

    t_s: float
    nrmse_pct: dict[str, float]
    received: int
    lost: int
    ignored: int
    latency_ms_median: float
    watchdog: str
    overruns: int
    vision_weight: float


@dataclass(frozen=True)
class WatchdogEvent:
    """Something worth saying about the vision feed, at plant time ``t_s``."""

    t_s: float
    kind: str  # watchdog status name, or "stream-missing-targets", "end-of-stream", ...
    message: str


@dataclass
class RealtimeResult:
    """Outcome of a real-time run.

    Attributes
    ----------
    sim : SimResult
        The closed-loop record in the offline runner's format (``metrics()`` gives the
        ``metrics.json`` contract keys).
    vision : dict of ndarray
        Per tick: ``term_<x1_mm|...|a2_mm_s2>`` the watchdog's output given to the
        controller, ``rx_a1_mm_s2``/``rx_a2_mm_s2`` the newest received value (NaN before
        any), ``rx_table_x_mm`` the newest vision table displacement (recorded only: the
        loop uses the table's own sensors), ``vision_weight`` (smallest share of live data
        over the floor accelerations),
        ``watchdog_state`` (0 waiting, 1 live, 2 recovering, 3 hold, 4 faded).
    wall_s, late_ms, compute_ms : ndarray
        Per tick: monotonic time since the start at which the tick took its data (the
        watchdog's time of its output), lateness of the tick's wake-up, and the time from
        the wake-up to the end of the tick.
    events : list of WatchdogEvent
    receive : dict
        Receiver statistics (datagrams, lost, foreign, malformed, latency summaries).
    timing : dict
        ``rate_hz``, ``t0_monotonic_ns`` (``CLOCK_MONOTONIC`` of tick 0's due time),
        ``ticks``, ``overruns`` (ticks started more than one period late), ``slips``
        (re-anchored schedules), ``late_ms`` and ``compute_ms`` summaries.
    ended_by : str
        ``"motion end"``, ``"stopped"``, ``"interrupt"`` or ``"diverged: ..."``.
    stream_targets : list of str
        Target names seen in the stream (unknown ones as ``target<i>``).
    """

    sim: SimResult
    vision: dict[str, np.ndarray]
    wall_s: np.ndarray
    late_ms: np.ndarray
    compute_ms: np.ndarray
    events: list[WatchdogEvent] = field(default_factory=list)
    receive: dict[str, Any] = field(default_factory=dict)
    timing: dict[str, Any] = field(default_factory=dict)
    ended_by: str = ""
    stream_targets: list[str] = field(default_factory=list)
    watchdog: dict[str, Any] = field(default_factory=dict)
    loopback_scene: bool = False

    @property
    def diverged(self) -> bool:
        return self.ended_by.startswith("diverged")

    @property
    def nrmse_pct(self) -> dict[str, float]:
        return self.sim.nrmse_pct

    def metrics(self) -> dict[str, Any]:
        """``metrics.json``: the simulate contract plus ``realtime``, ``receive``, ``watchdog``."""
        m = self.sim.metrics()
        m["realtime"] = {**self.timing, "ended_by": self.ended_by}
        m["receive"] = dict(self.receive)
        m["watchdog"] = {
            **self.watchdog,
            "events": [{"t_s": e.t_s, "kind": e.kind, "message": e.message} for e in self.events],
        }
        m["vision_source"] = "loopback-scene" if self.loopback_scene else "udp stream"
        m["stream_targets"] = list(self.stream_targets)
        return m

    def columns(self) -> dict[str, np.ndarray]:
        """The ``timeseries.csv`` columns (those of ``stvision simulate -o``, then extras)."""
        cols = self.sim.columns()
        cols.update(self.vision)
        cols["wall_s"] = self.wall_s
        cols["tick_late_ms"] = self.late_ms
        cols["compute_ms"] = self.compute_ms
        return cols

    def write(self, out: str | Path, *, plot: bool = True) -> None:
        """Write ``metrics.json``, ``timeseries.csv`` (and ``plot.png``) to ``out``."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_metrics(out / "metrics.json", self.metrics())
        write_timeseries(out / "timeseries.csv", self.columns())
        if plot:
            self._plot(out / "plot.png")

    def _plot(self, path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        s = self.sim
        t = s.t_s
        fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9, 9))
        axes[0].plot(t, s.ref["d_mm"], "k-", lw=1.0, label="reference")
        axes[0].plot(t, s.out["d_mm"], "r--", lw=0.8, label="achieved")
        axes[0].set_ylabel("table d (mm)")
        axes[0].legend(loc="upper right")
        axes[1].plot(t, s.ref["a_mm_s2"], "k-", lw=1.0)
        axes[1].plot(t, s.out["a_mm_s2"], "r--", lw=0.8)
        axes[1].set_ylabel("table a (mm/s²)")
        for i, c in ((1, "C0"), (2, "C1")):
            axes[2].plot(t, self.vision[f"rx_a{i}_mm_s2"], c, lw=0.5, alpha=0.5)
            axes[2].plot(t, self.vision[f"term_a{i}_mm_s2"], c, lw=1.0, label=f"floor{i} term")
        axes[2].set_ylabel("vision a (mm/s²)")
        axes[2].legend(loc="upper right")
        axes[3].plot(t, self.late_ms, "k-", lw=0.5)
        axes[3].set_ylabel("tick late (ms)")
        axes[3].set_xlabel("time (s)")
        for ax in axes:
            ax.grid(alpha=0.3)
        n = s.nrmse_pct
        axes[0].set_title(
            f"real-time {s.controller}, {s.specimen}, {s.motion}: table NRMSE d / v / a "
            f"{n['displacement']:.2f} / {n['velocity']:.2f} / {n['acceleration']:.2f} %"
        )
        fig.tight_layout()
        fig.savefig(path, dpi=90)
        plt.close(fig)
