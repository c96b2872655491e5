"""Real-time closed loop: controller + plant simulator paced by the wall clock, fed over UDP.

:func:`run_realtime` runs the same loop as the offline runner (:func:`controller.simulate.run`:
reference -> controller -> plant -> feedback), but one control period per period of the
monotonic clock (``CLOCK_MONOTONIC``; e.g. 1 kHz), and with the *vision-dependent* signals
taken from the live feedback stream (:mod:`stvision.protocol` datagrams, received by a
:class:`stvision.feedback_client.FeedbackReceiver`) instead of from the plant:

- the table's own sensors (LVDT displacement, velocity, accelerometer: target ``table``)
  come from the simulated plant through :class:`controller.simulate.IdealSensorFeedback`,
  exactly as offline;
- the floors' states (``floor1``, ``floor2``: x, vx and ax, of which the MRAC regressor uses
  the accelerations) come from the newest datagram, matched by target name (FNV-1a name
  hash of the datagram records), and pass through a
  :class:`stvision.feedback_client.VisionWatchdog`: while datagrams arrive the values pass
  through; when none (or only invalid ones) came for ``timeout_s`` the last value is held
  and faded linearly to zero over ``fade_s``; on return it cross-fades back. The term the
  controller sees is therefore continuous (never a jump), and every transition is logged
  and reported (:attr:`RealtimeResult.events`).

Scheduling: tick ``k`` is due at ``t0 + k dt`` on the monotonic clock. Between ticks the
loop waits in ``select()`` on the receiver's socket, so datagrams are decoded and time-stamped
as they arrive (their latency is measured at arrival), and wakes for the tick. A tick that
starts more than one period late is an *overrun* (counted; the loop catches up by running
late ticks back to back, so plant time stays ``k dt``); if it falls more than ``max_lag_s``
behind, the schedule is re-anchored (a *slip*: wall time then runs ahead of plant time by the
slip). Tick lateness and compute time are recorded per tick.

What this demonstrates in the two-process demo (``stvision live`` in one process, ``stvision
control`` in another): the real-time plumbing (UDP decode, name matching, sequence loss and
latency accounting), the pacing of a 1 kHz loop in Python, and the watchdog. The floors'
motion in the stream is whatever the live source shows (e.g. the synthetic camera's sine),
*not* this plant's response, so the MRAC's specimen-force compensation is fed a signal that
is physically unrelated to the simulated frame; the NRMSE is then that of a controller with a
disturbance on its feed-forward, not a measure of the method. For a physically consistent
loop use :class:`PlantScenePublisher` (``--loopback-scene``): a thread in the same process
samples the plant's true floor motion at the camera rate, adds the vision noise of
:class:`~controller.simulate.SensorModel` and a processing delay, and publishes it as
datagrams to the listening address, so vision and plant agree and the whole UDP path and
watchdog are in the loop. It does not render and track images (doing that at 240 frames/s
next to a 1 kHz loop does not fit two shared cores); the offline vision-in-the-loop runner
(issue 8) covers the image path.
"""

from __future__ import annotations

import logging
import math
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.api import Controller, Reference
from controller.motions import Motion
from controller.plant import Plant, PlantOutputs
from controller.simulate import OUTPUT_NAMES, IdealSensorFeedback, SensorModel, SimResult
from stvision.feedback_client import FeedbackReceiver, VisionWatchdog, WatchdogStatus
from stvision.protocol import Datagram, name_hash
from stvision.records import Feedback, State
from stvision.stats import summary_ms

__all__ = [
    "TABLE",
    "FLOORS",
    "RealtimeConfig",
    "Progress",
    "WatchdogEvent",
    "RealtimeResult",
    "PlantScenePublisher",
    "run_realtime",
]

log = logging.getLogger(__name__)

TABLE = "table"
FLOORS = ("floor1", "floor2")
#: order of the watchdog's elements: x, vx, ax of floor1, then of floor2
TERM_NAMES = ("x1_mm", "v1_mm_s", "a1_mm_s2", "x2_mm", "v2_mm_s", "a2_mm_s2")
#: names recognised in the stream (``ground``: the default scene's reference, for reports)
_HASHES = {name_hash(n): n for n in (TABLE, *FLOORS, "ground")}
_STATUS_CODE = {
    WatchdogStatus.WAITING: 0,
    WatchdogStatus.LIVE: 1,
    WatchdogStatus.RECOVERING: 2,
    WatchdogStatus.HOLD: 3,
    WatchdogStatus.FADED: 4,
}
_NAN6 = np.full(6, np.nan)
_NAN6.setflags(write=False)


@dataclass(frozen=True)
class RealtimeConfig:
    """Timing and watchdog settings of :func:`run_realtime`.

    Attributes
    ----------
    timeout_s, fade_s : float
        Watchdog: time without fresh data before holding/fading, and fade duration.
    progress_every_s : float
        Period (plant time) of :class:`Progress` reports (logged and passed to the callback).
    max_lag_s : float
        Lateness beyond which the schedule is re-anchored instead of caught up.
    spin_s : float
        Busy-wait this long before each tick instead of sleeping (0: sleep only; a spin
        lowers the tick jitter at the cost of CPU).
    wait_first_s : float
        Wait up to this long for the first datagram before starting (0: start at once).
    stroke_mm : float
        The loop stops (diverged) if the table leaves this stroke.
    """

    timeout_s: float = 0.025
    fade_s: float = 0.2
    progress_every_s: float = 1.0
    max_lag_s: float = 0.05
    spin_s: float = 0.0
    wait_first_s: float = 0.0
    stroke_mm: float = 75.0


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
        Per tick: monotonic time since the start, lateness of the tick's start, compute time.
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
        s = self.sim
        cols: dict[str, np.ndarray] = {"time_s": s.t_s}
        for k, v in s.ref.items():
            cols[f"ref_{k}"] = v
        cols.update(s.out)
        cols["d_cmd_mm"] = s.d_cmd_mm
        cols["u_V"] = s.u_V
        cols.update(s.diagnostics)
        cols.update(self.vision)
        cols["wall_s"] = self.wall_s
        cols["tick_late_ms"] = self.late_ms
        cols["compute_ms"] = self.compute_ms
        return cols

    def write(self, out: str | Path, *, plot: bool = True) -> None:
        """Write ``metrics.json``, ``timeseries.csv`` (and ``plot.png``) to ``out``."""
        import json

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(
            json.dumps(self.metrics(), indent=2, default=float) + "\n"
        )
        cols = self.columns()
        names = list(cols)
        data = np.column_stack([np.asarray(cols[k], float) for k in names])
        np.savetxt(
            out / "timeseries.csv",
            data,
            delimiter=",",
            header=",".join(names),
            comments="",
            fmt="%.6g",
        )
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
        axes[0].set_ylabel("table d [mm]")
        axes[0].legend(loc="upper right")
        axes[1].plot(t, s.ref["a_mm_s2"], "k-", lw=1.0)
        axes[1].plot(t, s.out["a_mm_s2"], "r--", lw=0.8)
        axes[1].set_ylabel("table a [mm/s²]")
        for i, c in ((1, "C0"), (2, "C1")):
            axes[2].plot(t, self.vision[f"rx_a{i}_mm_s2"], c, lw=0.5, alpha=0.5)
            axes[2].plot(t, self.vision[f"term_a{i}_mm_s2"], c, lw=1.0, label=f"floor{i} term")
        axes[2].set_ylabel("vision a [mm/s²]")
        axes[2].legend(loc="upper right")
        axes[3].plot(t, self.late_ms, "k-", lw=0.5)
        axes[3].set_ylabel("tick late [ms]")
        axes[3].set_xlabel("time [s]")
        for ax in axes:
            ax.grid(alpha=0.3)
        n = s.nrmse_pct
        axes[0].set_title(
            f"real-time {s.controller}, {s.specimen}, {s.motion}: NRMSE "
            f"{n['displacement']:.2f} / {n['velocity']:.2f} / {n['acceleration']:.2f} %"
        )
        fig.tight_layout()
        fig.savefig(path, dpi=90)
        plt.close(fig)


class PlantScenePublisher:
    """Publish the plant's own floor motion as feedback datagrams (the ``--loopback-scene``).

    A daemon thread wakes at ``fps``, takes the newest plant outputs handed over by the
    control loop (:meth:`observe`), adds :class:`SensorModel` white noise (the camera's
    measurement noise), waits ``delay_s`` (tracking and estimation time), and sends one
    datagram with targets ``table``, ``floor1``, ``floor2`` to ``url`` (capture time = when
    the sample was taken). Closing sends the end-of-stream datagrams.

    Parameters
    ----------
    url : str
        Destination ``udp://HOST:PORT`` (the controller's listening address).
    fps : float
        Camera frame rate.
    sensor : SensorModel
        Noise levels (``noise_d_mm``, ``noise_v_mm_s``, ``noise_a_mm_s2``) and seed.
    delay_s : float
        Processing delay between the sample and the datagram.
    """

    def __init__(
        self,
        url: str,
        *,
        fps: float = 240.0,
        sensor: SensorModel | None = None,
        delay_s: float = 0.002,
    ) -> None:
        from stvision.sinks.udp import UdpSink

        if fps <= 0:
            raise ValueError("fps must be positive")
        self.fps = float(fps)
        self.sensor = sensor or SensorModel.vision()
        self.delay_s = max(0.0, float(delay_s))
        self._udp = UdpSink(url, (TABLE, *FLOORS))
        self._latest: tuple[int, PlantOutputs] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loopback-scene", daemon=True)
        self.frames = 0

    def observe(self, t_ns: int, truth: PlantOutputs) -> None:
        """Hand over the plant's outputs at monotonic time ``t_ns`` (called by the loop)."""
        self._latest = (t_ns, truth)

    def start(self) -> PlantScenePublisher:
        self._thread.start()
        return self

    def _run(self) -> None:
        s = self.sensor
        rng = np.random.default_rng(s.seed + 1)
        sig = np.array([s.noise_d_mm, s.noise_v_mm_s, s.noise_a_mm_s2] * 3)
        period = 1.0 / self.fps
        t_next = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            t_next += period
            wait = t_next - time.monotonic()
            if wait > 0:
                if self._stop.wait(wait):
                    break
            else:
                t_next = time.monotonic()  # late: no burst of catch-up frames
            snap = self._latest
            if snap is None:
                continue
            t_ns, y = snap
            v = np.array(y.kinematics()) + rng.standard_normal(9) * sig
            if self.delay_s and self._stop.wait(self.delay_s):
                break
            t_s = t_ns * 1e-9
            states = {
                name: State(seq, t_s, name, v[3 * i], 0.0, v[3 * i + 1], 0.0, v[3 * i + 2], 0.0)
                for i, name in enumerate((TABLE, *FLOORS))
                if math.isfinite(v[3 * i])
            }
            self._udp.write(Feedback(seq, seq, t_s, states, t_ns))
            seq += 1
            self.frames = seq

    def close(self) -> None:
        """Stop the thread and send the end-of-stream datagrams; idempotent."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self._udp.close()

    def __enter__(self) -> PlantScenePublisher:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


class _VisionInput:
    """Datagram -> (values, valid) of the watchdog's six elements; remembers what it saw."""

    def __init__(self) -> None:
        self.names_seen: list[str] | None = None
        self.raw = np.full(6, np.nan)
        self.table_x_mm = math.nan

    def extract(self, dg: Datagram) -> tuple[np.ndarray, np.ndarray]:
        vals = np.full(6, np.nan)
        ok = np.zeros(6, bool)
        names = []
        for r in dg.targets:
            name = _HASHES.get(r.name_hash)
            names.append(name or f"target{r.index}")
            if name is None or name == "ground":
                continue
            if name == TABLE:
                if r.valid:
                    self.table_x_mm = r.x_mm
                continue
            j = 3 * FLOORS.index(name)
            if r.valid:
                vals[j : j + 3] = (r.x_mm, r.vx_mm_s, r.ax_mm_s2)
                ok[j : j + 3] = True
        if self.names_seen is None and not dg.end_of_stream:
            self.names_seen = names
        ok &= np.isfinite(vals)
        self.raw[ok] = vals[ok]
        return vals, ok


def run_realtime(
    controller: Controller,
    plant: Plant,
    motion: Motion,
    receiver: FeedbackReceiver,
    *,
    sensor: SensorModel | None = None,
    specimen: str = "",
    config: RealtimeConfig | None = None,
    scene: PlantScenePublisher | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    on_event: Callable[[WatchdogEvent], None] | None = None,
    stop: threading.Event | None = None,
    on_start: Callable[[], None] | None = None,
    clock_ns: Callable[[], int] = time.monotonic_ns,
) -> RealtimeResult:
    """Run the closed loop in real time at the motion's sample rate (see module docstring).

    Parameters
    ----------
    controller, plant, motion :
        As for :func:`controller.simulate.run` (``plant.dt_s`` must equal ``motion.dt_s``,
        the control period).
    receiver : FeedbackReceiver
        Bound to the address the vision stream is sent to (not closed here).
    sensor : SensorModel
        The table's own sensors (default: :meth:`SensorModel.vision` as offline).
    scene : PlantScenePublisher, optional
        Loopback scene: given the plant's outputs at every tick (start it before).
    on_progress, on_event : callable, optional
        Called with every :class:`Progress` report and every :class:`WatchdogEvent`.
    stop : threading.Event, optional
        Set it to end the run early (``ended_by = "stopped"``).
    on_start : callable, optional
        Called once when the set-up (controller design, preview) is done, just before
        tick 0 is scheduled.

    Returns
    -------
    RealtimeResult
        Also when the loop diverged (``ended_by`` starts with ``"diverged"``) or was
        interrupted (Ctrl-C: ``"interrupt"``): what was measured is kept.
    """
    cfg = config or RealtimeConfig()
    dt = motion.dt_s
    if abs(plant.dt_s - dt) > 1e-12:
        raise ValueError(f"plant period {plant.dt_s} != motion period {dt}")
    n = motion.d_mm.size
    dt_ns = int(round(dt * 1e9))
    fbp = IdealSensorFeedback(sensor or SensorModel.vision(), has_frame=plant.has_frame)
    plant.reset()
    fbp.reset(dt)
    controller.reset(dt)
    prep = getattr(controller, "prepare", None)
    if prep is not None:
        prep(motion.d_mm)
    wd = VisionWatchdog(
        6,
        timeout_s=cfg.timeout_s,
        fade_s=cfg.fade_s,
        clock=lambda: clock_ns() * 1e-9,
        name="vision term (floor states)",
    )
    vin = _VisionInput()
    events: list[WatchdogEvent] = []

    def event(t_s: float, kind: str, msg: str, level: int = logging.INFO) -> None:
        ev = WatchdogEvent(t_s, kind, msg)
        events.append(ev)
        log.log(level, "t = %.3f s: %s", t_s, msg)
        if on_event is not None:
            on_event(ev)

    rd, rv, ra = motion.d_mm, motion.v_mm_s, motion.a_mm_s2
    out = np.full((n, 9), np.nan)
    u_log = np.zeros(n)
    c_log = np.zeros(n)
    diag_keys = list(controller.diagnostics().keys())
    diag = np.full((n, len(diag_keys)), np.nan)
    term = np.full((n, 6), np.nan)
    rx_a = np.full((n, 3), np.nan)
    weight = np.full(n, np.nan)
    wd_state = np.zeros(n)
    wall = np.full(n, np.nan)
    late = np.full(n, np.nan)
    comp = np.full(n, np.nan)
    use_lat: list[float] = []  # ms from capture to the tick that first uses a datagram
    stream_state = {"eos": False, "checked": False, "fresh": False}

    def take(dg: Datagram, t_rx_ns: int, t_s: float) -> None:
        vals, ok = vin.extract(dg)
        if not stream_state["checked"] and vin.names_seen is not None:
            stream_state["checked"] = True
            missing = [nm for nm in FLOORS if nm not in vin.names_seen]
            if missing:
                event(
                    t_s,
                    "stream-missing-targets",
                    f"the stream carries targets {vin.names_seen} but not {missing}: "
                    "their vision term stays 0 (no floor feedback from vision)",
                    logging.WARNING,
                )
        if dg.end_of_stream:
            if not stream_state["eos"]:
                stream_state["eos"] = True
                event(t_s, "end-of-stream", "the vision stream ended (end-of-stream datagram)")
            return
        if stream_state["eos"]:
            stream_state["eos"] = False
            event(t_s, "stream-restarted", "the vision stream started again", logging.INFO)
        if ok.any():
            wd.feed(vals, ok, now=t_rx_ns * 1e-9)
            if dg.t_capture_ns:
                stream_state["fresh"] = True
                use_lat.append((t_rx_ns - dg.t_capture_ns) * 1e-6)

    rx_sock = [receiver]

    def drain(t_s: float) -> None:
        for dg, t_rx in receiver.poll():
            take(dg, t_rx, t_s)

    if cfg.wait_first_s > 0:
        got = receiver.recv(timeout_s=cfg.wait_first_s)
        if got is None:
            event(
                0.0,
                "no-stream",
                f"no datagram within {cfg.wait_first_s:g} s: starting without vision",
                logging.WARNING,
            )
        else:
            take(got[0], got[1], 0.0)

    spin_ns = int(cfg.spin_s * 1e9)
    max_lag_ns = int(cfg.max_lag_s * 1e9)
    prog_every = max(1, int(round(cfg.progress_every_s / dt)))
    sse = np.zeros(3)
    rmax = np.zeros(3)
    overruns = slips = 0
    status = wd.status
    ended_by = "motion end"
    k = 0
    if on_start is not None:
        on_start()
    t0 = clock_ns()
    shift = 0
    try:
        while k < n:
            if stop is not None and stop.is_set():
                ended_by = "stopped"
                break
            t = k * dt
            due = t0 + shift + k * dt_ns
            now = clock_ns()
            while now < due:  # wait for the tick, taking datagrams as they arrive
                rem = due - now
                if rem > spin_ns:
                    r, _, _ = select.select(rx_sock, [], [], (rem - spin_ns) * 1e-9)
                    if r:
                        drain(t)
                now = clock_ns()
            lag = now - due
            if lag > dt_ns:
                overruns += 1
                if lag > max_lag_ns:
                    slips += 1
                    shift += lag
                    log.warning("t = %.3f s: %.1f ms behind schedule: re-anchored", t, lag * 1e-6)
            drain(t)
            wall[k] = (now - t0) * 1e-9
            late[k] = lag * 1e-6
            # the vision term, through the watchdog
            v = wd.output(now=now * 1e-9)
            st = wd.status
            if st != status:
                event(t, st, _describe(status, st, cfg, wd.timeouts > 0))
                status = st
            term[k] = v
            rx_a[k] = vin.raw[2], vin.raw[5], vin.table_x_mm
            w = wd.weight
            weight[k] = min(w[2], w[5])
            wd_state[k] = _STATUS_CODE.get(st, -1)
            # plant and the table's own sensors
            y = plant.outputs()
            out[k] = y.kinematics()
            if scene is not None:
                scene.observe(now, y)
            if not (abs(y.d_mm) <= cfg.stroke_mm):
                ended_by = (
                    f"diverged: table displacement {y.d_mm:.1f} mm beyond the stroke "
                    f"(+-{cfg.stroke_mm:g} mm) at t = {t:.3f} s"
                )
                break
            fbp.observe(t, y)
            fb0 = fbp.latest(t)
            states = dict(fb0.states)
            for i, name in enumerate(FLOORS):
                j = 3 * i
                states[name] = State(
                    fb0.frame, fb0.t_s, name, v[j], 0.0, v[j + 1], 0.0, v[j + 2], 0.0, _NAN6
                )
            fb = Feedback(fb0.seq, fb0.frame, fb0.t_s, states)
            cmd = controller.step(t, Reference(t, rd[k], rv[k], ra[k]), fb)
            u = cmd.u_V
            if not math.isfinite(u) or not math.isfinite(cmd.d_cmd_mm):
                ended_by = f"diverged: non-finite command at t = {t:.3f} s"
                break
            u_log[k] = u
            c_log[k] = cmd.d_cmd_mm
            if diag_keys:
                dg = controller.diagnostics()
                diag[k] = [dg[key] for key in diag_keys]
            plant.step(u)
            # running NRMSE (eq. 17)
            e = (rd[k] - y.d_mm, rv[k] - y.v_mm_s, ra[k] - y.a_mm_s2)
            for i in range(3):
                sse[i] += e[i] * e[i]
            rmax = np.maximum(rmax, (abs(rd[k]), abs(rv[k]), abs(ra[k])))
            k += 1
            comp[k - 1] = (clock_ns() - now) * 1e-6
            if k % prog_every == 0:
                rms = np.sqrt(sse / k)
                nr = np.where(rmax > 0, 100.0 * rms / np.where(rmax > 0, rmax, 1.0), np.nan)
                rs = receiver.stats
                lat = rs.latencies_ms[-200:]
                p = Progress(
                    t_s=k * dt,
                    nrmse_pct=dict(
                        zip(("displacement", "velocity", "acceleration"), nr.tolist(), strict=True)
                    ),
                    received=rs.received,
                    lost=rs.lost,
                    ignored=rs.foreign + rs.malformed,
                    latency_ms_median=float(np.median(lat)) if lat else math.nan,
                    watchdog=st,
                    overruns=overruns,
                    vision_weight=float(weight[k - 1]),
                )
                log.info(
                    "t = %.1f s: NRMSE d %.2f v %.2f a %.2f %%, %d datagrams, watchdog %s",
                    p.t_s,
                    *nr.tolist(),
                    p.received,
                    st,
                )
                if on_progress is not None:
                    on_progress(p)
    except KeyboardInterrupt:
        ended_by = "interrupt"
    if k == 0:
        k = 1  # keep one (initial) sample so that the record is well formed
        y = plant.outputs()
        out[0] = y.kinematics()
    wall_total = (clock_ns() - t0) * 1e-9
    rs = receiver.stats
    names = OUTPUT_NAMES
    sim = SimResult(
        controller=controller.name,
        specimen=specimen,
        motion=motion.name,
        dt_s=dt,
        t_s=np.arange(k) * dt,
        ref={"d_mm": rd[:k], "v_mm_s": rv[:k], "a_mm_s2": ra[:k]},
        out={nm: out[:k, i] for i, nm in enumerate(names)},
        u_V=u_log[:k],
        d_cmd_mm=c_log[:k],
        diagnostics={key: diag[:k, i] for i, key in enumerate(diag_keys)},
        wall_s=wall_total,
    )
    vision = {f"term_{nm}": term[:k, i] for i, nm in enumerate(TERM_NAMES)}
    vision["rx_a1_mm_s2"] = rx_a[:k, 0]
    vision["rx_a2_mm_s2"] = rx_a[:k, 1]
    vision["rx_table_x_mm"] = rx_a[:k, 2]
    vision["vision_weight"] = weight[:k]
    vision["watchdog_state"] = wd_state[:k]
    lat_all = np.asarray(rs.latencies_ms, float)
    receive = {
        "datagrams": rs.received - rs.end_of_stream,
        "end_of_stream": rs.end_of_stream,
        "lost": rs.lost,
        "loss_pct": rs.loss_pct,
        "duplicate_or_late": rs.duplicate_or_late,
        "foreign": rs.foreign,
        "malformed": rs.malformed,
        "rate_hz": (rs.received - rs.end_of_stream) / wall_total if wall_total > 0 else math.nan,
        "latency_ms": summary_ms(lat_all),
        "latency_note": "receive time (select wake-up) minus the frame's capture time",
    }
    done = np.isfinite(late[:k])
    timing = {
        "rate_hz": 1.0 / dt,
        "t0_monotonic_ns": t0,
        "ticks": int(done.sum()),
        "overruns": overruns,
        "slips": slips,
        "wall_s": wall_total,
        "late_ms": summary_ms(late[:k]),
        "compute_ms": summary_ms(comp[:k]),
    }
    watchdog = {
        "timeout_s": cfg.timeout_s,
        "fade_s": cfg.fade_s,
        "engaged": wd.timeouts,
        "stale_s": wd.stale_s,
        "final_status": wd.status,
    }
    res = RealtimeResult(
        sim=sim,
        vision=vision,
        wall_s=wall[:k],
        late_ms=late[:k],
        compute_ms=comp[:k],
        events=events,
        receive=receive,
        timing=timing,
        ended_by=ended_by,
        stream_targets=list(vin.names_seen or []),
        watchdog=watchdog,
        loopback_scene=scene is not None,
    )
    if res.diverged:
        log.error("%s: %s; the loop was stopped", controller.name, ended_by)
    return res


def _describe(old: str, new: str, cfg: RealtimeConfig, engaged_before: bool) -> str:
    if new == WatchdogStatus.HOLD:
        return (
            f"watchdog engaged: no fresh vision data for {cfg.timeout_s * 1e3:.0f} ms, holding "
            f"the floor term and fading it to 0 over {cfg.fade_s * 1e3:.0f} ms"
        )
    if new == WatchdogStatus.FADED:
        return "watchdog: vision term faded out (0)"
    if new == WatchdogStatus.RECOVERING:
        if old == WatchdogStatus.WAITING:
            return f"first vision data: fading the term in over {cfg.fade_s * 1e3:.0f} ms"
        return f"watchdog: vision data back, fading the term in over {cfg.fade_s * 1e3:.0f} ms"
    if new == WatchdogStatus.LIVE:
        return "watchdog: vision term live" + (" again (recovered)" if engaged_before else "")
    return f"watchdog: {old} -> {new}"
