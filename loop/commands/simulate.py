"""`stvision simulate`: closed-loop shake-table simulation with a controller plug-in."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from loop.commands._case import add_case_arguments, check_case_size
from stvision.errors import UserError
from stvision.validate import arg_float

HELP = "closed-loop shake-table simulation with a controller plug-in"
DESCRIPTION = (
    "Simulate the table (eq. 15 servo-hydraulic model, optional two-storey frame) under a "
    "controller following a ground motion; print NRMSE (eq. 17) and optionally write "
    "metrics.json, timeseries.csv and plot.png (-o DIR: an existing, non-empty DIR needs "
    "--force; the files are moved in only once all are complete)."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run"]

log = logging.getLogger(__name__)

#: a reference peak below 100x the ideal sensors' position noise (0.02 mm RMS)
_NOISE_PEAK_MM = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_case_arguments(parser)
    parser.add_argument(
        "--compare",
        action="store_true",
        help="run every registered controller and print them side by side",
    )
    parser.add_argument(
        "--feedback",
        choices=("ideal", "vision"),
        default="ideal",
        help="ideal: plant states through the sensor model; vision: floors (and table "
        "displacement) measured from rendered frames through the real pipeline",
    )
    parser.add_argument(
        "--camera-fps",
        type=arg_float(0, 10_000, lo_open=True, unit="frames/s"),
        default=240.0,
        help="with --feedback vision: camera frame rate, frames/s",
    )
    parser.add_argument(
        "--latency-ms",
        type=arg_float(0, 10_000, unit="ms"),
        default=0.0,
        help="with --feedback vision: added latency from end of exposure to use, ms",
    )
    parser.add_argument(
        "--time-scale",
        type=arg_float(0, 1000, lo_open=True),
        default=1.0,
        help="time scaling for scaled models (t -> t * factor)",
    )
    parser.add_argument(
        "--duration",
        type=arg_float(0, 1e6, lo_open=True, unit="s"),
        default=None,
        metavar="S",
        help="use only the first S seconds of the record",
    )
    parser.add_argument(
        "--noise",
        choices=("vision", "none"),
        default="vision",
        help="sensor noise/delay model of the ideal feedback",
    )
    parser.add_argument("--bode", metavar="PNG", help="also write the plant Bode overlay")


def _table(rows: list[dict]) -> str:
    hdr = f"{'controller':<18} {'disp %':>8} {'vel %':>8} {'acc %':>8} {'wall s':>7}"
    lines = [hdr, "-" * len(hdr)]
    for r in rows:
        n = r["nrmse_pct"]
        lines.append(
            f"{r['controller']:<18} {n['displacement']:8.3f} {n['velocity']:8.3f} "
            f"{n['acceleration']:8.3f} {r['wall_s']:7.2f}"
        )
    return "\n".join(lines)


def _check(args: argparse.Namespace) -> None:
    if args.feedback == "vision" and not args.camera_fps > 0:
        raise UserError("--camera-fps must be > 0")
    if args.feedback == "vision" and args.latency_ms < 0:
        raise UserError("--latency-ms must be >= 0")
    for name in ("mass_factor", "gain_factor"):
        if getattr(args, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive")
    if args.rate_hz <= 100:
        raise UserError("--rate-hz must be above 100 Hz")
    if args.noise == "vision" and args.peak_disp_mm < _NOISE_PEAK_MM:
        print(
            f"stvision simulate: warning: --peak-disp-mm {args.peak_disp_mm:g} is less than "
            f"{_NOISE_PEAK_MM:g} mm (100x the sensor noise, 0.02 mm RMS): the NRMSE measures "
            "mostly noise",
            file=sys.stderr,
        )


def _motion(args: argparse.Namespace) -> Any:
    from controller import api
    from controller.motions import load_record, prepare, synthetic_record
    from controller.plant import HydraulicParams

    rec = load_record(args.motion) if args.motion else synthetic_record(seed=args.seed)
    n_runs = len(api.available()) if args.compare else 1
    check_case_size(
        rec,
        args.rate_hz,
        time_scale=args.time_scale,
        duration_s=args.duration,
        runs=n_runs * (2 if args.feedback == "vision" else 1),
    )
    return prepare(
        rec,
        1.0 / args.rate_hz,
        peak_disp_mm=args.peak_disp_mm,
        time_scale=args.time_scale,
        duration_s=args.duration,
        stroke_mm=HydraulicParams().stroke_mm,
    )


def _run_cases(args: argparse.Namespace, names: list[str], motion: Any) -> tuple[list, list]:
    """Per controller: the result, and (``--feedback vision``) the ideal-sensor result."""
    from controller import simulate as sim

    sensor = sim.SensorModel() if args.noise == "vision" else sim.SensorModel.perfect()
    results, ideal_results = [], []
    for name in names:
        if args.feedback == "vision":
            # the same case twice: feedback from rendered frames, and from ideal sensors
            from loop.vision_feedback import make_vision_feedback, run_with_ideal

            res, res_ideal = run_with_ideal(
                name,
                motion,
                args.specimen,
                args.mass_factor,
                args.gain_factor,
                vision=make_vision_feedback(args.camera_fps, args.latency_ms),
                ideal=sensor,
            )
            ideal_results.append(res_ideal)
        else:
            res = sim.run_case(
                name,
                motion,
                specimen=args.specimen,
                mass_factor=args.mass_factor,
                gain_factor=args.gain_factor,
                sensor=sensor,
            )
        results.append(res)
    return results, ideal_results


def _print_table(args: argparse.Namespace, motion: Any, rows: list[dict], ideal_rows: list) -> None:
    fb_text = (
        f"vision feedback at {args.camera_fps:g} frames/s, +{args.latency_ms:g} ms"
        if args.feedback == "vision"
        else f"ideal sensors ({args.noise} noise)"
    )
    print(
        f"motion {motion.name} ({motion.duration_s:.1f} s, peak {args.peak_disp_mm:g} mm), "
        f"specimen {args.specimen}, mass x{args.mass_factor:g}, gain x{args.gain_factor:g}, "
        f"{fb_text}"
    )
    if ideal_rows:
        both = []
        for rv, ri in zip(rows, ideal_rows, strict=True):
            both += [
                {**rv, "controller": f"{rv['controller']} vision"},
                {**ri, "controller": f"{ri['controller']} ideal"},
            ]
        print(_table(both))
    else:
        print(_table(rows))


def _write(out: Path, results: list, ideal_results: list, rows: list[dict]) -> None:
    from controller.results import write_metrics
    from stvision.outputs import StagedDir

    # written into a staging folder, moved into OUT once every file is complete
    with StagedDir(out) as stage:
        d = stage.staging
        if len(results) == 1:
            results[0].write(d)
            if ideal_results:
                ideal_results[0].write(d / "ideal-sensors")
        else:
            for res in results:
                res.write(d / res.controller)
            for res in ideal_results:
                res.write(d / res.controller / "ideal-sensors")
            write_metrics(d / "compare.json", rows)
    print(f"wrote {out}")


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse unsafe outputs before the simulation runs (:mod:`stvision.outputs`)."""
    from stvision.outputs import check_output_dir, check_outputs

    if args.output:
        check_output_dir(args.output, inputs=[args.motion], force=args.force)
    if args.bode:
        from stvision.sinks.plot import check_format

        check_format(args.bode)
        check_outputs({"--bode": args.bode}, inputs=[args.motion], force=args.force)
        if args.output and Path(args.bode).resolve().is_relative_to(Path(args.output).resolve()):
            raise UserError("--bode must not be inside the -o folder")


def run(args: argparse.Namespace) -> int:
    _check(args)
    _check_outputs(args)
    from controller import api
    from controller.plant import bode_overlay

    names = api.available() if args.compare else [args.controller]
    if not args.compare and args.controller not in api.available():
        api.create(args.controller)  # raises the UserError listing the registered ones
    motion = _motion(args)
    results, ideal_results = _run_cases(args, names, motion)
    rows = [res.metrics() for res in results]
    _print_table(args, motion, rows, [r.metrics() for r in ideal_results])
    if args.output:
        _write(Path(args.output), results, ideal_results, rows)
    if args.bode:
        from stvision.outputs import atomic_path

        with atomic_path(args.bode) as tmp:
            d = bode_overlay(str(tmp))
        print(
            f"wrote {args.bode} (bare model vs eq. 15, 0.5-20 Hz: "
            f"{d['max_mag_diff_db']:.2g} dB, {d['max_phase_diff_deg']:.2g} deg)"
        )
    return 0
