"""Real-time control from the UDP feedback stream (loopback only, bounded runs)."""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from controller import api
from controller import simulate as sim
from controller.motions import prepare, synthetic_record
from controller.plant import make_plant
from loop.realtime import RealtimeConfig, run_realtime
from stvision.cli import main
from stvision.feedback_client import FeedbackReceiver
from stvision.protocol import Encoder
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
    assert res.timing["ticks"] == motion.d_mm.size
    n = res.nrmse_pct
    assert all(math.isfinite(v) for v in n.values())
    assert n["displacement"] < 10.0  # offline: about 1 %
    assert np.max(np.abs(res.sim.out["d_mm"])) < 1.5 * np.max(np.abs(motion.d_mm))


def _live_terms_were_sent(res, pub) -> None:
    """Whenever the term was fully live, it was exactly a value some datagram carried."""
    live = res.vision["watchdog_state"] == 1
    assert live.sum() > 0.5 * live.size
    sent = np.array(pub.sent_values)
    for col, j in (("term_a1_mm_s2", 0), ("term_a2_mm_s2", 1)):
        v = res.vision[col][live]
        d = np.min(np.abs(v[:, None] - sent[None, :, j]), axis=1)
        assert np.all(d < 1e-9), col


def test_stable_run_from_a_240hz_stream() -> None:
    res, pub, motion = _run({"accel": _sine}, RealtimeConfig(timeout_s=0.06, fade_s=0.1))
    _assert_stable(res, motion)
    rcv = res.receive
    expected = motion.d_mm.size * DT * FPS
    assert 0.5 * expected <= rcv["datagrams"] <= 1.1 * expected
    assert rcv["lost"] == 0 and rcv["foreign"] == 0 and rcv["malformed"] == 0
    assert 0 < rcv["latency_ms"]["median"] < 20
    assert res.stream_targets == list(NAMES)
    _live_terms_were_sent(res, pub)  # floor1/floor2 matched by name, not swapped
    assert res.timing["late_ms"]["median"] < 1.0  # paced at 1 kHz
    assert res.wall_s[-1] == pytest.approx(motion.d_mm.size * DT, abs=0.1)


def test_pause_engages_watchdog_fades_without_jump_and_recovers() -> None:
    a1, a2 = 400.0, -600.0
    fade = 0.1

    def accel(t: float) -> tuple[float, float]:
        return a1 + 50.0 * math.sin(2 * math.pi * t), a2

    cfg = RealtimeConfig(timeout_s=0.025, fade_s=fade)
    res, pub, motion = _run({"accel": accel, "pause": (0.6, 0.2)}, cfg)
    _assert_stable(res, motion)
    assert pub.pause_ns is not None
    kinds = [e.kind for e in res.events]
    i = kinds.index("hold")
    assert kinds[i : i + 4] == ["hold", "faded", "recovering", "live"]
    assert res.watchdog["engaged"] >= 1
    assert "live again" in res.events[i + 3].message
    # the hold started within timeout (+ one frame and a tick) of the publisher's pause
    t_wall = res.timing["t0_monotonic_ns"] * 1e-9 + res.wall_s
    state = res.vision["watchdog_state"]
    p0, p1 = (x * 1e-9 for x in pub.pause_ns)
    k_hold = np.flatnonzero(state == 3)[0]
    assert p0 + 0.025 - 0.002 <= t_wall[k_hold] <= p0 + 0.025 + 1 / FPS + 0.01
    # faded to exactly 0 during the pause, live again after it
    faded = state == 4
    assert faded.sum() > 20
    assert np.all(res.vision["term_a1_mm_s2"][faded] == 0.0)
    assert np.all(res.vision["term_a2_mm_s2"][faded] == 0.0)
    assert t_wall[np.flatnonzero(faded)[-1]] <= p1 + 0.01
    assert state[-1] == 1
    assert res.vision["term_a2_mm_s2"][-1] == a2
    # never a jump: per tick, at most the fade rate x elapsed time (+ the signal's own step)
    for col, amp, live_step in (("term_a1_mm_s2", 450.0, 1.5), ("term_a2_mm_s2", 600.0, 1e-9)):
        v = res.vision[col]
        dv = np.abs(np.diff(v))
        dt_wall = np.diff(res.wall_s)
        bound = 1.05 * amp / fade * dt_wall + live_step
        assert np.all(dv <= bound), (col, float(np.max(dv - bound)))
        assert dv.max() < 0.1 * amp  # a jump to 0 would be the whole amplitude


def test_malformed_and_foreign_datagrams_are_ignored_and_counted() -> None:
    res, pub, motion = _run(
        {"accel": _sine, "n_frames": 240, "garbage_every": 6},
        RealtimeConfig(timeout_s=0.06, fade_s=0.1),
    )
    _assert_stable(res, motion)
    rcv = res.receive
    assert pub.n_foreign > 5 and pub.n_malformed > 15
    assert rcv["foreign"] == pub.n_foreign
    assert rcv["malformed"] == pub.n_malformed
    assert rcv["datagrams"] == pub.n_valid == 240 and rcv["lost"] == 0
    _live_terms_were_sent(res, pub)  # garbage never reached the controller
    # the publisher stopped after 1 s: the watchdog faded the term out (and said so)
    assert [e.kind for e in res.events][-2:] == ["hold", "faded"]
    assert res.vision["term_a1_mm_s2"][-1] == 0.0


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
    assert res.receive["datagrams"] > 100


def test_cli_loopback_scene_matches_offline_and_writes_contract(tmp_path, capsys) -> None:
    out = tmp_path / "rt"
    argv = ["control", "--listen", f"udp://127.0.0.1:{_free_port()}", "--loopback-scene"]
    rc = main([*argv, "--duration", "1.5", "--peak-disp-mm", "20", "-o", str(out)])
    assert rc == 0
    err = capsys.readouterr().err
    assert "NRMSE" in err and "loopback scene" in err
    m = json.loads((out / "metrics.json").read_text())
    assert {"controller", "specimen", "motion", "nrmse_pct", "peak"} <= set(m)
    assert set(m["nrmse_pct"]) == {"displacement", "velocity", "acceleration"}
    assert m["controller"] == "mrac" and m["specimen"] == "two-storey"
    assert m["receive"]["datagrams"] > 0.5 * 1.5 * FPS and m["receive"]["malformed"] == 0
    assert (out / "plot.png").stat().st_size > 0
    header = (out / "timeseries.csv").read_text().split("\n", 1)[0].split(",")
    for col in ("time_s", "ref_d_mm", "d_mm", "a1_mm_s2", "d_cmd_mm", "u_V", "term_a1_mm_s2"):
        assert col in header
    # the same case offline, with the same sensor arrangement: table sensors at 1 kHz, floors
    # sampled at 240 Hz with the loopback's delay (2 ms processing + transport + tick wait)
    motion = prepare(
        synthetic_record(seed=0), DT, peak_disp_mm=20.0, duration_s=0.5, stroke_mm=75.0
    )
    motion = replace(
        motion, d_mm=motion.d_mm[:1500], v_mm_s=motion.v_mm_s[:1500], a_mm_s2=motion.a_mm_s2[:1500]
    )
    floors = sim.SensorModel(rate_hz=FPS, delay_s=0.0033)
    ref = sim.run_case("mrac", motion, feedback=_SplitSensors(floors)).nrmse_pct
    got = m["nrmse_pct"]
    assert got["displacement"] == pytest.approx(ref["displacement"], rel=0.5)
    assert 0.3 * ref["acceleration"] < got["acceleration"] < 3.0 * ref["acceleration"]


class _SplitSensors:
    """Offline feedback: the table from 1 kHz sensors, the floors from another sensor model."""

    def __init__(self, floors: sim.SensorModel) -> None:
        self.table = sim.IdealSensorFeedback(sim.SensorModel())
        self.floors = sim.IdealSensorFeedback(floors)

    def reset(self, dt_s: float) -> None:
        self.table.reset(dt_s)
        self.floors.reset(dt_s)

    def observe(self, t_s: float, truth) -> None:
        self.table.observe(t_s, truth)
        self.floors.observe(t_s, truth)

    def latest(self, t_s: float) -> Feedback:
        a, b = self.table.latest(t_s), self.floors.latest(t_s)
        states = {**a.states, "floor1": b.states["floor1"], "floor2": b.states["floor2"]}
        return Feedback(a.seq, a.frame, a.t_s, states)


@pytest.mark.parametrize(
    "extra, needle",
    [
        ([], "--listen"),
        (["--listen", "tcp://127.0.0.1:9870"], "udp"),
        (["--listen", "udp://127.0.0.1"], "port"),
        (["--listen", "udp://127.0.0.1:0", "--controller", "nope"], "nope"),
        (["--listen", "udp://127.0.0.1:0", "--rate-hz", "50"], "--rate-hz"),
        (["--listen", "udp://127.0.0.1:0", "--duration", "0.2"], "--duration"),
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
        assert main(["control", "--listen", f"udp://127.0.0.1:{port}", "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot listen" in err
