"""Real-time control from the UDP feedback stream (loopback only, bounded runs).

The assertions are about behaviour (counts, ordering, exact values, invariants of the
schedule and of the watchdog), not about speed: they hold on a loaded machine too. Pacing
and latency figures are measured by ``benchmarks/bench_live.py`` and ``bench_controller.py``.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time

import numpy as np
import pytest

from controller import api
from controller import simulate as sim
from controller.motions import prepare, synthetic_record
from controller.plant import PlantOutputs, make_plant
from controller.results import TIMESERIES_LEADING, read_timeseries
from loop.realtime import PlantScenePublisher, RealtimeConfig, run_realtime
from stvision.cli import main
from stvision.feedback_client import FeedbackReceiver
from stvision.protocol import Encoder, name_hash
from stvision.records import Feedback, State

DT = 1e-3
FPS = 240.0
NAMES = ("ground", "table", "floor1", "floor2")


def _motion(duration_s: float = 0.5, peak_mm: float = 20.0):
    """A 1.5 s reference (0.5 s of record + padding) at 1 kHz."""
    return prepare(
        synthetic_record(seed=0), DT, peak_disp_mm=peak_mm, duration_s=duration_s, stroke_mm=75.0
    )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Publisher(threading.Thread):
    """Fake `stvision live`: valid datagrams at 240 Hz, optional pause and garbage."""

    def __init__(
        self,
        addr: tuple[str, int],
        accel,
        *,
        names: tuple[str, ...] = NAMES,
        n_frames: int | None = None,
        pause: tuple[float, float] | None = None,
        garbage_every: int = 0,
    ) -> None:
        super().__init__(daemon=True)
        self.addr = addr
        self.accel = accel  # t_s -> (a1, a2)
        self.names = names
        self.n_frames = n_frames
        self.pause = pause  # (start, length) in s after the first frame
        self.garbage_every = garbage_every
        self.enc = Encoder(names, reference="ground")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.stop_ev = threading.Event()
        self.sent_values: list[tuple[float, float]] = []
        # monotonic time just before each valid datagram's send: a lower bound of its arrival
        # (a stamp taken after sendto can be late by a descheduling on a loaded machine)
        self.sent_ns: list[int] = []
        self.pause_ns: tuple[int, int] | None = None
        self.n_valid = self.n_foreign = self.n_malformed = 0

    def _garbage(self, good: bytes, j: int) -> bytes:
        kind = j % 4
        if kind == 0:
            self.n_foreign += 1
            return b"not a feedback datagram at all"
        self.n_malformed += 1
        if kind == 1:
            return good[:50]  # truncated header
        if kind == 2:
            bad = bytearray(good)
            bad[100] ^= 0xFF  # payload corrupted: CRC mismatch
            return bytes(bad)
        bad = bytearray(good)
        struct.pack_into("<H", bad, 4, 99)  # unknown version
        return bytes(bad)

    def run(self) -> None:
        t0 = time.monotonic()
        k = 0
        while not self.stop_ev.is_set():
            if self.n_frames is not None and k >= self.n_frames:
                return
            t_due = t0 + k / FPS
            if self.pause is not None and t_due >= t0 + self.pause[0]:
                p0 = time.monotonic_ns()
                self.stop_ev.wait(self.pause[1])
                self.pause_ns = (p0, time.monotonic_ns())
                t0 += self.pause[1]
                self.pause = None
                continue
            wait = t_due - time.monotonic()
            if wait > 0 and self.stop_ev.wait(wait):
                return
            t_s = k / FPS
            a1, a2 = self.accel(t_s)
            states = {
                n: State(k, t_s, n, 0.1 * i, 0.0, 1.0 * i, 0.0, 0.0, 0.0)
                for i, n in enumerate(self.names)
            }
            if "floor1" in states:
                states["floor1"] = State(k, t_s, "floor1", 1.0, 0.0, 10.0, 0.0, a1, 0.0)
            if "floor2" in states:
                states["floor2"] = State(k, t_s, "floor2", 2.0, 0.0, 20.0, 0.0, a2, 0.0)
            good = self.enc.encode(Feedback(k, k, t_s, states, time.monotonic_ns()))
            self.sent_ns.append(time.monotonic_ns())
            self.sock.sendto(good, self.addr)
            self.sent_values.append((a1, a2))
            self.n_valid += 1
            if self.garbage_every and k % self.garbage_every == 0:
                self.sock.sendto(self._garbage(good, k // self.garbage_every), self.addr)
            k += 1

    def close(self) -> None:
        self.stop_ev.set()
        if self.is_alive():
            self.join(timeout=2.0)
        self.sock.close()


def _sine(t: float) -> tuple[float, float]:
    return 300.0 * math.sin(2 * math.pi * 2 * t), 500.0 * math.sin(2 * math.pi * 2 * t)


def _run(publisher_kw: dict, config: RealtimeConfig, motion=None, controller: str = "mrac"):
    motion = motion if motion is not None else _motion()
    plant = make_plant("two-storey", DT)
    ctrl = api.create(controller)
    with FeedbackReceiver("udp://127.0.0.1:0") as rx:
        pub = Publisher(rx.address, **publisher_kw)
        try:
            res = run_realtime(
                ctrl, plant, motion, rx, specimen="two-storey", config=config, on_start=pub.start
            )
        finally:
            pub.close()
    return res, pub, motion


def _assert_stable(res, motion) -> None:
    assert res.ended_by == "motion end"
    n_ticks = motion.d_mm.size
    assert res.timing["ticks"] == n_ticks
    # the schedule: no tick starts before it is due, ticks in order, all timed
    assert res.wall_s.size == n_ticks and np.all(np.diff(res.wall_s) >= 0)
    assert np.all(res.wall_s >= np.arange(n_ticks) * DT - 1e-9)
    assert np.all(res.late_ms >= 0) and np.all(np.isfinite(res.late_ms))
    assert np.all(res.compute_ms > 0) and np.all(np.isfinite(res.compute_ms))
    n = res.nrmse_pct
    assert all(math.isfinite(v) for v in n.values())
    assert n["displacement"] < 10.0  # offline: about 1 %
    assert np.max(np.abs(res.sim.out["d_mm"])) < 1.5 * np.max(np.abs(motion.d_mm))


def _live_terms_were_sent(res, pub) -> None:
    """Whenever the term was fully live, it was exactly a value some datagram carried."""
    live = res.vision["watchdog_state"] == 1
    assert live.any()
    sent = np.array(pub.sent_values)
    for col, j in (("term_a1_mm_s2", 0), ("term_a2_mm_s2", 1)):
        v = res.vision[col][live]
        d = np.min(np.abs(v[:, None] - sent[None, :, j]), axis=1)
        assert np.all(d < 1e-9), col


@pytest.mark.slow
def test_stable_run_from_a_240hz_stream() -> None:
    res, pub, motion = _run({"accel": _sine}, RealtimeConfig(timeout_s=0.06, fade_s=0.1))
    _assert_stable(res, motion)
    rcv = res.receive
    assert 0 < rcv["datagrams"] <= pub.n_valid
    assert rcv["lost"] == 0 and rcv["foreign"] == 0 and rcv["malformed"] == 0
    lat = rcv["latency_ms"]
    assert lat["n"] == rcv["datagrams"] and 0 < lat["median"] <= lat["p99"] <= lat["max"]
    assert res.stream_targets == list(NAMES)
    _live_terms_were_sent(res, pub)  # floor1/floor2 matched by name, not swapped
    tm = res.timing
    assert tm["ticks"] == motion.d_mm.size and tm["rate_hz"] == pytest.approx(1 / DT)
    assert 0 <= tm["late_ms"]["median"] <= tm["late_ms"]["max"]
    assert tm["wall_s"] >= res.wall_s[-1] >= (motion.d_mm.size - 1) * DT


@pytest.mark.slow
def test_pause_engages_watchdog_fades_without_jump_and_recovers() -> None:
    a1, a2 = 400.0, -600.0
    timeout, fade = 0.06, 0.1

    def accel(t: float) -> tuple[float, float]:
        return a1 + 50.0 * math.sin(2 * math.pi * t), a2

    cfg = RealtimeConfig(timeout_s=timeout, fade_s=fade)
    res, pub, motion = _run({"accel": accel, "pause": (0.5, 0.3)}, cfg)
    _assert_stable(res, motion)
    assert pub.pause_ns is not None
    p0, p1 = (x * 1e-9 for x in pub.pause_ns)
    t_wall = res.timing["t0_monotonic_ns"] * 1e-9 + res.wall_s  # the watchdog's clock
    state = res.vision["watchdog_state"]
    last_sent = max(t for t in pub.sent_ns if t <= pub.pause_ns[0]) * 1e-9
    # the pause's hold (the first after the last datagram): hold, faded, recovering, live
    k_pause = np.flatnonzero((state == 3) & (t_wall > last_sent))[0]
    kinds = [e.kind for e in res.events]
    i = next(
        j
        for j, e in enumerate(res.events)
        if e.kind == "hold" and e.t_s == pytest.approx(k_pause * DT, abs=1e-9)
    )
    assert kinds[i : i + 4] == ["hold", "faded", "recovering", "live"]
    assert res.watchdog["engaged"] >= 1
    assert "live again" in res.events[i + 3].message
    # never before the timeout after the last datagram, and while the stream is paused
    assert t_wall[k_pause] >= last_sent + timeout - 1e-6
    assert t_wall[k_pause] < p1
    # faded to exactly 0, not before timeout + fade, live again at the end
    faded = np.flatnonzero(state == 4)
    assert faded.size > 0
    assert np.all(res.vision["term_a1_mm_s2"][faded] == 0.0)
    assert np.all(res.vision["term_a2_mm_s2"][faded] == 0.0)
    after = faded[faded > k_pause]
    assert after.size > 0 and t_wall[after[0]] >= last_sent + timeout + fade - 1e-6
    k_live = round(res.events[i + 3].t_s / DT)
    assert state[k_live] == 1 and res.vision["term_a2_mm_s2"][k_live] == a2
    # never a jump: per tick, at most the fade rate x elapsed time plus the change of the
    # newest received value itself
    dt_wall = np.diff(res.wall_s)
    for i_floor, amp in ((1, 450.0), (2, 600.0)):
        dv = np.abs(np.diff(res.vision[f"term_a{i_floor}_mm_s2"]))
        own = np.nan_to_num(np.abs(np.diff(res.vision[f"rx_a{i_floor}_mm_s2"])))
        bound = 1.05 * amp / fade * dt_wall + own + 1e-9
        assert np.all(dv <= bound), (i_floor, float(np.max(dv - bound)))


@pytest.mark.slow
def test_malformed_and_foreign_datagrams_are_ignored_and_counted() -> None:
    res, pub, motion = _run(
        {"accel": _sine, "n_frames": 192, "garbage_every": 6},
        RealtimeConfig(timeout_s=0.06, fade_s=0.1),
    )
    _assert_stable(res, motion)
    rcv = res.receive
    assert pub.n_foreign > 5 and pub.n_malformed > 15
    assert rcv["foreign"] == pub.n_foreign
    assert rcv["malformed"] == pub.n_malformed
    assert rcv["datagrams"] == pub.n_valid == 192 and rcv["lost"] == 0
    _live_terms_were_sent(res, pub)  # garbage never reached the controller
    # the publisher stopped after 0.8 s: the watchdog faded the term out (and said so)
    assert [e.kind for e in res.events][-2:] == ["hold", "faded"]
    assert res.vision["term_a1_mm_s2"][-1] == 0.0


@pytest.mark.slow
def test_stream_without_floor_targets_is_reported() -> None:
    res, _, motion = _run(
        {"accel": _sine, "names": ("ground", "tableX")},
        RealtimeConfig(),
        controller="loopshaping",
    )
    assert res.ended_by == "motion end"
    ev = [e for e in res.events if e.kind == "stream-missing-targets"]
    assert len(ev) == 1 and "floor1" in ev[0].message and "floor2" in ev[0].message
    assert res.stream_targets == ["ground", "target1"]
    assert np.all(res.vision["term_a1_mm_s2"] == 0.0)
    assert res.receive["datagrams"] > 0


def test_loopback_scene_publishes_the_plant_outputs() -> None:
    """The loopback scene sends the plant's own outputs (here noise-free, without delay)."""
    y = PlantOutputs(1.0, 2.0, 3.0, (4.0, 5.0, 6.0, 7.0, 8.0, 9.0))
    with FeedbackReceiver("udp://127.0.0.1:0") as rx:
        host, port = rx.address
        pub = PlantScenePublisher(
            f"udp://{host}:{port}", fps=FPS, sensor=sim.SensorModel.perfect(), delay_s=0.0
        )
        with pub:
            pub.observe(123_456_789, y)
            got = rx.recv(timeout_s=30.0)
    assert got is not None
    dg, _ = got
    assert dg.t_capture_ns == 123_456_789 and not dg.end_of_stream
    recs = {r.name_hash: r for r in dg.targets}
    for i, name in enumerate(("table", "floor1", "floor2")):
        r = recs[name_hash(name)]
        assert r.valid and (r.x_mm, r.vx_mm_s, r.ax_mm_s2) == y.kinematics()[3 * i : 3 * i + 3]


@pytest.mark.slow
def test_cli_loopback_scene_runs_and_writes_contract(tmp_path, capsys) -> None:
    out = tmp_path / "rt"
    argv = ["control", "--listen", f"udp://127.0.0.1:{_free_port()}", "--loopback-scene"]
    rc = main([*argv, "--duration-s", "1.5", "--peak-disp-mm", "20", "-o", str(out)])
    assert rc == 0
    err = capsys.readouterr().err
    assert "NRMSE" in err and "loopback scene" in err
    m = json.loads((out / "metrics.json").read_text())
    assert {"controller", "specimen", "motion", "nrmse_pct", "peak"} <= set(m)
    assert set(m["nrmse_pct"]) == {"displacement", "velocity", "acceleration"}
    assert all(math.isfinite(v) for v in m["nrmse_pct"].values())
    assert m["controller"] == "mrac" and m["specimen"] == "two-storey"
    assert m["realtime"]["ended_by"] == "motion end" and m["realtime"]["ticks"] == 1500
    assert m["vision_source"] == "loopback-scene"
    assert m["stream_targets"] == ["table", "floor1", "floor2"]
    assert m["receive"]["datagrams"] > 0 and m["receive"]["malformed"] == 0
    assert (out / "plot.png").stat().st_size > 0
    ts = read_timeseries(out / "timeseries.csv")
    assert list(ts)[:4] == list(TIMESERIES_LEADING)
    for col in ("d_mm", "a1_mm_s2", "d_cmd_mm", "u_V", "term_a1_mm_s2", "tick_late_ms"):
        assert ts[col].size == 1500 and np.all(np.isfinite(ts[col])), col
    # stable: the table follows the reference (how closely depends on the machine's timing;
    # benchmarks/bench_controller.py compares it with the offline loop)
    assert np.max(np.abs(ts["d_mm"])) < 1.5 * np.max(np.abs(ts["ref_d_mm"]))


@pytest.mark.parametrize(
    "extra, needle",
    [
        ([], "--listen"),
        (["--listen", "tcp://127.0.0.1:9870"], "udp"),
        (["--listen", "udp://127.0.0.1"], "port"),
        (["--listen", "udp://127.0.0.1:0", "--controller", "nope"], "nope"),
        (["--listen", "udp://127.0.0.1:0", "--rate-hz", "50"], "--rate-hz"),
        (["--listen", "udp://127.0.0.1:0", "--duration-s", "0.2"], "--duration-s"),
        (["--listen", "udp://127.0.0.1:0", "--timeout-ms", "0"], "--timeout-ms"),
        (["--listen", "udp://127.0.0.1:0", "--motion", "/nonexistent/x.AT2"], "x.AT2"),
    ],
)
def test_bad_usage_is_one_line_exit_2(extra, needle, capsys) -> None:
    try:
        rc = main(["control", *extra])
    except SystemExit as exc:  # argparse usage errors exit from the parser
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert needle in err


def test_address_in_use_is_one_line_exit_2(capsys) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert main(["control", "--listen", f"udp://127.0.0.1:{port}", "--duration-s", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot listen" in err


@pytest.mark.slow
def test_diverging_loop_is_stopped_in_real_time_long_before_the_stroke() -> None:
    """The PID at 2.9x its gain (its 12 Hz mode grows until the valve saturates, inside the
    stroke): the real-time loop's watchdog stops it as diverged, the table within a few mm."""
    from controller.divergence import DivergenceLimits
    from controller.pid import PID, PIDGains

    motion = prepare(synthetic_record(duration_s=6.0, seed=2), DT, peak_disp_mm=20.0)
    wild = PID(PIDGains(kp_V_mm=0.13 * 2.9, ki_V_mm_s=0.13 * 2 * math.pi))
    plant = make_plant("bare", DT)
    with FeedbackReceiver("udp://127.0.0.1:0") as rx:
        res = run_realtime(
            wild,
            plant,
            motion,
            rx,
            sensor=sim.SensorModel.perfect(),
            specimen="bare",
            config=RealtimeConfig(divergence=DivergenceLimits()),
        )
    assert res.ended_by.startswith("diverged")
    assert any(w in res.ended_by for w in ("oscillation", "saturated", "record's peak"))
    n = res.sim.t_s.size
    assert n < 0.6 * motion.d_mm.size  # stopped early
    assert np.max(np.abs(res.sim.out["d_mm"])) < 0.2 * 75.0
