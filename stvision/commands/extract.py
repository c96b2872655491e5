"""`stvision extract`: per-target displacement (mm) from a video, image sequence or camera."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Any

from stvision.cli_options import deprecated_alias
from stvision.errors import UserError
from stvision.outputs import OutputError, add_force_argument
from stvision.validate import arg_float, arg_int

HELP = "extract per-target displacement (mm) time histories from videos"
DESCRIPTION = """\
Track every target of the targets file in each frame, map it to millimetres in the reference
tag's plane (or with scale_mm_per_px), estimate velocity and acceleration with a zero-lag
smoother, and write one CSV row per frame and target:
frame,time_s,target,x_mm,y_mm,vx_mm_s,vy_mm_s,ax_mm_s2,ay_mm_s2,valid (and with --std their
standard deviations). Each target axis is checked against its data; one that fails is named
in the summary and keeps its measured positions; valid=1 means measured (or bridged) and
consistent with the data.
Displacement is relative to each target's first valid position, or to its mean over --rest-s.
The reference targets are included (their displacement is a camera-stability check) unless
--no-reference. Every reference (role: reference) measures the camera's own motion frame by
frame; when it is significant it is compensated (--camera-motion), reported in the summary and
the MCAP metadata, and written per frame to <output>.camera_motion.csv.
Several videos: --out-dir DIR (one DIR/<video>.csv each) and --jobs N.
Ctrl-C, SIGTERM and SIGHUP write what was measured so far (exit status 130, 143, 129).
Outputs: an output that is an input, or two outputs naming one file, is refused; an
existing output needs --force; every file is written to a temporary name and renamed into
place only when complete (a failed write leaves no partial file and an earlier one intact)."""

__all__ = [
    "HELP",
    "DESCRIPTION",
    "TRACK_MODES",
    "add_arguments",
    "run",
    "parse_rest",
    "extract_one",
]

#: ``--track`` choice -> tag tracker mode (:func:`stvision.track.make_tracker`)
TRACK_MODES = {"ecc": "ecc", "roi": "detect", "detect": "full"}

log = logging.getLogger(__name__)


def parse_rest(text: str | None) -> tuple[float, float] | None:
    """Parse ``T0:T1`` (seconds) into a tuple; None stays None.

    Raises
    ------
    UserError
        On a malformed or empty window.
    """
    if text is None:
        return None
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise UserError(f"--rest-s must be T0:T1 in seconds (e.g. 0:1.5), got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise UserError(f"--rest-s window must be finite seconds, got {text!r}")
    if not b > a:
        raise UserError(f"--rest-s window must have T1 > T0, got {text!r}")
    return (a, b)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "videos",
        nargs="+",
        metavar="VIDEO",
        help="video file(s); also an image folder or glob (needs --fps), or a camera index",
    )
    parser.add_argument("--camera", metavar="YAML", help="camera file (OpenCV or ROS YAML)")
    parser.add_argument("--targets", metavar="YAML", required=True, help="targets file")
    parser.add_argument("-o", "--output", metavar="CSV", help="result CSV (one video)")
    parser.add_argument(
        "--mcap",
        nargs="?",
        const="",
        default=None,
        metavar="MCAP",
        help="also write an MCAP recording (with --out-dir: a switch, DIR/<video>.mcap)",
    )
    parser.add_argument(
        "--plot",
        nargs="?",
        const="",
        default=None,
        metavar="PNG",
        help="also plot the time histories (with --out-dir: a switch, DIR/<video>.png)",
    )
    parser.add_argument(
        "--mcap-images",
        type=arg_float(0, 1000, unit="frames/s"),
        default=0.0,
        metavar="RATE",
        help="with --mcap: also record RATE frames per second of the video as JPEG "
        "(foxglove.CompressedImage) with the tracked targets drawn (foxglove.ImageAnnotations), "
        "to see in Foxglove whether tracking was right (0: none; needs --jobs 1)",
    )
    parser.add_argument(
        "--fps",
        type=arg_float(0, 1e7, lo_open=True, unit="frames/s"),
        help="frame rate: overrides container time stamps",
        metavar="FPS",
    )
    parser.add_argument(
        "--exposure-ms",
        type=arg_float(0, 10_000, unit="ms"),
        default=None,
        metavar="MS",
        help="exposure time: time_s is shifted to mid-exposure (stamps taken at the start of "
        "each exposure unless the camera file's timestamp_at says otherwise); default: the "
        "camera file's exposure_s, else the stamps are taken as mid-exposure",
    )
    parser.add_argument(
        "--rest-s",
        dest="rest",
        metavar="T0:T1",
        help="rest window (s): displacement relative to its mean",
    )
    deprecated_alias(parser, "--rest", "--rest-s")
    parser.add_argument(
        "--out-dir",
        metavar="DIR",
        help="one result per video in DIR, with DIR/manifest.json: a re-run skips the videos "
        "done and retries the others",
    )
    parser.add_argument(
        "--cluster",
        metavar="tcp://HOST:PORT",
        help="with --out-dir: run the videos on this Dask scheduler's workers (needs the "
        "'distributed' package; the workers must see the files at the same paths; see "
        "docs/campaigns.md)",
    )
    parser.add_argument(
        "--cluster-timeout-s",
        type=arg_float(0, 3600, lo_open=True, unit="s"),
        default=10.0,
        metavar="S",
        help="how long to wait for the --cluster scheduler to answer",
    )
    parser.add_argument(
        "--jobs",
        type=arg_int(1, 256),
        default=1,
        metavar="N",
        help="parallel processes: several videos at once, or one long video split into N "
        "segments (seekable files, >= 240 frames per segment)",
    )
    parser.add_argument(
        "--no-reference", action="store_true", help="leave the reference targets out of outputs"
    )
    parser.add_argument(
        "--camera-motion",
        choices=("auto", "on", "off"),
        default="auto",
        help="compensate the camera's own motion measured from the references: auto (when "
        "significant), on (always), off (measure and report only)",
    )
    parser.add_argument(
        "--positions",
        choices=("smoothed", "measured"),
        default="smoothed",
        help="report the smoother's zero-lag positions or the raw measured ones",
    )
    parser.add_argument(
        "--no-estimate",
        action="store_true",
        help="skip the estimator (velocity and acceleration left empty)",
    )
    parser.add_argument(
        "--std",
        action="store_true",
        help="also write standard-deviation columns (x_std_mm, y_std_mm, vx_std_mm_s, "
        "vy_std_mm_s, ax_std_mm_s2, ay_std_mm_s2) after valid",
    )
    parser.add_argument(
        "--track",
        choices=tuple(TRACK_MODES),
        default="ecc",
        help="how tags are followed: ecc (align each tag's image in a window around its "
        "prediction; default), roi (detect each tag in that window), detect (detect every tag "
        "in the whole frame, every frame: for footage where tracking cannot help)",
    )
    parser.add_argument("--max-frames", type=arg_int(1), metavar="N", help="stop after N frames")
    parser.add_argument(
        "--no-progress", action="store_true", help="no progress bar (shown on a terminal)"
    )
    add_force_argument(parser)
    parser.add_argument(
        "--check-s",
        dest="check_seconds",
        type=arg_float(0, 1e6, unit="s"),
        default=2.0,
        metavar="S",
        help="a target not seen within the first S seconds is an error",
    )
    deprecated_alias(parser, "--check-seconds", "--check-s")


def _outputs(video: str, args: Any, multi: bool) -> dict[str, Path | None]:
    if multi:
        stem = Path(video.rstrip("/")).stem or "video"
        d = Path(args.out_dir)
        return {
            "csv": d / f"{stem}.csv",
            "mcap": d / f"{stem}.mcap" if args.mcap is not None else None,
            "plot": d / f"{stem}.png" if args.plot is not None else None,
        }
    out = Path(args.output)
    return {
        "csv": out,
        "mcap": (Path(args.mcap) if args.mcap else out.with_suffix(".mcap"))
        if args.mcap is not None
        else None,
        "plot": (Path(args.plot) if args.plot else out.with_suffix(".png"))
        if args.plot is not None
        else None,
    }


def check_extract_outputs(
    videos: list[str],
    outputs: dict[str, Path | None],
    *,
    targets: str | None,
    camera: str | None,
    force: bool,
) -> None:
    """Refuse, before any work, outputs that are inputs, name one file twice, exist
    without ``--force`` or cannot be written (:func:`stvision.outputs.check_outputs`).

    Raises
    ------
    OutputError
        Naming the option and the file.
    """
    from stvision.outputs import check_outputs
    from stvision.sinks.plot import check_format

    csv_path = outputs.get("csv")
    opts = {
        "-o": csv_path,
        "--mcap": outputs.get("mcap"),
        "--plot": outputs.get("plot"),
        # written when the references measure the camera's motion (_write_camera)
        "-o (camera motion)": None if csv_path is None else camera_motion_path(csv_path),
    }
    check_outputs(opts, inputs=[*videos, targets, camera], force=force)
    if outputs.get("plot") is not None:
        check_format(outputs["plot"])


def _mcap_sink(path: Path, result: Any, camera: Any, config: Any, images: Any = None) -> Any:
    from stvision.recording import mcap_metadata
    from stvision.sinks.mcap import McapSink

    meta = mcap_metadata(config, camera, geometry=result.metadata)
    meta["estimator"] = result.estimator_metadata()  # the self-checks per target axis
    sink = McapSink(path, result.names, metadata=meta, positions=True)
    if images is not None:
        sink.attach_images(images)
    return sink


class _Tapped:
    """A source whose frames are offered to a :class:`~stvision.sinks.images.FrameImages`
    (spooled until the recording writes their frame) as they pass."""

    def __init__(self, source: Any, images: Any) -> None:
        self.source, self.images = source, images

    @property
    def problems(self) -> list[str]:
        return list(getattr(self.source, "problems", []) or [])

    def __iter__(self) -> Any:
        for frame in self.source:
            self.images.offer(frame)
            yield frame


def extract_one(
    video: str,
    *,
    targets: str,
    camera: str | None,
    outputs: dict[str, Path | None],
    fps: float | None = None,
    rest: tuple[float, float] | None = None,
    include_reference: bool = True,
    positions: str = "smoothed",
    estimate: bool = True,
    max_frames: int | None = None,
    check_seconds: float = 2.0,
    progress: bool = False,
    jobs: int = 1,
    std: bool = False,
    force: bool = False,
    track: str = "ecc",
    exposure_ms: float | None = None,
    mcap_images_hz: float = 0.0,
    camera_motion: str = "auto",
) -> tuple[str, int]:
    """Extract one video; returns ``(summary text, exit status)`` (130 when interrupted).

    Outputs are checked before any work (``force``: existing ones may be replaced) and
    written under temporary names renamed into place once complete (:mod:`stvision.outputs`).
    ``track`` is a ``--track`` choice (:data:`TRACK_MODES`).

    Raises
    ------
    UserError
        On bad input (one-line message).
    """
    from stvision.camera import CameraModel
    from stvision.pipeline import ExtractOptions, run_offline
    from stvision.sinks.csv import CsvSink
    from stvision.sinks.plot import PlotSink
    from stvision.sources import exposure_shift, open_source
    from stvision.targets import load_targets

    config = load_targets(targets)
    cam = CameraModel.load(camera) if camera else None
    # time_s at mid-exposure: the shift from the exposure (--exposure-ms or the camera file)
    exposure = exposure_shift(cam, exposure_ms, camera_path=str(camera))
    if cam is None and config.reference is not None:
        raise UserError(
            f"{targets} has a reference tag: give --camera (or use scale_mm_per_px without a "
            "reference)"
        )
    # without --camera, stvision.geometry warns that distortion is ignored
    if cam is not None and config.reference is None:
        log.info("no reference tag: using scale_mm_per_px on undistorted pixels")
    check_extract_outputs([video], outputs, targets=targets, camera=camera, force=force)
    from stvision.track import make_tracker

    opts = ExtractOptions(
        rest=rest,
        check_seen_s=check_seconds,
        include_reference=include_reference,
        estimate=estimate,
        positions=positions,
        max_frames=max_frames,
        camera_motion=camera_motion,
    )

    images = None
    if mcap_images_hz and outputs.get("mcap") is not None:
        if jobs > 1:
            raise UserError("--mcap-images needs --jobs 1 (frames are imaged as they are read)")
        from stvision.sinks.images import FrameImages

        images = FrameImages(mcap_images_hz, config.names, [], spool=True)

    def make_sinks(result: Any) -> list[Any]:
        sinks: list[Any] = []
        try:
            sinks.append(CsvSink(outputs["csv"], result.names, std=std))
            if outputs.get("mcap") is not None:
                sinks.append(_mcap_sink(outputs["mcap"], result, cam, config, images))
            if outputs.get("plot") is not None:
                ref = config.reference.name if config.reference is not None else None
                sinks.append(
                    PlotSink(outputs["plot"], result.names, title=Path(video).name, reference=ref)
                )
        except BaseException:
            for s in sinks:
                s.abort()
            raise
        return sinks

    topts = {"mode": TRACK_MODES[track]}
    if jobs > 1 and Path(video).is_file():
        text, code = _extract_segments(
            video, config, cam, opts, make_sinks, outputs, fps, jobs, progress, topts,
            exposure.shift_s,
        )  # fmt: skip
        return text + "\n  " + exposure.note(), code
    with open_source(video, fps=fps, grey=True, t_offset_s=exposure.shift_s) as src:
        tracker = make_tracker(config, camera=cam, **topts)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=src.frame_count,
                unit="fr",
                desc=src.name,
                dynamic_ncols=True,
                leave=False,
                file=sys.stderr,
            )
        try:
            result = run_offline(
                src if images is None else _Tapped(src, images),
                tracker,
                config,
                cam,
                options=opts,
                sinks=make_sinks,
                progress=bar.update if bar is not None else None,
                source_name=src.name,
            )
        finally:
            if bar is not None:
                bar.close()
            if images is not None:
                images.discard()
    text = result.summary_text()
    if images is not None:
        text += f"\n  MCAP images: {images.emitted} frames at {mcap_images_hz:g} per second"
    written = ", ".join(str(p) for p in [*outputs.values(), _write_camera(result, outputs)] if p)
    text += f"\n  {exposure.note()}\n  wrote {written}"
    return text, (130 if result.interrupted else 0)


def camera_motion_path(csv_path: Path) -> Path:
    """``<csv stem>.camera_motion.csv`` beside the result CSV."""
    return csv_path.with_name(csv_path.stem + ".camera_motion.csv")


def _write_camera(result: Any, outputs: dict[str, Path | None]) -> Path | None:
    """``<csv stem>.camera_motion.csv`` beside the result: the camera's measured motion."""
    cm = getattr(result, "camera_motion", None)
    csv_path = outputs.get("csv")
    if cm is None or csv_path is None:
        return None
    path = camera_motion_path(csv_path)
    cm.write_csv(path, result.frame)
    return path


def _extract_segments(
    video: str,
    config: Any,
    cam: Any,
    opts: Any,
    make_sinks: Any,
    outputs: dict[str, Path | None],
    fps: float | None,
    jobs: int,
    progress: bool,
    tracker_options: dict[str, Any],
    t_offset_s: float = 0.0,
) -> tuple[str, int]:
    """One video split into ``jobs`` segments tracked in parallel processes."""
    from stvision.pipeline import run_offline_segments
    from stvision.sources import VideoSource

    bar = None
    if progress:
        from tqdm import tqdm

        with VideoSource(video, fps) as probe:
            total = probe.frame_count
        bar = tqdm(total=total, unit="fr", desc=Path(video).name, leave=False, file=sys.stderr)
    try:
        result = run_offline_segments(
            video,
            config,
            cam,
            jobs=jobs,
            fps=fps,
            options=opts,
            sinks=make_sinks,
            progress=bar.update if bar is not None else None,
            tracker_options=tracker_options,
            t_offset_s=t_offset_s,
        )
    finally:
        if bar is not None:
            bar.close()
    text = result.summary_text()
    text += "\n  wrote " + ", ".join(
        str(p) for p in [*outputs.values(), _write_camera(result, outputs)] if p
    )
    return text, (130 if result.interrupted else 0)


def _worker(video: str, kwargs: dict[str, Any]) -> tuple[str, int, str]:
    import signal

    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:  # pragma: no cover
        pass
    import threading

    if threading.current_thread() is threading.main_thread():  # (a Dask worker's thread)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        text, code = extract_one(video, **kwargs)
        return video, code, text
    except UserError as exc:
        return video, exc.exit_code, f"error: {exc}"
    except KeyboardInterrupt:
        return video, 130, "interrupted"


def run(args: argparse.Namespace) -> int:
    rest = parse_rest(args.rest)
    videos = list(args.videos)
    multi = args.out_dir is not None
    if not multi:
        if len(videos) > 1:
            raise UserError("several videos need --out-dir DIR (one result per video)")
        if args.cluster:
            raise UserError("--cluster needs --out-dir DIR (the campaign's folder)")
        if not args.output:
            raise UserError("give -o result.csv (or --out-dir DIR)")
    else:
        if args.output:
            raise UserError("-o and --out-dir exclude each other")
        if args.cluster and args.mcap_images:
            raise UserError("--mcap-images needs --jobs 1 without --cluster")
        if args.mcap or args.plot:
            raise UserError("with --out-dir, --mcap and --plot are switches (no file name)")
        if Path(args.out_dir).exists() and not Path(args.out_dir).is_dir():
            raise OutputError(f"--out-dir {args.out_dir}: exists and is not a folder")
        try:
            Path(args.out_dir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(
                f"--out-dir {args.out_dir}: cannot create it ({exc.strerror})"
            ) from None  # noqa: E501
        stems = [Path(v.rstrip("/")).stem for v in videos]
        dup = {s for s in stems if stems.count(s) > 1}
        if dup:
            raise UserError(f"videos with the same name would overwrite each other: {sorted(dup)}")
    if args.mcap_images and args.mcap is None:
        raise UserError("--mcap-images needs --mcap")
    kwargs = dict(
        targets=args.targets,
        camera=args.camera,
        fps=args.fps,
        rest=rest,
        include_reference=not args.no_reference,
        positions=args.positions,
        estimate=not args.no_estimate,
        max_frames=args.max_frames,
        check_seconds=args.check_seconds,
        std=args.std,
        force=args.force,
        track=args.track,
        exposure_ms=args.exposure_ms,
        mcap_images_hz=args.mcap_images,
        camera_motion=args.camera_motion,
    )
    tty = sys.stderr.isatty() and not args.no_progress
    if not multi:
        outs = _outputs(videos[0], args, multi)
        check_extract_outputs(
            videos, outs, targets=args.targets, camera=args.camera, force=args.force
        )
        # one video: --jobs N splits it into N segments tracked in parallel
        text, code = extract_one(videos[0], outputs=outs, progress=tty, jobs=args.jobs, **kwargs)
        print(text)
        return code
    from stvision.commands._campaign import run_campaign

    return run_campaign(args, videos, kwargs, tty)
