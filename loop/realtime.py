"""Real-time closed loop: controller + plant simulator paced by the wall clock, fed over UDP.

:func:`run_realtime` steps the same closed loop as the offline runner
(:class:`controller.closed_loop.ClosedLoop`: reference -> controller -> plant -> feedback),
but one control period per period of the monotonic clock (``CLOCK_MONOTONIC``; e.g. 1 kHz),
and with the *vision-dependent* signals taken from the live feedback stream
(:mod:`stvision.protocol` datagrams, received by a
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
loop use :class:`~loop.loopback.PlantScenePublisher` (``--loopback-scene``): a thread in
the same process samples the plant's true floor motion at the camera rate, adds the vision
noise of :class:`~controller.simulate.SensorModel` and a processing delay, and publishes it
as datagrams to the listening address, so vision and plant agree and the whole UDP path
and watchdog are in the loop. It does not render and track images (doing that at 240
frames/s next to a 1 kHz loop does not fit two shared cores); the offline
vision-in-the-loop runner (:mod:`loop.vision_feedback`) covers the image path.
"""

from __future__ import annotations

import logging
import math
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.api import Controller
from controller.closed_loop import ClosedLoop, LoopDiverged
from controller.motions import Motion
from controller.plant import Plant, PlantOutputs
from controller.simulate import IdealSensorFeedback, SensorModel
from loop.loopback import PlantScenePublisher
from loop.realtime_result import (
    FLOORS,
    TABLE,
    TERM_NAMES,
    Progress,
    RealtimeResult,
    WatchdogEvent,
)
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


class _StreamFeedback:
    """Feedback provider: the table from its own (simulated) sensors, the floors from
    :attr:`term` (the watchdog's output, set before every tick).

    Also hands the plant's outputs to the loopback scene, stamped :attr:`now_ns`.
    """

    def __init__(
        self, sensor: SensorModel, has_frame: bool, scene: PlantScenePublisher | None
    ) -> None:
        self.sensors = IdealSensorFeedback(sensor, has_frame=has_frame)
        self.scene = scene
        self.term: np.ndarray = np.zeros(6)
        self.now_ns = 0

    def reset(self, dt_s: float) -> None:
        self.sensors.reset(dt_s)

    def observe(self, t_s: float, truth: PlantOutputs) -> None:
        if self.scene is not None:
            self.scene.observe(self.now_ns, truth)
        self.sensors.observe(t_s, truth)

    def latest(self, t_s: float) -> Feedback:
        fb0 = self.sensors.latest(t_s)
        v = self.term
        states = dict(fb0.states)
        for i, name in enumerate(FLOORS):
            j = 3 * i
            states[name] = State(
                fb0.frame, fb0.t_s, name, v[j], 0.0, v[j + 1], 0.0, v[j + 2], 0.0, _NAN6
            )
        return Feedback(fb0.seq, fb0.frame, fb0.t_s, states)


class _Stream:
    """The vision stream: received datagrams into the watchdog, and the events worth saying."""

    def __init__(
        self,
        receiver: FeedbackReceiver,
        watchdog: VisionWatchdog,
        on_event: Callable[[WatchdogEvent], None] | None,
    ) -> None:
        self.receiver = receiver
        self.wd = watchdog
        self.vin = _VisionInput()
        self.events: list[WatchdogEvent] = []
        self.on_event = on_event
        self.eos = False
        self.checked = False

    def event(self, t_s: float, kind: str, msg: str, level: int = logging.INFO) -> None:
        ev = WatchdogEvent(t_s, kind, msg)
        self.events.append(ev)
        log.log(level, "t = %.3f s: %s", t_s, msg)
        if self.on_event is not None:
            self.on_event(ev)

    def take(self, dg: Datagram, t_rx_ns: int, t_s: float) -> None:
        """One received datagram (``t_rx_ns``: its arrival), at plant time ``t_s``."""
        vin = self.vin
        vals, ok = vin.extract(dg)
        if not self.checked and vin.names_seen is not None:
            self.checked = True
            missing = [nm for nm in FLOORS if nm not in vin.names_seen]
            if missing:
                self.event(
                    t_s,
                    "stream-missing-targets",
                    f"the stream carries targets {vin.names_seen} but not {missing}: "
                    "their vision term stays 0 (no floor feedback from vision)",
                    logging.WARNING,
                )
        if dg.end_of_stream:
            if not self.eos:
                self.eos = True
                self.event(t_s, "end-of-stream", "the vision stream ended (end-of-stream datagram)")
            return
        if self.eos:
            self.eos = False
            self.event(t_s, "stream-restarted", "the vision stream started again", logging.INFO)
        if ok.any():
            self.wd.feed(vals, ok, now=t_rx_ns * 1e-9)

    def drain(self, t_s: float) -> None:
        """Take every datagram waiting on the socket."""
        for dg, t_rx in self.receiver.poll():
            self.take(dg, t_rx, t_s)

    def wait_first(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for the first datagram."""
        got = self.receiver.recv(timeout_s=timeout_s)
        if got is None:
            self.event(
                0.0,
                "no-stream",
                f"no datagram within {timeout_s:g} s: starting without vision",
                logging.WARNING,
            )
        else:
            self.take(got[0], got[1], 0.0)


class _RunningNrmse:
    """NRMSE of eq. (17) of the table's d, v, a over the ticks so far."""

    def __init__(self) -> None:
        self.sse = np.zeros(3)
        self.rmax = np.zeros(3)

    def add(self, ref: tuple[float, float, float], y: PlantOutputs) -> None:
        e = (ref[0] - y.d_mm, ref[1] - y.v_mm_s, ref[2] - y.a_mm_s2)
        for i in range(3):
            self.sse[i] += e[i] * e[i]
        self.rmax = np.maximum(self.rmax, (abs(ref[0]), abs(ref[1]), abs(ref[2])))

    def pct(self, k: int) -> np.ndarray:
        rms = np.sqrt(self.sse / k)
        rmax = self.rmax
        return np.where(rmax > 0, 100.0 * rms / np.where(rmax > 0, rmax, 1.0), np.nan)


class _RealtimeRun:
    """The state of one :func:`run_realtime` call: the loop, the stream, the schedule, logs."""

    def __init__(
        self,
        loop: ClosedLoop,
        fb: _StreamFeedback,
        stream: _Stream,
        cfg: RealtimeConfig,
        clock_ns: Callable[[], int],
        on_progress: Callable[[Progress], None] | None,
    ) -> None:
        self.loop = loop
        self.fb = fb
        self.stream = stream
        self.cfg = cfg
        self.clock_ns = clock_ns
        self.on_progress = on_progress
        n = loop.n
        dt = loop.dt_s
        self.dt_ns = int(round(dt * 1e9))
        self.spin_ns = int(cfg.spin_s * 1e9)
        self.max_lag_ns = int(cfg.max_lag_s * 1e9)
        self.prog_every = max(1, int(round(cfg.progress_every_s / dt)))
        self.term = np.full((n, 6), np.nan)
        self.rx = np.full((n, 3), np.nan)  # newest received a1, a2, table x
        self.weight = np.full(n, np.nan)
        self.wd_state = np.zeros(n)
        self.wall = np.full(n, np.nan)
        self.late = np.full(n, np.nan)
        self.comp = np.full(n, np.nan)
        self.nrmse = _RunningNrmse()
        self.overruns = self.slips = 0
        self.status = stream.wd.status
        self.t0 = 0
        self.shift = 0

    def run(self, stop: threading.Event | None) -> str:
        """Tick until the motion ends; returns ``ended_by``."""
        loop = self.loop
        self.t0 = self.clock_ns()
        try:
            while loop.k < loop.n:
                if stop is not None and stop.is_set():
                    return "stopped"
                now = self._wait_for_tick(loop.k)
                try:
                    self._tick(now)
                except LoopDiverged as exc:
                    return f"diverged: {exc.reason}"
                if loop.k % self.prog_every == 0:
                    self._progress()
        except KeyboardInterrupt:
            return "interrupt"
        return "motion end"

    def _wait_for_tick(self, k: int) -> int:
        """Wait for tick ``k``'s due time, taking datagrams as they arrive; returns the
        wake-up time (ns)."""
        t = k * self.loop.dt_s
        due = self.t0 + self.shift + k * self.dt_ns
        now = self.clock_ns()
        rx_sock = [self.stream.receiver]
        while now < due:
            rem = due - now
            if rem > self.spin_ns:
                r, _, _ = select.select(rx_sock, [], [], (rem - self.spin_ns) * 1e-9)
                if r:
                    self.stream.drain(t)
            now = self.clock_ns()
        lag = now - due
        if lag > self.dt_ns:
            self.overruns += 1
            if lag > self.max_lag_ns:
                self.slips += 1
                self.shift += lag
                log.warning("t = %.3f s: %.1f ms behind schedule: re-anchored", t, lag * 1e-6)
        self.late[k] = lag * 1e-6
        return now

    def _tick(self, wake_ns: int) -> None:
        """The newest datagrams, the vision term through the watchdog, then one step of the
        closed loop (the term and the loopback scene are stamped after the datagrams are
        taken, so that no datagram is newer than the tick that uses it)."""
        loop, stream = self.loop, self.stream
        k = loop.k
        t = k * loop.dt_s
        stream.drain(t)
        now = self.clock_ns()
        self.wall[k] = (now - self.t0) * 1e-9
        wd = stream.wd
        v = wd.output(now=now * 1e-9)
        st = wd.status
        if st != self.status:
            stream.event(t, st, _describe(self.status, st, self.cfg, wd.timeouts > 0))
            self.status = st
        self.term[k] = v
        vin = stream.vin
        self.rx[k] = vin.raw[2], vin.raw[5], vin.table_x_mm
        w = wd.weight
        self.weight[k] = min(w[2], w[5])
        self.wd_state[k] = _STATUS_CODE.get(st, -1)
        self.fb.term = v
        self.fb.now_ns = now
        y = loop.step()
        m = loop.motion
        self.nrmse.add((m.d_mm[k], m.v_mm_s[k], m.a_mm_s2[k]), y)
        self.comp[k] = (self.clock_ns() - wake_ns) * 1e-6

    def _progress(self) -> None:
        k = self.loop.k
        nr = self.nrmse.pct(k)
        rs = self.stream.receiver.stats
        lat = rs.latencies_ms[-200:]
        p = Progress(
            t_s=k * self.loop.dt_s,
            nrmse_pct=dict(
                zip(("displacement", "velocity", "acceleration"), nr.tolist(), strict=True)
            ),
            received=rs.received,
            lost=rs.lost,
            ignored=rs.foreign + rs.malformed,
            latency_ms_median=float(np.median(lat)) if lat else math.nan,
            watchdog=self.status,
            overruns=self.overruns,
            vision_weight=float(self.weight[k - 1]),
        )
        log.info(
            "t = %.1f s: NRMSE d %.2f v %.2f a %.2f %%, %d datagrams, watchdog %s",
            p.t_s,
            *nr.tolist(),
            p.received,
            self.status,
        )
        if self.on_progress is not None:
            self.on_progress(p)

    def vision_columns(self, k: int) -> dict[str, np.ndarray]:
        """The per-tick vision columns of :attr:`RealtimeResult.vision` (``k`` ticks)."""
        vision = {f"term_{nm}": self.term[:k, i] for i, nm in enumerate(TERM_NAMES)}
        vision["rx_a1_mm_s2"] = self.rx[:k, 0]
        vision["rx_a2_mm_s2"] = self.rx[:k, 1]
        vision["rx_table_x_mm"] = self.rx[:k, 2]
        vision["vision_weight"] = self.weight[:k]
        vision["watchdog_state"] = self.wd_state[:k]
        return vision

    def timing(self, k: int, wall_total_s: float) -> dict[str, Any]:
        """:attr:`RealtimeResult.timing` over the first ``k`` ticks."""
        done = np.isfinite(self.late[:k])
        return {
            "rate_hz": 1.0 / self.loop.dt_s,
            "t0_monotonic_ns": self.t0,
            "ticks": int(done.sum()),
            "overruns": self.overruns,
            "slips": self.slips,
            "wall_s": wall_total_s,
            "late_ms": summary_ms(self.late[:k]),
            "compute_ms": summary_ms(self.comp[:k]),
        }


def _receive_summary(rs: Any, wall_total_s: float) -> dict[str, Any]:
    """:attr:`RealtimeResult.receive` from the receiver's statistics."""
    n = rs.received - rs.end_of_stream
    return {
        "datagrams": n,
        "end_of_stream": rs.end_of_stream,
        "lost": rs.lost,
        "loss_pct": rs.loss_pct,
        "duplicate_or_late": rs.duplicate_or_late,
        "foreign": rs.foreign,
        "malformed": rs.malformed,
        "rate_hz": n / wall_total_s if wall_total_s > 0 else math.nan,
        "latency_ms": summary_ms(np.asarray(rs.latencies_ms, float)),
        "latency_note": "receive time (select wake-up) minus the frame's capture time",
    }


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
    fb = _StreamFeedback(sensor or SensorModel.vision(), plant.has_frame, scene)
    loop = ClosedLoop(controller, plant, motion, fb, stroke_mm=cfg.stroke_mm)
    wd = VisionWatchdog(
        6,
        timeout_s=cfg.timeout_s,
        fade_s=cfg.fade_s,
        clock=lambda: clock_ns() * 1e-9,
        name="vision term (floor states)",
    )
    stream = _Stream(receiver, wd, on_event)
    if cfg.wait_first_s > 0:
        stream.wait_first(cfg.wait_first_s)
    rt = _RealtimeRun(loop, fb, stream, cfg, clock_ns, on_progress)
    if on_start is not None:
        on_start()
    ended_by = rt.run(stop)
    wall_total = (clock_ns() - rt.t0) * 1e-9
    sim = loop.result(specimen, wall_s=wall_total)
    k = sim.t_s.size
    res = RealtimeResult(
        sim=sim,
        vision=rt.vision_columns(k),
        wall_s=rt.wall[:k],
        late_ms=rt.late[:k],
        compute_ms=rt.comp[:k],
        events=stream.events,
        receive=_receive_summary(receiver.stats, wall_total),
        timing=rt.timing(k, wall_total),
        ended_by=ended_by,
        stream_targets=list(stream.vin.names_seen or []),
        watchdog={
            "timeout_s": cfg.timeout_s,
            "fade_s": cfg.fade_s,
            "engaged": wd.timeouts,
            "stale_s": wd.stale_s,
            "final_status": wd.status,
        },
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
