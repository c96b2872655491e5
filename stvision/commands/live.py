"""`stvision live`: camera (or file, or synthetic camera) to the UDP feedback stream."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "live camera to UDP feedback stream (and an MCAP recording)"
DESCRIPTION = (
    "Track every target in every frame as it arrives, estimate its state online, predict "
    "it to the moment of sending, and publish one datagram per frame (layout: "
    "stvision/stvision_feedback.h) to --publish (loopback by default). SRC: a camera index "
    "or device path, a stream URL, a video file (--realtime paces it at its frame rate), "
    "or 'synthetic' (the renderer as a live camera). Stops when the source ends, after "
    "--duration, or on Ctrl-C; the last datagrams are flagged end-of-stream."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _source_arguments(parser)
    _output_arguments(parser)
    _estimator_arguments(parser)


def _source_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--source",
        required=True,
        metavar="SRC",
        help="camera index/device, stream URL, video file, or 'synthetic'",
    )
    parser.add_argument(
        "--camera", type=Path, default=None, help="camera file (required unless --source synthetic)"
    )
    parser.add_argument(
        "--targets",
        type=Path,
        default=None,
        help="targets file (required unless --source synthetic)",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="pace a video file at its frame rate, as a camera would",
    )
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S seconds"
    )
    parser.add_argument("--max-frames", type=int, default=None, metavar="N")
    parser.add_argument(
        "--fps",
        type=float,
        default=None,
        help="frame rate (synthetic camera: default 240; files: override)",
    )
    parser.add_argument(
        "--refine",
        action="store_true",
        help="edge-fit tag corner refinement (more accurate, ~2 ms/tag slower)",
    )
    parser.add_argument(
        "--synthetic-frames",
        type=int,
        default=120,
        metavar="N",
        help="length of the rendered loop of the synthetic camera",
    )
    parser.add_argument(
        "--synthetic-size", default="1280x720", metavar="WxH", help="synthetic camera image size"
    )


def _output_arguments(parser: argparse.ArgumentParser) -> None:
    from stvision.sinks.udp import DEFAULT_URL

    parser.add_argument(
        "--publish",
        default=DEFAULT_URL,
        metavar="udp://HOST:PORT",
        help="where to send the datagrams",
    )
    parser.add_argument(
        "--bind",
        default=None,
        metavar="HOST[:PORT]",
        help="source address to send from (default: chosen by the route)",
    )
    parser.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="RUN.mcap",
        help="also record to MCAP (crash-tolerant; see 'stvision recover')",
    )


def _estimator_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--coast",
        type=float,
        default=0.05,
        metavar="S",
        help="publish a lost target as valid (predicted) for at most S s",
    )
    parser.add_argument(
        "--no-predict",
        action="store_true",
        help="publish states at mid-exposure time instead of the send time",
    )
    parser.add_argument(
        "--latency-offset",
        type=float,
        default=0.0,
        metavar="S",
        help="known camera delay from mid-exposure to frame arrival",
    )
    parser.add_argument(
        "--bandwidth",
        type=float,
        default=None,
        metavar="HZ",
        help="online estimator bandwidth (default: frame rate / 6)",
    )


def _open(args: argparse.Namespace):
    from stvision.errors import InputError

    if args.source == "synthetic":
        from stvision.synth.sources import periodic_synthetic_clip, synthetic_camera

        fps = args.fps or 240.0
        if args.synthetic_frames < 8:
            raise InputError("--synthetic-frames must be at least 8")
        try:
            w, h = (int(v) for v in args.synthetic_size.lower().split("x"))
        except ValueError:
            raise InputError(f"--synthetic-size {args.synthetic_size!r}: expected WxH") from None
        if w < 320 or h < 240:
            raise InputError("--synthetic-size must be at least 320x240")
        images, camera, targets, _ = periodic_synthetic_clip(
            fps=fps, cycle_frames=args.synthetic_frames, width=w, height=h, amplitude_mm=5.0
        )
        if args.camera is not None or args.targets is not None:
            from stvision.camera import CameraModel
            from stvision.targets import load_targets

            camera = CameraModel.load(args.camera) if args.camera else camera
            targets = load_targets(args.targets) if args.targets else targets
        return synthetic_camera(images, fps), camera, targets, "synthetic camera", fps
    if args.targets is None:
        raise InputError("--targets is required (except with --source synthetic)")
    from stvision.camera import CameraModel
    from stvision.sources import open_source, paced, stamped
    from stvision.targets import load_targets

    targets = load_targets(args.targets)
    camera = CameraModel.load(args.camera) if args.camera else None
    if camera is None and targets.reference is not None:
        raise InputError("--camera is required with a reference tag in the targets file")
    src = open_source(args.source, fps=args.fps, grey=True)
    frames = paced(src) if args.realtime else stamped(src)
    fps = getattr(src, "fps", None) or args.fps
    return _Closing(frames, src), camera, targets, str(args.source), fps


class _Closing:
    def __init__(self, it, src) -> None:
        self._it, self._src = it, src

    def __iter__(self):
        return iter(self._it)

    def close(self) -> None:
        self._src.close()


def run(args: argparse.Namespace) -> int:
    import sys

    from stvision.errors import InputError
    from stvision.live import run_live
    from stvision.protocol import parse_udp_url
    from stvision.track import make_tracker

    parse_udp_url(args.publish)  # fail early on a bad address
    if args.duration is not None and args.duration <= 0:
        raise InputError("--duration must be positive")
    source, camera, targets, name, fps = _open(args)
    tracker = make_tracker(targets, camera=camera, refine=bool(args.refine))
    print(
        f"{name} -> {args.publish}" + (f", recording {args.record}" if args.record else ""),
        file=sys.stderr,
        flush=True,
    )
    est: dict[str, float] = {}
    if fps:
        est["rate_hz"] = float(fps)
    if args.bandwidth or fps:
        est["bandwidth_hz"] = float(args.bandwidth or fps / 6.0)
    try:
        rep = run_live(
            source,
            tracker,
            targets,
            camera,
            publish=args.publish,
            record=str(args.record) if args.record else None,
            duration_s=args.duration,
            max_frames=args.max_frames,
            predict=not args.no_predict,
            coast_s=args.coast,
            capture_offset_s=args.latency_offset,
            bind=args.bind,
            estimator_kwargs=est,
        )
    except (OSError, RuntimeError) as exc:
        raise InputError(f"the source failed: {exc} (what was measured is kept)") from None
    print(rep.text())
    return 130 if rep.ended_by == "interrupt" else 0
