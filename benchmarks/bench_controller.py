"""Controller benchmark: the MRAC and its baselines across a family of specimens.

Cases: the PEER records RSN1006 UCL090 and RSN4013 (36258021) from a ``shared/motions/``
folder beside the checkout when present (they are not distributed with the repository; a
seeded synthetic record is used instead), reference scaled to 40 mm peak; specimens: the
seeded family :func:`controller.specimen.specimen_family` (10 frames, seed 17: one to five
storeys, first modes 1.5-16 Hz, first-mode damping 0.3-10 %, listed in the output) and the
built-in ``two-storey``; mismatch unknown to the controllers (designed on the nominal eq. 15):
specimen mass x0.5 with valve gain x1.2, and mass x2 with gain x0.8; default sensor model
(white noise 0.02 mm, 1 mm/s, 100 mm/s^2 RMS, 2 ms delay), 1 kHz control. Controllers side
by side: ``mrac``, ``mrac-fixed`` (adaptation off), ``loopshaping-ff`` (the same preview
feedforward and 50 Hz filter as the MRAC), ``loopshaping``, ``pid``. Per case, the stability
margins of the MRAC's loop at the valve input (:func:`controller.margins.measure_margins`,
weights frozen at the end of the run, noise-free sensors with the 2 ms delay) and the
divergence watchdog's largest error envelope. Also times a 60 s run on one core.

Targets: MRAC NRMSE <= 0.5 / 2 / 5 % (displacement / velocity / acceleration) on every case,
never diverged; ``loopshaping-ff`` acceleration NRMSE >= 1.5x the MRAC's (median over the
cases); a 60 s record in < 2 s wall.

``--quick``: the first 20 s of each record, the mass x2 / gain x0.8 case only, the first
eight specimens; margins from a 10 s pulse response.

Real time (``stvision control --loopback-scene``, 1 kHz, floors at 240 frames/s over UDP
loopback; 3 s, 10 s in the full run): median tick lateness < 1 ms, median receive latency
< 20 ms, at least half the frames received, and NRMSE like the same case offline with the
same sensor arrangement (table sensors at 1 kHz, floors sampled at 240 Hz with 3.3 ms
delay): displacement within +-50 %, acceleration within 3x.

``python -m benchmarks.bench_controller [--quick]`` prints the table.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

MOTIONS = Path(__file__).resolve().parents[2] / "shared" / "motions"
RECORDS = ("RSN1006_NORTHR_UCL090.AT2", "RSN4013_SANSIMEO_36258021.AT2")
CASES = ((0.5, 1.2), (2.0, 0.8))
CONTROLLERS = ("mrac", "mrac-fixed", "loopshaping-ff", "loopshaping", "pid")
TARGET = (0.5, 2.0, 5.0)
KEYS = ("displacement", "velocity", "acceleration")


def _fmt3(n: dict) -> str:
    return f"{n['displacement']:.3g}/{n['velocity']:.3g}/{n['acceleration']:.3g}"


def specimens(quick: bool = False) -> list:
    """The benchmark's specimens: the seeded family (8 of them with ``quick``) and the
    built-in two-storey frame."""
    from controller.specimen import specimen_family, two_storey

    fam = specimen_family(10, seed=17)
    return (fam[:8] if quick else fam) + [two_storey()]


def _margins(ctrl, frame, mf: float, gf: float, quick: bool) -> str:
    from controller import simulate as sim
    from controller.margins import measure_margins
    from controller.plant import make_plant

    plant = make_plant(frame, 1e-3, mass_factor=mf, gain_factor=gf)
    clean = sim.SensorModel(noise_d_mm=0.0, noise_v_mm_s=0.0, noise_a_mm_s2=0.0)
    m, _, _ = measure_margins(
        ctrl.frozen(),
        plant,
        lambda: sim.IdealSensorFeedback(clean, has_frame=True),
        duration_s=10.0 if quick else 30.0,
    )
    return m.text()


def run_cases(quick: bool = False) -> list[dict]:
    """Raw results: one dict per (motion, specimen, mass, gain, controller)."""
    from controller import api
    from controller import simulate as sim
    from controller.motions import prepare, read_peer, synthetic_record

    recs = [read_peer(MOTIONS / r) for r in RECORDS if (MOTIONS / r).exists()]
    if not recs:
        recs = [synthetic_record(duration_s=60.0, seed=0)]
    cases = CASES[1:] if quick else CASES
    out = []
    for rec in recs:
        motion = prepare(rec, 1e-3, peak_disp_mm=40.0, duration_s=20.0 if quick else None)
        for frame in specimens(quick):
            for mf, gf in cases:
                for name in CONTROLLERS:
                    row = {
                        "motion": rec.name,
                        "specimen": frame.name,
                        "mass_factor": mf,
                        "gain_factor": gf,
                        "controller": name,
                    }
                    ctrl = api.create(name)
                    try:
                        res = sim.run_case(ctrl, motion, frame, mf, gf, sim.SensorModel())
                        row["nrmse_pct"] = res.nrmse_pct
                        row["wall_s"] = res.wall_s
                        row["envelope"] = res.info.get("watchdog_max_envelope")
                        if name == "mrac":
                            row["margins"] = _margins(ctrl, frame, mf, gf, quick)
                            f1 = res.diagnostics.get("f1_hat_hz")
                            row["f1_hat_hz"] = float(f1[-1]) if f1 is not None else None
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


def _family_rows(raw: list[dict]) -> list[dict]:
    """Per case the MRAC's row (NRMSE, the baselines beside it, margins); then the summary
    rows: every case within the targets, none diverged, loopshaping-ff / mrac median."""
    by: dict = {}
    for r in raw:
        key = (r["motion"], r["specimen"], r["mass_factor"], r["gain_factor"])
        by.setdefault(key, {})[r["controller"]] = r
    rows, ratios, fails, diverged = [], [], 0, 0
    for (mo, sp, mf, gf), res in by.items():
        tag = f"{mo.split('_')[0]} {sp} m x{mf:g} g x{gf:g}"
        m = res["mrac"]
        if "error" in m:
            diverged += 1
            fails += 1
            rows.append(
                {"metric": f"mrac NRMSE d/v/a % ({tag})", "ours": m["error"], "pass": False}
            )
            continue
        n = m["nrmse_pct"]
        ok = all(n[k] <= t for k, t in zip(KEYS, TARGET, strict=True))
        fails += not ok
        others = {c: _fmt3(res[c]["nrmse_pct"]) if "nrmse_pct" in res[c] else "diverged"
                  for c in CONTROLLERS[1:]}  # fmt: skip
        ff = res["loopshaping-ff"]
        if "nrmse_pct" in ff:
            ratios.append(ff["nrmse_pct"]["acceleration"] / n["acceleration"])
        rows.append(
            {
                "metric": f"mrac NRMSE d/v/a % ({tag}); anchor loopshaping-ff",
                "ours": _fmt3(n),
                "anchor": others["loopshaping-ff"],
                "target": "<= 0.5/2/5",
                "pass": bool(ok),
                **{c: v for c, v in others.items() if c != "loopshaping-ff"},
                "margins": m.get("margins"),
                "f1_hat_hz": m.get("f1_hat_hz"),
                "watchdog_max_envelope": m.get("envelope"),
            }
        )
    n_cases = len(by)
    med = statistics.median(ratios) if ratios else float("nan")
    rows.append(
        {
            "metric": f"mrac cases within 0.5/2/5 % ({n_cases} cases)",
            "ours": n_cases - fails,
            "anchor": n_cases,
            "target": f"{n_cases}",
            "pass": fails == 0,
        }
    )
    rows.append(
        {
            "metric": "mrac diverged cases",
            "ours": diverged,
            "target": "0",
            "pass": diverged == 0,
        }
    )
    rows.append(
        {
            "metric": "loopshaping-ff / mrac acceleration NRMSE, median over the cases",
            "ours": round(med, 3),
            "anchor": f"min {min(ratios):.2f}, max {max(ratios):.2f}" if ratios else "",
            "target": ">= 1.5",
            "pass": bool(med >= 1.5),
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
    rows = _family_rows(run_cases(quick))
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
    for fr in specimens(quick):
        print(fr.describe())
    raw = run_cases(quick)
    print(
        f"{'motion':<8} {'specimen':<26} {'mass':>4} {'gain':>4} {'ctrl':<15} {'d %':>7} "
        f"{'v %':>7} {'a %':>7}  margins"
    )
    for r in raw:
        head = (
            f"{r['motion'].split('_')[0]:<8} {r['specimen']:<26} {r['mass_factor']:4.1f} "
            f"{r['gain_factor']:4.1f} {r['controller']:<15} "
        )
        if "error" in r:
            print(head + f"DIVERGED: {r['error']}")
            continue
        n = r["nrmse_pct"]
        print(
            head
            + f"{n['displacement']:7.3f} {n['velocity']:7.3f} {n['acceleration']:7.3f}"
            + (f"  {r['margins']}" if "margins" in r else "")
        )
    for row in _family_rows(raw)[-3:]:
        print(f"{row['metric']}: {row['ours']} (target {row['target']})")
    tm = _timing()
    print(f"60 s record, mrac: {tm['wall_s']:.2f} s wall, {tm['cpu_s']:.2f} s cpu")
    return 0


if __name__ == "__main__":
    sys.exit(main())
