"""`stvision simulate`: closed-loop shake-table simulation with a controller plug-in."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from loop.commands._case import (
    add_case_arguments,
    check_case_size,
    check_factors,
    controller_options,
    motion_note,
)
from stvision.cli_options import deprecated_alias
from stvision.errors import UserError
from stvision.validate import arg_float

HELP = "closed-loop shake-table simulation with a controller plug-in"
DESCRIPTION = (
    "Simulate the table (eq. 15 servo-hydraulic model; the bare table, the built-in "
    "two-storey frame or an n-storey frame from a specimen file) under a controller "
    "following a ground motion; print NRMSE (eq. 17) and optionally write metrics.json, "
    "timeseries.csv and plot.png. A loop that diverges (growing oscillation, valve "
    "saturated, stroke) is stopped with a message and exit status 2. -o DIR: an existing, "
    "non-empty DIR needs --force; the files are moved in only once all are complete."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run"]

log = logging.getLogger(__name__)

#: a reference peak below 100x the ideal sensors' position noise (0.02 mm RMS)
_NOISE_PEAK_MM = 2.0

FEEDBACK_HELP = (
    "where the controller's feedback comes from. ideal: perfect sensors for every signal "
    "(no noise, no delay). sensors: the table's and the floors' sensors through the noise "
    "and delay model (white 0.02 mm, 1 mm/s, 100 mm/s^2 RMS, --sensor-delay-ms; this is "
    "what 'ideal' meant before: use 'sensors' for it). vision: the floors' displacement, "
    "velocity and acceleration (the MRAC's regressors) measured from rendered camera "
    "frames (one tag per floor) through the real tracking pipeline and online estimator; "
    "the table's displacement, velocity and acceleration from its own LVDT and "
    "accelerometer (2 um, 0.5 mm/s, 20 mm/s^2 RMS, no delay); the run is printed beside "
    "the same case with ideal feedback. Default: sensors"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_case_arguments(parser)
    parser.add_argument(
        "--compare",
        action="store_true",
        help="run every registered controller (mrac, mrac-fixed, loopshaping-ff, "
        "loopshaping, pid, and any plug-in) and print them side by side",
    )
    parser.add_argument(
        "--feedback", choices=("ideal", "sensors", "vision"), default=None, help=FEEDBACK_HELP
    )
    parser.add_argument(
        "--sensor-delay-ms",
        type=arg_float(0, 100, unit="ms"),
        default=2.0,
        help="with --feedback sensors: the sensors' delay, ms; it is also the delay the "
        "controllers' designs assume (MRAC, mrac-fixed, loopshaping-ff) unless "
        "--design-delay-ms is given (default 2)",
        metavar="MS",
    )
    parser.add_argument(
        "--design-delay-ms",
        type=arg_float(0, 100, unit="ms"),
        default=None,
        help="feedback delay the controllers' designs assume, ms (default: the feedback's: "
        "--sensor-delay-ms with sensors, 0 with ideal and vision feedback)",
        metavar="MS",
    )
    parser.add_argument(
        "--fps",
        dest="camera_fps",
        type=arg_float(0, 10_000, lo_open=True, unit="frames/s"),
        default=240.0,
        help="with --feedback vision: camera frame rate, frames/s",
        metavar="FPS",
    )
    deprecated_alias(parser, "--camera-fps", "--fps")
    parser.add_argument(
        "--latency-ms",
        type=arg_float(0, 10_000, unit="ms"),
        default=0.0,
        help="with --feedback vision: added latency from end of exposure to use, ms",
        metavar="MS",
    )
    parser.add_argument(
        "--time-scale",
        type=arg_float(0, 1000, lo_open=True),
        default=1.0,
        help="time scaling for scaled models (t -> t * factor)",
        metavar="X",
    )
    parser.add_argument(
        "--duration-s",
        dest="duration",
        type=arg_float(0, 1e6, lo_open=True, unit="s"),
        default=None,
        metavar="S",
        help="use only the first S seconds of the record",
    )
    deprecated_alias(parser, "--duration", "--duration-s")
    parser.add_argument(
        "--noise",
        choices=("vision", "none"),
        default=None,
        help="deprecated: '--noise vision' is '--feedback sensors', '--noise none' is "
        "'--feedback ideal'",
    )
    parser.add_argument("--bode", metavar="PNG", help="also write the plant Bode overlay")


def _table(rows: list[dict]) -> str:
    hdr = f"{'controller':<22} {'disp %':>8} {'vel %':>8} {'acc %':>8} {'wall s':>7}"
    lines = [hdr, "-" * len(hdr)]
    for r in rows:
        if "diverged" in r:
            lines.append(f"{r['controller']:<22} diverged: {r['diverged']}")
            continue
        n = r["nrmse_pct"]
        lines.append(
            f"{r['controller']:<22} {n['displacement']:8.3f} {n['velocity']:8.3f} "
            f"{n['acceleration']:8.3f} {r['wall_s']:7.2f}"
        )
    return "\n".join(lines)


def _resolve_feedback(args: argparse.Namespace) -> None:
    """``args.feedback`` from ``--feedback`` and the deprecated ``--noise``."""
    if args.noise is not None:
        new = "sensors" if args.noise == "vision" else "ideal"
        print(
            f"note: --noise is deprecated; '--noise {args.noise}' is '--feedback {new}'",
            file=sys.stderr,
        )
        if args.feedback is None:
            args.feedback = new
        elif args.feedback == "ideal" and args.noise == "vision":
            raise UserError(
                "--feedback ideal means perfect sensors now; the noise and delay model is "
                "--feedback sensors"
            )
    if args.feedback is None:
        args.feedback = "sensors"


def _check(args: argparse.Namespace) -> None:
    _resolve_feedback(args)
    if args.feedback == "vision" and not args.camera_fps > 0:
        raise UserError("--fps must be > 0")
    if args.feedback == "vision" and args.latency_ms < 0:
        raise UserError("--latency-ms must be >= 0")
    check_factors(args)
    if args.rate_hz <= 100:
        raise UserError("--rate-hz must be above 100 Hz")
    if (
        args.feedback != "ideal"
        and args.peak_disp_mm is not None
        and args.peak_disp_mm < _NOISE_PEAK_MM
    ):
        print(
            f"stvision simulate: warning: --peak-disp-mm {args.peak_disp_mm:g} is less than "
            f"{_NOISE_PEAK_MM:g} mm (100x the sensor noise, 0.02 mm RMS): the NRMSE measures "
            "mostly noise",
            file=sys.stderr,
        )


def _design_delay_s(args: argparse.Namespace) -> float:
    if args.design_delay_ms is not None:
        return args.design_delay_ms * 1e-3
    return args.sensor_delay_ms * 1e-3 if args.feedback == "sensors" else 0.0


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


def _case_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "mass_factor": args.mass_factor,
        "gain_factor": args.gain_factor,
        "stiffness_factor": args.stiffness_factor,
        "damping_factor": args.damping_factor,
    }


def _run_one(args: argparse.Namespace, name: str, motion: Any, specimen: Any) -> tuple:
    """The result (or the divergence) of one controller, and the ideal run beside vision."""
    from controller import simulate as sim

    opts = controller_options(name, _design_delay_s(args))
    kw = _case_kwargs(args)
    if args.feedback == "vision":
        from loop.vision_feedback import make_vision_feedback, run_with_ideal

        return run_with_ideal(
            name,
            motion,
            specimen,
            vision=make_vision_feedback(args.camera_fps, args.latency_ms),
            options=opts,
            ideal_options=controller_options(name, 0.0),
            **kw,
        )
    sensor = (
        sim.SensorModel(delay_s=args.sensor_delay_ms * 1e-3)
        if args.feedback == "sensors"
        else sim.SensorModel.perfect()
    )
    res = sim.run_case(name, motion, specimen, sensor=sensor, options=opts, **kw)
    res.info["feedback"] = args.feedback
    return res, None


def _rows(results: list, names: list[str]) -> list[dict]:
    return [
        res.metrics() if not isinstance(res, str) else {"controller": nm, "diverged": res}
        for res, nm in zip(results, names, strict=True)
    ]


def _print_table(args: argparse.Namespace, motion: Any, frame: Any, rows: list, ideal: list):
    fb = {
        "vision": f"vision feedback at {args.camera_fps:g} frames/s, +{args.latency_ms:g} ms",
        "sensors": f"sensors (noise model, {args.sensor_delay_ms:g} ms delay)",
        "ideal": "ideal sensors (no noise, no delay)",
    }[args.feedback]
    spec = (
        frame.scaled(args.mass_factor, args.stiffness_factor, args.damping_factor).describe()
        + " (as simulated)"
        if frame is not None
        else "bare table"
    )
    print(
        f"motion {motion.name} ({motion.duration_s:.1f} s, peak "
        f"{float(abs(motion.d_mm).max()):.4g} mm); "
        f"specimen {spec}; mass x{args.mass_factor:g}, stiffness x{args.stiffness_factor:g}, "
        f"damping x{args.damping_factor:g}, valve gain x{args.gain_factor:g}; {fb}; design "
        f"delay {1e3 * _design_delay_s(args):g} ms"
    )
    if ideal:
        both = []
        for rv, ri in zip(rows, ideal, strict=True):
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

    done = [r for r in results if not isinstance(r, str)]
    ideal = [r for r in ideal_results if r is not None and not isinstance(r, str)]
    # written into a staging folder, moved into OUT once every file is complete
    with StagedDir(out) as stage:
        d = stage.staging
        if len(results) == 1 and done:
            done[0].write(d)
            if ideal:
                ideal[0].write(d / "ideal-sensors")
        else:
            for res in done:
                res.write(d / res.controller)
            for res in ideal:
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
    from controller.closed_loop import LoopDiverged
    from controller.plant import bode_overlay, resolve_specimen

    names = api.available() if args.compare else [args.controller]
    if not args.compare and args.controller not in api.available():
        api.create(args.controller)  # raises the UserError listing the registered ones
    frame = resolve_specimen(args.specimen)  # a bad specimen file fails before the record
    specimen = args.specimen if args.specimen in ("bare", "two-storey") else frame
    motion = _motion(args)
    print(motion_note(motion, args.motion))
    results, ideal_results = [], []
    for name in names:
        try:
            res, res_i = _run_one(args, name, motion, specimen)
        except LoopDiverged as exc:
            if not args.compare:
                raise
            res, res_i = exc.reason, None
        results.append(res)
        ideal_results.append(res_i)
    rows = _rows(results, names)
    irows = [r.metrics() for r in ideal_results if r is not None]
    _print_table(args, motion, frame, rows, irows if len(irows) == len(rows) else [])
    if args.output:
        _write(Path(args.output), results, [r for r in ideal_results if r is not None], rows)
    if args.bode:
        from stvision.outputs import atomic_path

        with atomic_path(args.bode) as tmp:
            d = bode_overlay(str(tmp))
        print(
            f"wrote {args.bode} (bare model vs eq. 15, 0.5-20 Hz: "
            f"{d['max_mag_diff_db']:.2g} dB, {d['max_phase_diff_deg']:.2g} deg)"
        )
    return 0
