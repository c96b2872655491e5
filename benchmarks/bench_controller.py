"""Controller benchmark: MRAC vs loop-shaping vs PID under model mismatch.

Cases: the PEER records RSN1006 UCL090 and RSN4013 (36258021) from a ``shared/motions/``
folder beside the checkout when present (they are not distributed with the repository; a
seeded synthetic record is used instead), two-storey specimen, reference scaled to 40 mm
peak, specimen mass x0.5 / x1.0 / x1.5 with valve gain x1.1 / x1.0 / x0.9, all unknown to the
controllers (designed on the nominal eq. 15), vision-like feedback (white noise 0.02 mm,
1 mm/s, 100 mm/s^2 RMS, 2 ms delay), 1 kHz control. Also times a 60 s run on one core.

Targets: MRAC NRMSE <= 0.5 / 2 / 5 % (displacement / velocity / acceleration),
acceleration NRMSE at least 3x lower than ``pid`` and clearly (we use 2x) lower than
``loopshaping`` on the same run; a 60 s record in < 2 s.

Real time (``stvision control --loopback-scene``, 1 kHz, floors at 240 frames/s over UDP
loopback; 3 s, 10 s in the full run): median tick lateness < 1 ms, median receive latency
< 20 ms, at least half the frames received, and NRMSE like the same case offline with the
same sensor arrangement (table sensors at 1 kHz, floors sampled at 240 Hz with 3.3 ms
delay): displacement within +-50 %, acceleration within 3x.

``python -m benchmarks.bench_controller [--quick]`` prints the table.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

MOTIONS = Path(__file__).resolve().parents[2] / "shared" / "motions"
RECORDS = ("RSN1006_NORTHR_UCL090.AT2", "RSN4013_SANSIMEO_36258021.AT2")
CASES = ((0.5, 1.1), (1.0, 1.0), (1.5, 0.9))
CONTROLLERS = ("mrac", "loopshaping", "pid")
TARGET = (0.5, 2.0, 5.0)


def _fmt3(n: dict) -> str:
    return f"{n['displacement']:.3g}/{n['velocity']:.3g}/{n['acceleration']:.3g}"


def run_cases(quick: bool = False) -> list[dict]:
    """Raw results: one dict per (motion, mass, gain, controller)."""
    from controller import simulate as sim
    from controller.motions import prepare, read_peer, synthetic_record

    recs = [read_peer(MOTIONS / r) for r in RECORDS if (MOTIONS / r).exists()]
    if not recs:
        recs = [synthetic_record(duration_s=60.0, seed=0)]
    cases = CASES[2:] if quick else CASES
    out = []
    for rec in recs:
        motion = prepare(rec, 1e-3, peak_disp_mm=40.0, duration_s=20.0 if quick else None)
        for mf, gf in cases:
            for name in CONTROLLERS:
                row = {"motion": rec.name, "mass_factor": mf, "gain_factor": gf, "controller": name}
                try:
                    res = sim.run_case(name, motion, "two-storey", mf, gf, sim.SensorModel())
                    row["nrmse_pct"] = res.nrmse_pct
                    row["wall_s"] = res.wall_s
                    if name == "mrac":
                        ideal = res.info["ideal_floor_weights_V_per_mm_s2"]
                        w = [float(res.diagnostics[k][-1]) for k in ("w_floor1", "w_floor2")]
                        row["weight_ratio"] = [w[0] / ideal[0], w[1] / ideal[1]]
                        row["gain_hat"] = float(res.diagnostics["gain_hat"][-1])
                except sim.LoopDiverged as exc:
                    row["error"] = str(exc)
                out.append(row)
    return out


def _timing() -> dict:
    from controller import simulate as sim
    from controller.motions import prepare, synthetic_record

    motion = prepare(synthetic_record(duration_s=60.0, seed=1), 1e-3, peak_disp_mm=40.0)
    t0, c0 = time.perf_counter(), time.process_time()
    sim.run_case("mrac", motion, "two-storey", 1.0, 1.0, sim.SensorModel())
    return {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}


def _case_rows(tag: str, res: dict) -> list[dict]:
    """Rows of one (motion, mass, gain) case: ``res`` maps controller -> raw result."""
    m, ls, pid = res["mrac"], res["loopshaping"], res["pid"]
    if "error" in m:
        return [{"metric": f"mrac NRMSE d/v/a % ({tag})", "ours": m["error"], "pass": False}]
    n = m["nrmse_pct"]
    keys = ("displacement", "velocity", "acceleration")
    ok = all(n[k] <= t for k, t in zip(keys, TARGET, strict=True))
    rows = [
        {
            "metric": f"mrac NRMSE d/v/a % ({tag}); anchor loopshaping",
            "ours": _fmt3(n),
            "anchor": _fmt3(ls["nrmse_pct"]) if "nrmse_pct" in ls else "diverged",
            "target": "<= 0.5/2/5",
            "pass": bool(ok),
            "pid": _fmt3(pid["nrmse_pct"]) if "nrmse_pct" in pid else "diverged",
            "weight_ratio": m.get("weight_ratio"),
            "gain_hat": m.get("gain_hat"),
        }
    ]
    a = n["acceleration"]
    for other, name, least in ((pid, "pid", 3.0), (ls, "loopshaping", 2.0)):
        if "nrmse_pct" in other:
            ratio = other["nrmse_pct"]["acceleration"] / a
            rows.append(
                {
                    "metric": f"{name} / mrac acceleration NRMSE ({tag})",
                    "ours": ratio,
                    "anchor": other["nrmse_pct"]["acceleration"],
                    "target": f">= {least:g}",
                    "pass": bool(ratio >= least),
                }
            )
    wr = m.get("weight_ratio")
    if wr:
        worst = max(abs(w - 1) for w in wr)
        rows.append(
            {
                "metric": f"adapted floor weights / ideal at end ({tag})",
                "ours": f"{wr[0]:.3f}/{wr[1]:.3f}",
                "target": "within 20 %",
                "pass": bool(worst <= 0.2),
            }
        )
    return rows


class SplitSensors:
    """Offline feedback: the table from 1 kHz sensors, the floors from another sensor model."""

    def __init__(self, floors) -> None:
        from controller import simulate as sim

        self.table = sim.IdealSensorFeedback(sim.SensorModel())
        self.floors = sim.IdealSensorFeedback(floors)

    def reset(self, dt_s: float) -> None:
        self.table.reset(dt_s)
        self.floors.reset(dt_s)

    def observe(self, t_s: float, truth) -> None:
        self.table.observe(t_s, truth)
        self.floors.observe(t_s, truth)

    def latest(self, t_s: float):
        from stvision.records import Feedback

        a, b = self.table.latest(t_s), self.floors.latest(t_s)
        states = {**a.states, "floor1": b.states["floor1"], "floor2": b.states["floor2"]}
        return Feedback(a.seq, a.frame, a.t_s, states)


def _realtime(duration_s: float, fps: float = 240.0):
    """The MRAC in real time with the loopback scene; returns (result, offline NRMSE)."""
    from controller import api
    from controller import simulate as sim
    from controller.motions import prepare, synthetic_record
    from controller.plant import make_plant
    from loop.realtime import PlantScenePublisher, RealtimeConfig, run_realtime
    from stvision.feedback_client import FeedbackReceiver

    dt = 1e-3
    motion = prepare(synthetic_record(seed=0), dt, peak_disp_mm=20.0, duration_s=duration_s - 1.0)
    plant = make_plant("two-storey", dt)
    with FeedbackReceiver("udp://127.0.0.1:0") as rx:
        host, port = rx.address
        url = f"udp://{host}:{port}"
        with PlantScenePublisher(url, fps=fps, sensor=sim.SensorModel()) as scene:
            res = run_realtime(
                api.create("mrac"),
                plant,
                motion,
                rx,
                sensor=sim.SensorModel(),
                specimen="two-storey",
                config=RealtimeConfig(stroke_mm=plant.hydraulic.stroke_mm),
                scene=scene,
            )
    floors = sim.SensorModel(rate_hz=fps, delay_s=0.0033)
    offline = sim.run_case("mrac", motion, feedback=SplitSensors(floors)).nrmse_pct
    return res, offline


def _realtime_rows(quick: bool) -> list[dict]:
    duration = 3.0 if quick else 10.0
    res, offline = _realtime(duration)
    tm, rv, n = res.timing, res.receive, res.nrmse_pct
    case = f"{duration:g} s, mrac, loopback scene 240 fps"
    r_d = n["displacement"] / offline["displacement"]
    r_a = n["acceleration"] / offline["acceleration"]
    return [
        {
            "metric": f"real time: median / p99 tick lateness, ms ({case})",
            "ours": round(tm["late_ms"]["median"], 3),
            "anchor": round(tm["late_ms"]["p99"], 3),
            "target": "median < 1",
            "pass": tm["late_ms"]["median"] < 1.0,
            "overruns": tm["overruns"],
            "slips": tm["slips"],
        },
        {
            "metric": "real time: median receive latency, ms (p99 in anchor)",
            "ours": round(rv["latency_ms"]["median"], 3),
            "anchor": round(rv["latency_ms"]["p99"], 3),
            "target": "< 20",
            "pass": 0 < rv["latency_ms"]["median"] < 20,
        },
        {
            "metric": "real time: datagrams received per s",
            "ours": round(rv["rate_hz"], 1),
            "anchor": 240.0,
            "target": ">= 120",
            "pass": rv["rate_hz"] >= 120.0,
        },
        {
            "metric": "real time / offline NRMSE, displacement (offline % in anchor)",
            "ours": round(r_d, 3),
            "anchor": round(offline["displacement"], 4),
            "target": "0.5 .. 1.5",
            "pass": 0.5 <= r_d <= 1.5,
        },
        {
            "metric": "real time / offline NRMSE, acceleration (offline % in anchor)",
            "ours": round(r_a, 3),
            "anchor": round(offline["acceleration"], 4),
            "target": "0.33 .. 3",
            "pass": 0.33 <= r_a <= 3.0,
        },
    ]


def run(quick: bool = False) -> list[dict]:
    """Benchmark rows (``benchmark, metric, ours, anchor, target, pass`` + details)."""
    raw = run_cases(quick)
    rows: list[dict] = []
    by = {}
    for r in raw:
        by.setdefault((r["motion"], r["mass_factor"], r["gain_factor"]), {})[r["controller"]] = r
    for (mo, mf, gf), res in by.items():
        rows += _case_rows(f"{mo.split('_')[0]} m x{mf:g} g x{gf:g}", res)
    tm = _timing()
    rows.append(
        {
            "metric": "60 s record at 1 kHz, mrac, two-storey: wall s (cpu s in anchor)",
            "ours": tm["wall_s"],
            "anchor": tm["cpu_s"],
            "target": "< 2",
            "pass": tm["wall_s"] < 2.0,
        }
    )
    rows += _realtime_rows(quick)
    for r in rows:
        r.setdefault("benchmark", "controller")
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    quick = "--quick" in argv
    raw = run_cases(quick)
    print(
        f"{'motion':<28} {'mass':>5} {'gain':>5} {'ctrl':<12} {'d %':>7} {'v %':>7} "
        f"{'a %':>7} {'wall s':>7}  w1/w1*  w2/w2*  gain^"
    )
    for r in raw:
        head = f"{r['motion']:<28} {r['mass_factor']:5.2f} {r['gain_factor']:5.2f} "
        if "error" in r:
            print(head + f"{r['controller']:<12} DIVERGED: {r['error']}")
            continue
        n = r["nrmse_pct"]
        extra = ""
        if "weight_ratio" in r:
            extra = (
                f"  {r['weight_ratio'][0]:6.3f}  {r['weight_ratio'][1]:6.3f}  {r['gain_hat']:.3f}"
            )
        print(
            head + f"{r['controller']:<12} {n['displacement']:7.3f} {n['velocity']:7.3f} "
            f"{n['acceleration']:7.3f} {r['wall_s']:7.2f}" + extra
        )
    tm = _timing()
    print(f"60 s record, mrac: {tm['wall_s']:.2f} s wall, {tm['cpu_s']:.2f} s cpu")
    return 0


if __name__ == "__main__":
    sys.exit(main())
