"""Vision in the loop: MRAC with vision feedback against ideal sensors.

Case: the PEER record RSN1006 UCL090 from a ``shared/motions/`` folder beside the checkout
when present (not distributed with the repository; a seeded synthetic record otherwise),
the first 20 s (plus the 0.5 s rests of :func:`controller.motions.prepare`), scaled to
40 mm peak, two-storey specimen, nominal masses and valve gain, 1 kHz control.

- ``vision``: :class:`loop.vision_feedback.VisionFeedback` at 240 frames/s, no added
  latency: floor accelerations from rendered frames through tracker -> geometry -> online
  estimator (predicted to the control instant), the table from its LVDT/accelerometer.
- ``ideal``: the same run with perfect sensors (:meth:`SensorModel.perfect`).
- Targets: vision NRMSE <= 1.5x ideal, and within the paper's experimental 0.7 / 3.6 /
  10.3 % (displacement / velocity / acceleration).
- Sweep: camera rate 60 / 120 / 240 / 480 frames/s x added latency 0 / 5 / 10 / 20 ms
  (full grid; ``quick``: 4 s of the record and only the rate row at 0 ms plus the latency
  column at 240 frames/s), as a table and a plot PNG.
- Wall time of the 20 s vision-in-the-loop run (rendering ROI mode, grey, no encoding).
- Full run only: the stress case ``table_source="vision"`` (the table displacement used by
  the controller, inner loop included, from vision too) at 240 frames/s.

``python -m benchmarks.bench_loop [--quick] [--out DIR]`` prints the table and writes
``loop_sweep.png`` (and ``loop_sweep.json``) into DIR (default: a temporary directory).
"""

from __future__ import annotations

import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MOTIONS = Path(__file__).resolve().parents[2] / "shared" / "motions"
RECORD = "RSN1006_NORTHR_UCL090.AT2"
PAPER = {"displacement": 0.7, "velocity": 3.6, "acceleration": 10.3}
RATES = (60.0, 120.0, 240.0, 480.0)
LATENCIES = (0.0, 5.0, 10.0, 20.0)
KEYS = ("displacement", "velocity", "acceleration")
SHORT = {"displacement": "d", "velocity": "v", "acceleration": "a"}

log = logging.getLogger(__name__)


def _motion(duration_s: float):
    from controller.motions import prepare, read_peer, synthetic_record

    path = MOTIONS / RECORD
    rec = read_peer(path) if path.exists() else synthetic_record(duration_s=duration_s, seed=0)
    return prepare(rec, 1e-3, peak_disp_mm=40.0, duration_s=duration_s)


def _run_vision(motion, fps: float, lat_ms: float, **options):
    from controller import simulate as sim
    from loop.vision_feedback import make_vision_feedback

    fb = make_vision_feedback(fps, lat_ms, **options)
    t0 = time.perf_counter()
    try:
        res = sim.run_case("mrac", motion, "two-storey", feedback=fb)
    except sim.LoopDiverged as exc:
        return None, fb, time.perf_counter() - t0, str(exc)
    return res, fb, time.perf_counter() - t0, ""


def _headline_rows(motion, ideal, stand_in, res, fb, wall: float, case: str) -> list[dict]:
    """The 240 frames/s run against ideal sensors, and its wall time.

    ``stand_in``: the same case with the white-noise sensor model of vision
    (:class:`~controller.simulate.SensorModel` defaults) instead of rendered frames.
    """
    ni = ideal.nrmse_pct
    nv = res.nrmse_pct
    info = fb.info()
    rows: list[dict] = []
    for k in KEYS:
        ratio = nv[k] / ni[k]
        rows.append(
            {
                "benchmark": "loop",
                "metric": f"MRAC NRMSE {k} %, vision 240 fps (anchor: ideal sensors)",
                "ours": round(nv[k], 4),
                "anchor": round(ni[k], 4),
                "target": f"<= 1.5x ideal and <= {PAPER[k]} (paper)",
                "pass": bool(ratio <= 1.5 and nv[k] <= PAPER[k]),
                "ratio_to_ideal": round(ratio, 3),
                "sensor_model_pct": round(stand_in.nrmse_pct[k], 4),
                "case": case,
            }
        )
        rows.append(
            {
                "benchmark": "loop",
                "metric": f"vision/ideal NRMSE ratio, {k}",
                "ours": round(ratio, 3),
                "anchor": 1.0,
                "target": "<= 1.5",
                "pass": bool(ratio <= 1.5),
            }
        )
    sim_s = float(motion.duration_s)
    rows.append(
        {
            "benchmark": "loop",
            "metric": f"wall s of a {sim_s:.0f} s vision-in-the-loop run (240 fps, 1 kHz)",
            "ours": round(wall, 1),
            "anchor": round(ideal.wall_s, 2),
            "target": "reasonable on 2 cores (<= 10x real time)",
            "pass": bool(wall <= 10 * sim_s),
            "frames": info["frames"],
            "render_s": round(info["render_wall_s"], 1),
            "pipeline_s": round(info["pipeline_wall_s"], 1),
            "pipeline_ms_per_frame": round(info["pipeline_ms_per_frame"], 2),
            "valid_share": info["valid_share"],
        }
    )
    return rows


def _sweep(motion, ni: dict, res, wall: float, quick: bool) -> tuple[dict, list[dict]]:
    """Camera rate x added latency; the 240 frames/s, 0 ms cell is ``res``."""
    if quick:
        cells = [(f, 0.0) for f in RATES] + [(240.0, lat) for lat in LATENCIES[1:]]
    else:
        cells = [(f, lat) for f in RATES for lat in LATENCIES]
    grid: dict[tuple[float, float], dict] = {}
    rows: list[dict] = []
    for f, lat in cells:
        if (f, lat) == (240.0, 0.0):
            r, w, e = res, wall, ""
        else:
            r, _, w, e = _run_vision(motion, f, lat)
        cell = {"fps": f, "latency_ms": lat, "wall_s": round(w, 1)}
        if r is None:
            cell["error"] = e
        else:
            cell.update({SHORT[k]: round(r.nrmse_pct[k], 4) for k in KEYS})
        grid[(f, lat)] = cell
        print(f"[loop sweep] {cell}", file=sys.stderr, flush=True)
        ok = r is not None and all(r.nrmse_pct[k] <= 1.5 * ni[k] for k in KEYS)
        rows.append(
            {
                "benchmark": "loop sweep",
                "metric": f"NRMSE d/v/a % @ {f:g} fps, +{lat:g} ms",
                "ours": "diverged"
                if r is None
                else "/".join(f"{r.nrmse_pct[k]:.3f}" for k in KEYS),
                "anchor": "/".join(f"{ni[k]:.3f}" for k in KEYS),
                "target": "<= 1.5x ideal (where it holds)",
                "pass": ok,
                **cell,
            }
        )
    return grid, rows


def run(quick: bool = False, out_dir: str | None = None) -> list[dict]:
    """Run the benchmark; rows as in ``benchmarks/__main__.py`` plus the sweep's cells."""
    from controller import simulate as sim

    duration = 4.0 if quick else 20.0
    motion = _motion(duration)
    ideal = sim.run_case("mrac", motion, "two-storey", sensor=sim.SensorModel.perfect())
    ni = ideal.nrmse_pct
    stand_in = sim.run_case("mrac", motion, "two-storey", sensor=sim.SensorModel())
    res, fb, wall, err = _run_vision(motion, 240.0, 0.0)
    if res is None:
        return [{"benchmark": "loop", "metric": "MRAC vision 240 fps", "ours": err, "pass": False}]
    case = f"{motion.name} {motion.duration_s:.1f} s, 40 mm, two-storey"
    rows = _headline_rows(motion, ideal, stand_in, res, fb, wall, case)
    if not quick:
        rv, _, wv, errv = _run_vision(motion, 240.0, 0.0, table_source="vision")
        for k in KEYS:
            rows.append(
                {
                    "benchmark": "loop",
                    "metric": f"MRAC NRMSE {k} %, table displacement also from vision, 240 fps",
                    "ours": round(rv.nrmse_pct[k], 4) if rv is not None else f"diverged: {errv}",
                    "anchor": round(ni[k], 4),
                    "target": "(stress case, no target)",
                    "pass": None,
                }
            )
    grid, sweep_rows = _sweep(motion, ni, res, wall, quick)
    rows += sweep_rows
    out = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="bench_loop_"))
    out.mkdir(parents=True, exist_ok=True)
    png = out / "loop_sweep.png"
    _plot(grid, ni, png, case)
    (out / "loop_sweep.json").write_text(
        json.dumps({"case": case, "ideal": ni, "cells": list(grid.values())}, indent=1)
    )
    rows.append(
        {
            "benchmark": "loop sweep",
            "metric": "plot",
            "ours": str(png),
            "anchor": None,
            "target": None,
            "pass": None,
        }
    )
    return rows


def _plot(grid: dict, ideal: dict, path: Path, case: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), constrained_layout=True)
    lats = sorted({lat for _, lat in grid})
    for ax, k in zip(axes, KEYS, strict=True):
        s = SHORT[k]
        for lat in lats:
            pts = sorted((f, c.get(s, np.nan)) for (f, la), c in grid.items() if la == lat)
            if len(pts) < 2:
                continue
            f, v = zip(*pts, strict=True)
            ax.plot(f, v, "o-", label=f"+{lat:g} ms")
        ax.axhline(ideal[k], color="k", ls="--", lw=1, label="ideal sensors")
        ax.axhline(1.5 * ideal[k], color="k", ls=":", lw=1, label="1.5x ideal")
        ax.axhline(PAPER[k], color="r", ls="-.", lw=1, label="paper (experiment)")
        ax.set_xscale("log", base=2)
        ax.set_xticks(RATES)
        ax.set_xticklabels([f"{r:g}" for r in RATES])
        ax.set_xlabel("camera rate (frames/s)")
        ax.set_ylabel(f"NRMSE {k} (%)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"MRAC with vision feedback: {case}")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = None
    if "--out" in argv:
        out = argv[argv.index("--out") + 1]
    logging.basicConfig(level=logging.WARNING)
    rows = run(quick="--quick" in argv, out_dir=out)
    print(f"{'metric':<72} {'ours':>24} {'anchor':>22} {'pass':>5}")
    for r in rows:
        print(
            f"{r['metric']:<72} {str(r.get('ours')):>24} {str(r.get('anchor')):>22} "
            f"{str(r.get('pass')):>5}"
        )
    grid = [r for r in rows if r["benchmark"] == "loop sweep" and "fps" in r]
    if grid:
        lats = sorted({r["latency_ms"] for r in grid})
        rates = sorted({r["fps"] for r in grid})
        print("\nNRMSE d / v / a (%) by camera rate (rows) and added latency (columns)")
        print(f"{'fps':>6} " + " ".join(f"{'+' + format(la, 'g') + ' ms':>22}" for la in lats))
        for f in rates:
            cells = []
            for la in lats:
                c = next((r for r in grid if r["fps"] == f and r["latency_ms"] == la), None)
                if c is None:
                    cells.append(f"{'':>22}")
                elif "error" in c:
                    cells.append(f"{'diverged':>22}")
                else:
                    cells.append(f"{c['d']:6.3f} /{c['v']:6.3f} /{c['a']:6.3f}")
            print(f"{f:6g} " + " ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
