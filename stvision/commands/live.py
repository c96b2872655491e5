"""`stvision live`: camera (or file, or synthetic camera) to the UDP feedback stream."""

from __future__ import annotations

import argparse
from pathlib import Path

from stvision.cli_options import deprecated_alias
from stvision.outputs import add_force_argument
from stvision.validate import arg_float, arg_int

HELP = "live camera to UDP feedback stream (and an MCAP recording)"
DESCRIPTION = (
    "Track every target in every frame as it arrives, estimate its state online, predict "
    "it to the moment of sending, and publish one datagram per frame (layout: "
    "stvision/stvision_feedback.h) to --publish (loopback by default). SRC: a camera index "
    "or device path, a stream URL, a video file (--realtime paces it at its frame rate), "
    "or 'synthetic' (the renderer as a live camera). Stops when the source ends, after "
    "--duration-s, or on Ctrl-C, SIGTERM or SIGHUP; the last datagrams are flagged end-of-stream "
    "and the recording is finalised. Each run is a new session (a random id in the header). "
    "An existing --record file needs --force."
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
        "--camera",
        type=Path,
        default=None,
        help="camera file (required unless --source synthetic)",
        metavar="CAMERA.yaml",
    )
    parser.add_argument(
        "--targets",
        type=Path,
        default=None,
        help="targets file (required unless --source synthetic)",
        metavar="TARGETS.yaml",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="pace a video file at its frame rate, as a camera would",
    )
    parser.add_argument(
        "--duration-s",
        dest="duration",
        type=arg_float(0, 1e7, lo_open=True, unit="s"),
        default=None,
        metavar="S",
        help="stop after S seconds",
    )
    deprecated_alias(parser, "--duration", "--duration-s")
    parser.add_argument(
        "--max-frames", type=arg_int(1), default=None, metavar="N", help="stop after N frames"
    )
    parser.add_argument(
        "--fps",
        type=arg_float(0, 10_000, lo_open=True, unit="frames/s"),
        default=None,
        help="frame rate (synthetic camera: default 240; files: override)",
        metavar="FPS",
    )
    parser.add_argument(
        "--exposure-ms",
        type=arg_float(0, 10_000, unit="ms"),
        default=None,
        metavar="MS",
        help="exposure time of a video file's frames: t_s is shifted to mid-exposure (default: "
        "the camera file's exposure_s; see 'stvision extract --help')",
    )
    parser.add_argument(
        "--refine",
        action="store_true",
        help="edge-fit tag corner refinement (more accurate, ~2 ms/tag slower)",
    )
    parser.add_argument(
        "--synthetic-frames",
        type=arg_int(8, 10_000),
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
        help="also record to MCAP (written as RUN.mcap.part, renamed when complete; after a "
        "crash 'stvision recover RUN.mcap.part -o RUN.mcap'); a failing recording (disk full) "
        "is disabled and reported, the feed goes on",
    )
    parser.add_argument(
        "--mcap-images",
        type=arg_float(0, 1000, unit="frames/s"),
        default=0.0,
        metavar="RATE",
        help="also record RATE frames per second as JPEG (foxglove.CompressedImage) with the "
        "tracked targets drawn (foxglove.ImageAnnotations), to see in Foxglove whether tracking "
        "was right; encoded in a thread of its own (0: none)",
    )
    parser.add_argument(
        "--foxglove",
        default=None,
        metavar="[HOST:]PORT",
        help="serve the recording's channels live over the Foxglove WebSocket protocol "
        "(foxglove-sdk: pip install 'stvision[foxglove]'); HOST defaults to 127.0.0.1 "
        "(loopback only); open ws://HOST:PORT in Foxglove",
    )
    parser.add_argument(
        "--foxglove-images",
        type=arg_float(0, 1000, unit="frames/s"),
        default=2.0,
        metavar="RATE",
        help="frames per second of the live view's image channel (0: none)",
    )
    parser.add_argument(
        "--key-file",
        type=Path,
        default=None,
        metavar="KEY",
        help="shared key file: sign every datagram with HMAC-SHA256 (receivers given the same "
        "--key-file accept nothing else)",
    )
    add_force_argument(parser)


def _estimator_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--coast-s",
        dest="coast",
        type=arg_float(0, 10, unit="s"),
        default=0.05,
        metavar="S",
        help="publish a lost target as valid (predicted) for at most S s",
    )
    deprecated_alias(parser, "--coast", "--coast-s")
    parser.add_argument(
        "--no-predict",
        action="store_true",
        help="publish states at mid-exposure time instead of the send time",
    )
    parser.add_argument(
        "--latency-offset-s",
        dest="latency_offset",
        type=arg_float(0, 10, unit="s"),
        default=0.0,
        metavar="S",
        help="known camera delay from mid-exposure to frame arrival",
    )
    deprecated_alias(parser, "--latency-offset", "--latency-offset-s")
    parser.add_argument(
        "--camera-motion",
        choices=("auto", "on", "off"),
        default="auto",
        help="compensate the camera's own motion measured from the references, frame by "
        "frame: auto (when significant), on (always), off (measure and report only)",
    )
    parser.add_argument(
        "--bandwidth",
        type=arg_float(0, 5000, lo_open=True, unit="Hz"),
        default=None,
        metavar="HZ",
        help="online estimator bandwidth (default: frame rate / 6)",
    )


def _open(args: argparse.Namespace):
    from stvision.errors import InputError

    if args.source == "synthetic":
        from stvision.synth.sources import periodic_synthetic_clip, synthetic_camera
        from stvision.validate import check_memory

        fps = args.fps if args.fps is not None else 240.0
        if args.synthetic_frames < 8:
            raise InputError("--synthetic-frames must be at least 8")
        try:
            w, h = (int(v) for v in args.synthetic_size.lower().split("x"))
        except ValueError:
            raise InputError(f"--synthetic-size {args.synthetic_size!r}: expected WxH") from None
        if w < 320 or h < 240 or w > 8192 or h > 8192:
            raise InputError("--synthetic-size must be 320x240 .. 8192x8192")
        # the clip is kept in memory (8-bit grey) and rendered at 4 bytes per pixel
        check_memory(
            f"a synthetic camera clip of {args.synthetic_frames} frames of {w}x{h}",
            (args.synthetic_frames + 4) * w * h * 1.0 + 16.0 * w * h,
            hint="use fewer --synthetic-frames or a smaller --synthetic-size",
        )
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
    from stvision.sources import PacingStats, open_source, paced, stamped
    from stvision.targets import load_targets

    targets = load_targets(args.targets)
    camera = CameraModel.load(args.camera) if args.camera else None
    if camera is None and targets.reference is not None:
        raise InputError("--camera is required with a reference tag in the targets file")
    from stvision.sources import exposure_shift

    shift = exposure_shift(camera, args.exposure_ms, camera_path=str(args.camera))
    src = open_source(args.source, fps=args.fps, grey=True, t_offset_s=shift.shift_s)
    pacing = PacingStats() if args.realtime else None
    frames = paced(src, stats=pacing) if args.realtime else stamped(src)
    fps = getattr(src, "fps", None) or args.fps
    return _Closing(frames, src, pacing), camera, targets, str(args.source), fps


def _estimator_options(args: argparse.Namespace, fps: float | None) -> dict[str, float]:
    """The online estimator's rate and bandwidth; a bandwidth at or above half the frame rate
    (the Nyquist frequency of the measurements) is refused."""
    from stvision.errors import InputError

    est: dict[str, float] = {}
    if fps:
        est["rate_hz"] = float(fps)
    if args.bandwidth is not None and fps and not args.bandwidth < fps / 2:
        raise InputError(
            f"--bandwidth {args.bandwidth:g} Hz must be below half the frame rate "
            f"({fps:g} frames/s: {fps / 2:g} Hz)"
        )
    if args.bandwidth or fps:
        est["bandwidth_hz"] = float(args.bandwidth or fps / 6.0)
    return est


class _NothingTracked:
    """``on_frame`` callback: warns once when no target has been valid for the first
    ``max(60 frames, 2 s)`` (a source that shows no target: wrong camera, covered lens,
    noise), and at the end of a run in which none ever was."""

    def __init__(self, fps: float | None) -> None:
        self.after = max(60, int(2 * fps)) if fps else 60
        self.frames = 0
        self.valid_seen = False
        self.warned = False

    def __call__(self, fb) -> None:
        self.frames += 1
        if not self.valid_seen and any(st.valid for st in fb.states.values()):
            self.valid_seen = True
        if not self.valid_seen and not self.warned and self.frames >= self.after:
            self.warned = True
            _warn(
                f"no target tracked in the first {self.frames} frames: nothing valid is "
                "published (is the camera on the targets, is the image lit and sharp?)"
            )

    def report(self, frames: int) -> None:
        if frames and not self.valid_seen and not self.warned:
            _warn(f"no target tracked in any of the {frames} frames: nothing valid was published")


def _warn(text: str) -> None:
    import sys

    print(f"stvision live: warning: {text}", file=sys.stderr, flush=True)


class _Closing:
    """The frames of a source, closing it; ``pacing`` tells run_live decoding apart from
    pacing waits."""

    def __init__(self, it, src, pacing=None) -> None:
        self._it, self._src = it, src
        self.pacing = pacing

    def __iter__(self):
        return iter(self._it)

    def close(self) -> None:
        self._src.close()


def run(args: argparse.Namespace) -> int:
    import sys

    from stvision.errors import InputError
    from stvision.live import run_live
    from stvision.pipeline.live import live_tracker_options
    from stvision.protocol import parse_udp_url
    from stvision.track import make_tracker

    parse_udp_url(args.publish)  # fail early on a bad address
    if args.duration is not None and args.duration <= 0:
        raise InputError("--duration-s must be positive")
    key = None
    if args.key_file is not None:
        from stvision.protocol import load_key

        key = load_key(args.key_file)
    if args.record is not None:
        from stvision.outputs import check_outputs

        ins = [args.camera, args.targets, args.key_file]
        if args.source != "synthetic":
            ins.append(args.source)
        check_outputs({"--record": args.record}, inputs=ins, force=args.force)
    if args.mcap_images < 0 or args.foxglove_images < 0:
        raise InputError("--mcap-images and --foxglove-images must be >= 0 (frames/s)")
    if args.mcap_images and args.record is None:
        raise InputError("--mcap-images needs --record RUN.mcap")
    view_addr = None
    if args.foxglove is not None:
        from stvision.sinks.foxglove_ws import _import_foxglove, parse_host_port

        view_addr = parse_host_port(args.foxglove)
        _import_foxglove()  # a missing optional package is said before anything starts
    source, camera, targets, name, fps = _open(args)
    tracker = make_tracker(
        targets, camera=camera, refine=bool(args.refine), **live_tracker_options(targets)
    )
    extra = []
    if view_addr is not None:
        from stvision.sinks.foxglove_ws import FoxgloveLive

        names = [t.name for t in targets.targets]
        extra.append(
            FoxgloveLive(
                names, host=view_addr[0], port=view_addr[1], images_hz=args.foxglove_images
            )
        )
    print(
        f"{name} -> {args.publish}"
        + (f", recording {args.record}" if args.record else "")
        + (f", live view {extra[0].url} (open it in Foxglove)" if extra else ""),
        file=sys.stderr,
        flush=True,
    )
    est = _estimator_options(args, fps)
    watch = _NothingTracked(fps)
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
            key=key,
            on_frame=watch,
            extra_sinks=extra,
            record_images_hz=args.mcap_images,
            record_positions=True,
            camera_motion=args.camera_motion,
        )
    except (OSError, RuntimeError) as exc:
        raise InputError(f"the source failed: {exc} (what was measured is kept)") from None
    print(rep.text())
    watch.report(rep.frames)
    if rep.sink_errors:
        from stvision.outputs import OutputError

        raise OutputError("; ".join(rep.sink_errors))
    return 130 if rep.ended_by == "interrupt" else 0
