"""`stvision extract`: per-target displacement (mm) from a video, image sequence or camera."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path
from typing import Any

from stvision.errors import InputError, UserError

HELP = "extract per-target displacement (mm) time histories from videos"
DESCRIPTION = """\
Track every target of the targets file in each frame, map it to millimetres in the reference
tag's plane (or with scale_mm_per_px), estimate velocity and acceleration with a zero-lag
smoother, and write one CSV row per frame and target:
frame,time_s,target,x_mm,y_mm,vx_mm_s,vy_mm_s,ax_mm_s2,ay_mm_s2,valid (and with --std their
standard deviations). Each target axis is checked against its data; one that fails is named
in the summary and keeps its measured positions; valid=1 means measured (or bridged) and
consistent with the data.
Displacement is relative to each target's first valid position, or to its mean over --rest.
The reference target is included (its displacement is a camera-stability check) unless
--no-reference. Several videos: --out-dir DIR (one DIR/<video>.csv each) and --jobs N.
Ctrl-C writes what was measured so far and exits with status 130."""

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run", "parse_rest", "extract_one"]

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
        raise UserError(f"--rest must be T0:T1 in seconds (e.g. 0:1.5), got {text!r}") from None
    if not b > a:
        raise UserError(f"--rest window must have T1 > T0, got {text!r}")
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
    parser.add_argument("--fps", type=float, help="frame rate: overrides container time stamps")
    parser.add_argument(
        "--rest", metavar="T0:T1", help="rest window (s): displacement relative to its mean"
    )
    parser.add_argument("--out-dir", metavar="DIR", help="one result per video in DIR")
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="parallel processes: several videos at once, or one long video split into N "
        "segments (seekable files, >= 240 frames per segment)",
    )
    parser.add_argument(
        "--no-reference", action="store_true", help="leave the reference target out of outputs"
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
    parser.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    parser.add_argument(
        "--check-seconds",
        type=float,
        default=2.0,
        metavar="S",
        help="a target not seen within the first S seconds is an error",
    )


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


def _check_writable(path: Path) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not os.access(parent, os.W_OK):
        raise InputError(f"cannot write {path}: folder not writable")
    if path.exists() and path.is_dir():
        raise InputError(f"cannot write {path}: it is a folder")


def _mcap_sink(path: Path, result: Any, camera: Any, config: Any) -> Any:
    from stvision.recording import mcap_metadata
    from stvision.sinks.mcap import McapSink

    meta = mcap_metadata(config, camera, geometry=result.metadata)
    meta["estimator"] = result.estimator_metadata()  # the self-checks per target axis
    return McapSink(path, result.names, metadata=meta)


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
) -> tuple[str, int]:
    """Extract one video; returns ``(summary text, exit status)`` (130 when interrupted).

    Raises
    ------
    UserError
        On bad input (one-line message).
    """
    from stvision.camera import CameraModel
    from stvision.pipeline import ExtractOptions, run_offline
    from stvision.sinks.csv import CsvSink
    from stvision.sinks.plot import PlotSink
    from stvision.sources import open_source
    from stvision.targets import load_targets

    config = load_targets(targets)
    cam = CameraModel.load(camera) if camera else None
    if cam is None and config.reference is not None:
        raise UserError(
            f"{targets} has a reference tag: give --camera (or use scale_mm_per_px without a "
            "reference)"
        )
    # without --camera, stvision.geometry warns that distortion is ignored
    if cam is not None and config.reference is None:
        log.info("no reference tag: using scale_mm_per_px on undistorted pixels")
    for p in outputs.values():
        if p is not None:
            _check_writable(p)
    from stvision.track import make_tracker

    opts = ExtractOptions(
        rest=rest,
        check_seen_s=check_seconds,
        include_reference=include_reference,
        estimate=estimate,
        positions=positions,
        max_frames=max_frames,
    )

    def make_sinks(result: Any) -> list[Any]:
        sinks: list[Any] = [CsvSink(outputs["csv"], result.names, std=std)]
        if outputs.get("mcap") is not None:
            sinks.append(_mcap_sink(outputs["mcap"], result, cam, config))
        if outputs.get("plot") is not None:
            sinks.append(PlotSink(outputs["plot"], result.names, title=Path(video).name))
        return sinks

    if jobs > 1 and Path(video).is_file():
        return _extract_segments(video, config, cam, opts, make_sinks, outputs, fps, jobs, progress)
    with open_source(video, fps=fps, grey=True) as src:
        tracker = make_tracker(config, camera=cam)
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
                src,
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
    text = result.summary_text()
    written = ", ".join(str(p) for p in outputs.values() if p is not None)
    text += f"\n  wrote {written}"
    return text, (130 if result.interrupted else 0)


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
        )
    finally:
        if bar is not None:
            bar.close()
    text = result.summary_text()
    text += "\n  wrote " + ", ".join(str(p) for p in outputs.values() if p is not None)
    return text, (130 if result.interrupted else 0)


def _worker(video: str, kwargs: dict[str, Any]) -> tuple[str, int, str]:
    import signal

    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:  # pragma: no cover
        pass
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
        if not args.output:
            raise UserError("give -o result.csv (or --out-dir DIR)")
    else:
        if args.output:
            raise UserError("-o and --out-dir exclude each other")
        if args.mcap or args.plot:
            raise UserError("with --out-dir, --mcap and --plot are switches (no file name)")
        Path(args.out_dir).mkdir(parents=True, exist_ok=True)
        stems = [Path(v.rstrip("/")).stem for v in videos]
        dup = {s for s in stems if stems.count(s) > 1}
        if dup:
            raise UserError(f"videos with the same name would overwrite each other: {sorted(dup)}")
    if args.jobs < 1:
        raise UserError("--jobs must be >= 1")
    if args.fps is not None and not args.fps > 0:
        raise UserError(f"--fps must be > 0, got {args.fps}")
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
    )
    tty = sys.stderr.isatty()
    if not multi or (args.jobs == 1 and len(videos) == 1):
        outs = _outputs(videos[0], args, multi)
        # one video: --jobs N splits it into N segments tracked in parallel
        text, code = extract_one(videos[0], outputs=outs, progress=tty, jobs=args.jobs, **kwargs)
        print(text)
        return code
    # several videos: in parallel processes (or one after another with --jobs 1)
    worst = 0
    jobs = [(v, {**kwargs, "outputs": _outputs(v, args, True), "progress": False}) for v in videos]
    if args.jobs == 1:
        results = (_worker(v, kw) for v, kw in jobs)
        for video, code, text in results:
            print(text if code in (0, 130) else f"{video}: {text}")
            worst = max(worst, code)
        return worst
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(args.jobs, len(videos)), mp_context=ctx) as ex:
        futs = {ex.submit(_worker, v, kw): v for v, kw in jobs}
        try:
            for fut in as_completed(futs):
                video, code, text = fut.result()
                print(text if code in (0, 130) else f"{video}: {text}", flush=True)
                worst = max(worst, code)
        except KeyboardInterrupt:
            # workers got the signal too: each writes what it measured; wait for them
            for fut in futs:
                try:
                    video, code, text = fut.result()
                    print(text, flush=True)
                except Exception:  # pragma: no cover
                    pass
            return 130
    return worst
