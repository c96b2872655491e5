"""`stvision control`: a controller and the plant simulator in real time, fed by the live stream."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
from pathlib import Path
from typing import Any

from loop.commands._case import add_case_arguments, check_case_size
from stvision.commands.listen import add_receiver_arguments, receiver_options
from stvision.errors import UserError
from stvision.validate import arg_float

HELP = "run a controller and plant simulator in real time, fed by the live UDP stream"
DESCRIPTION = (
    "Run the controller and the table/specimen simulator in real time (paced by the "
    "monotonic clock at --rate-hz), with the floors' states (the vision-dependent term: "
    "targets floor1, floor2) taken from the UDP feedback stream of 'stvision live' in "
    "another process, and the table's own sensors from the simulated plant. Every datagram "
    "goes through a watchdog: when datagrams stop for --timeout-ms the term is held and "
    "faded to zero over --fade-ms (never a jump), and faded back in when they return. "
    "Prints tracking NRMSE (eq. 17) every second and, at the end, receive, latency and "
    "timing statistics; -o DIR writes metrics.json, timeseries.csv and plot.png as "
    "'stvision simulate -o'. Note: the live source's motion (e.g. the synthetic camera) is not "
    "this plant's, so this demonstrates the real-time plumbing, latency and watchdog, not "
    "the controller's accuracy; --loopback-scene publishes the plant's own floor motion "
    "(sampled at the camera rate with vision noise) to the listening address from a thread, "
    "so that vision and plant agree."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_case_arguments(parser)
    parser.add_argument(
        "--listen",
        required=True,
        metavar="udp://HOST:PORT",
        help="address to receive the feedback stream on (as given to 'stvision live --publish')",
    )
    parser.add_argument(
        "--duration",
        type=arg_float(1, 1e6, unit="s"),
        default=None,
        metavar="S",
        help="run S seconds (the reference is the record's first S - 1 s, padded and tapered); "
        "default: the whole record",
    )
    parser.add_argument(
        "--timeout-ms",
        type=arg_float(0, 1e6, lo_open=True, unit="ms"),
        default=25.0,
        help="watchdog: no fresh vision data for this long -> hold and fade",
    )
    parser.add_argument(
        "--fade-ms",
        type=arg_float(0, 1e6, lo_open=True, unit="ms"),
        default=200.0,
        help="watchdog: fade-out and fade-in duration",
    )
    parser.add_argument(
        "--noise",
        choices=("vision", "none"),
        default="vision",
        help="noise/delay model of the table's own (simulated) sensors",
    )
    parser.add_argument(
        "--loopback-scene",
        action="store_true",
        help="publish the plant's own floor motion to --listen from a thread "
        "(no 'stvision live' needed; vision and plant agree)",
    )
    parser.add_argument(
        "--loopback-fps",
        type=arg_float(0, 10_000, lo_open=True, unit="frames/s"),
        default=240.0,
        help="frame rate of --loopback-scene",
    )
    parser.add_argument(
        "--wait",
        type=arg_float(0, 1e6, unit="s"),
        default=0.0,
        metavar="S",
        help="wait up to S s for the first datagram before starting (0: start at once)",
    )
    parser.add_argument(
        "--progress",
        type=arg_float(0, 1e6, lo_open=True, unit="s"),
        default=1.0,
        metavar="S",
        help="print NRMSE every S s",
    )
    parser.add_argument(
        "--spin-us",
        type=arg_float(0, 1e6, unit="us"),
        default=0.0,
        help="busy-wait this long before each tick (less jitter, more CPU)",
    )
    parser.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    add_receiver_arguments(parser)


def _check(args: argparse.Namespace) -> None:
    from stvision.protocol import parse_udp_url

    parse_udp_url(args.listen)  # UserError on a bad address
    if not 100 < args.rate_hz <= 20000:
        raise UserError("--rate-hz must be above 100 Hz and at most 20 kHz")
    if args.duration is not None and not args.duration >= 1.0:
        raise UserError("--duration must be at least 1 s")
    for name in ("timeout_ms", "fade_ms", "mass_factor", "gain_factor", "progress", "peak_disp_mm"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"--{name.replace('_', '-')} must be positive")
    if args.wait < 0 or args.spin_us < 0:
        raise UserError("--wait and --spin-us must not be negative")
    if args.loopback_fps <= 0:
        raise UserError("--loopback-fps must be positive")
    if args.output:
        from stvision.outputs import check_output_dir

        check_output_dir(args.output, inputs=[args.motion], force=args.force)


def _fmt_lat(d: dict) -> str:
    return f"median {d['median']:.2f} ms, p99 {d['p99']:.2f} ms, max {d['max']:.2f} ms"


def _motion(args: argparse.Namespace, stroke_mm: float) -> Any:
    """The reference: the record's first ``--duration - 1`` s, prepared, cut to ``--duration``."""
    from controller.motions import load_record, prepare, synthetic_record

    rec = load_record(args.motion) if args.motion else synthetic_record(seed=args.seed)
    check_case_size(rec, args.rate_hz, duration_s=args.duration)
    motion = prepare(
        rec,
        1.0 / args.rate_hz,
        peak_disp_mm=args.peak_disp_mm,
        duration_s=None if args.duration is None else max(args.duration - 1.0, 0.25),
        stroke_mm=stroke_mm,
    )
    if args.duration is not None:
        n = min(motion.d_mm.size, int(round(args.duration * args.rate_hz)))
        motion = dataclasses.replace(
            motion, d_mm=motion.d_mm[:n], v_mm_s=motion.v_mm_s[:n], a_mm_s2=motion.a_mm_s2[:n]
        )
    return motion


def _progress(p: Any) -> None:
    n_ = p.nrmse_pct
    print(
        f"t = {p.t_s:6.1f} s  NRMSE d {n_['displacement']:6.2f} v {n_['velocity']:6.2f} "
        f"a {n_['acceleration']:6.2f} %  | rx {p.received} lost {p.lost} ignored {p.ignored}"
        f" latency {p.latency_ms_median:.2f} ms | watchdog {p.watchdog} | overruns "
        f"{p.overruns}",
        file=sys.stderr,
        flush=True,
    )


def _on_event(ev: Any) -> None:
    print(f"t = {ev.t_s:6.3f} s  {ev.message}", file=sys.stderr, flush=True)


def _print_header(args: argparse.Namespace, ctrl: Any, motion: Any, url: str) -> None:
    print(
        f"control: {ctrl.name} on {args.specimen}, motion {motion.name} "
        f"({motion.d_mm.size / args.rate_hz:.1f} s, peak {args.peak_disp_mm:g} mm) at "
        f"{args.rate_hz:g} Hz; vision term (floor1, floor2) from {url}"
        + (" (loopback scene)" if args.loopback_scene else "")
        + f"; watchdog {args.timeout_ms:g} ms / fade {args.fade_ms:g} ms",
        file=sys.stderr,
        flush=True,
    )
    if not args.loopback_scene:
        print(
            "note: the stream's motion comes from the live source, not from this plant: "
            "this run shows the real-time plumbing, latency and watchdog "
            "(--loopback-scene: vision and plant agree)",
            file=sys.stderr,
            flush=True,
        )


def _print_summary(res: Any) -> None:
    nr = res.nrmse_pct
    rv, tm, wd = res.receive, res.timing, res.watchdog
    print(
        f"{res.sim.controller} ({res.ended_by}, {tm['wall_s']:.1f} s): NRMSE displacement "
        f"{nr['displacement']:.3f} %, velocity {nr['velocity']:.3f} %, acceleration "
        f"{nr['acceleration']:.3f} %"
    )
    print(
        f"received {rv['datagrams']} datagrams ({rv['rate_hz']:.0f}/s), lost {rv['lost']} "
        f"({rv['loss_pct']:.2f} %), ignored {rv['foreign']} foreign and {rv['malformed']} "
        f"malformed; latency (receive - capture) {_fmt_lat(rv['latency_ms'])}"
    )
    print(
        f"timing: {tm['ticks']} ticks at {tm['rate_hz']:g} Hz, {tm['overruns']} overruns, "
        f"{tm['slips']} slips; tick lateness {_fmt_lat(tm['late_ms'])}; compute "
        f"{_fmt_lat(tm['compute_ms'])}"
    )
    print(
        f"watchdog: engaged {wd['engaged']} time(s), {wd['stale_s']:.2f} s held/faded, "
        f"final state {wd['final_status']}"
        + ("" if res.stream_targets else "; no vision datagram was received")
    )


def run(args: argparse.Namespace) -> int:
    _check(args)
    from controller import api
    from controller.closed_loop import LoopDiverged
    from controller.plant import make_plant
    from controller.simulate import SensorModel
    from loop.realtime import PlantScenePublisher, RealtimeConfig, run_realtime
    from stvision.feedback_client import FeedbackReceiver

    ctrl = api.create(args.controller)  # UserError listing the registered ones
    plant = make_plant(
        args.specimen,
        1.0 / args.rate_hz,
        mass_factor=args.mass_factor,
        gain_factor=args.gain_factor,
    )
    stroke = plant.hydraulic.stroke_mm
    motion = _motion(args, stroke)
    sensor = SensorModel() if args.noise == "vision" else SensorModel.perfect()
    cfg = RealtimeConfig(
        timeout_s=args.timeout_ms * 1e-3,
        fade_s=args.fade_ms * 1e-3,
        progress_every_s=args.progress,
        spin_s=args.spin_us * 1e-6,
        wait_first_s=args.wait,
        stroke_mm=stroke,
    )
    if not logging.getLogger().isEnabledFor(logging.INFO):
        # the events are printed below with their time; avoid saying each one twice
        logging.getLogger("stvision.feedback_client").setLevel(logging.ERROR)
    rx_kw = receiver_options(args)  # sender, sessions, CRC, HMAC, plausibility limits
    with FeedbackReceiver(args.listen, **rx_kw) as rx:
        host, port = rx.address
        _print_header(args, ctrl, motion, f"udp://{host}:{port}")
        scene = None
        if args.loopback_scene:
            dest = f"udp://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{port}"
            scene = PlantScenePublisher(
                dest, fps=args.loopback_fps, sensor=SensorModel(), key=rx_kw["key"]
            ).start()
        try:
            res = run_realtime(
                ctrl,
                plant,
                motion,
                rx,
                sensor=sensor,
                specimen=args.specimen,
                config=cfg,
                scene=scene,
                on_progress=_progress,
                on_event=_on_event,
            )
        finally:
            if scene is not None:
                scene.close()
    _print_summary(res)
    print(f"stream: {rx.stats.sessions} session(s); {rx.stats.rejected_text()}")
    if args.output:
        from stvision.outputs import StagedDir

        out = Path(args.output)
        with StagedDir(out) as stage:  # moved into OUT once every file is complete
            res.write(stage.staging, plot=not args.no_plot)
        print(f"wrote {out}")
    if res.diverged:
        raise LoopDiverged(f"{res.sim.controller}: {res.ended_by}; the loop was stopped")
    return 130 if res.ended_by == "interrupt" else 0
