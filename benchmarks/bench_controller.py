"""Controller benchmark (issue 6): MRAC vs loop-shaping vs PID under model mismatch.

Cases: RSN1006 UCL090 and RSN4013 (36258021) from ``../shared/motions/`` (skipped when
absent; a seeded synthetic record is used instead), two-storey specimen, reference scaled
to 40 mm peak, specimen mass x0.5 / x1.0 / x1.5 and valve gain x0.9 / x1.1 unknown to the
controllers, vision-like sensor noise and 2 ms delay, 1 kHz control. Also times a 60 s run.

``python -m benchmarks.bench_controller [--quick]`` prints the table.
"""

from __future__ import annotations

import sys
from pathlib import Path

MOTIONS = Path(__file__).resolve().parents[2] / "shared" / "motions"
RECORDS = ("RSN1006_NORTHR_UCL090.AT2", "RSN4013_SANSIMEO_36258021.AT2")
CASES = ((0.5, 1.1), (1.0, 1.0), (1.5, 0.9))


def run(quick: bool = False) -> list[dict]:
    """Run the benchmark; one row per (motion, mass, gain, controller)."""
    from controller import simulate as sim
    from controller.motions import prepare, read_peer, synthetic_record

    recs = [read_peer(MOTIONS / r) for r in RECORDS if (MOTIONS / r).exists()]
    if not recs:
        recs = [synthetic_record(duration_s=60.0, seed=0)]
    cases = CASES[1:2] if quick else CASES
    rows = []
    for rec in recs:
        motion = prepare(rec, 1e-3, peak_disp_mm=40.0, duration_s=15.0 if quick else None)
        for mf, gf in cases:
            for name in ("mrac", "loopshaping", "pid"):
                row = {
                    "bench": "controller",
                    "motion": rec.name,
                    "mass_factor": mf,
                    "gain_factor": gf,
                    "controller": name,
                }
                try:
                    res = sim.run_case(name, motion, "two-storey", mf, gf, sim.SensorModel())
                    row.update({f"nrmse_{k}_pct": v for k, v in res.nrmse_pct.items()})
                    row["wall_s"] = res.wall_s
                    row["sim_s"] = motion.duration_s
                except sim.LoopDiverged as exc:
                    row["error"] = str(exc)
                rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    rows = run(quick="--quick" in argv)
    print(
        f"{'motion':<28} {'mass':>5} {'gain':>5} {'ctrl':<12} {'d %':>7} {'v %':>7} "
        f"{'a %':>7} {'wall s':>7} {'sim s':>6}"
    )
    for r in rows:
        if "error" in r:
            print(
                f"{r['motion']:<28} {r['mass_factor']:5.2f} {r['gain_factor']:5.2f} "
                f"{r['controller']:<12} DIVERGED: {r['error']}"
            )
            continue
        print(
            f"{r['motion']:<28} {r['mass_factor']:5.2f} {r['gain_factor']:5.2f} "
            f"{r['controller']:<12} {r['nrmse_displacement_pct']:7.3f} "
            f"{r['nrmse_velocity_pct']:7.3f} {r['nrmse_acceleration_pct']:7.3f} "
            f"{r['wall_s']:7.2f} {r['sim_s']:6.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
