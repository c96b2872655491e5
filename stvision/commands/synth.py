"""`stvision synth`: render a synthetic shake-table video with exact ground truth."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from stvision.cli_options import deprecated_alias
from stvision.errors import UserError
from stvision.outputs import add_force_argument
from stvision.tags import FAMILIES
from stvision.validate import arg_float, arg_seed

HELP = "render a synthetic shake-table video with exact ground truth"
DESCRIPTION = (
    "Render a synthetic shake-table video (a fixed reference AprilTag on the ground, tags on "
    "the table and on each floor of a two-storey shear frame) seen by a slightly oblique, "
    "distorted camera, with motion blur, sensor noise and lighting drift. Writes DIR/video.mkv "
    "(lossless FFV1; .mp4 with --codec mp4v, uncompressed .avi with --codec raw), "
    "DIR/truth.csv (frame,time_s,target,x_mm,y_mm,"
    "vx_mm_s,vy_mm_s,ax_mm_s2,ay_mm_s2; time at mid-exposure; x toward image-right, y up, "
    "relative to frame 0), DIR/camera.yaml, DIR/targets.yaml and DIR/scene.json. A DIR that "
    "exists and is not empty needs --force; the files are rendered in a staging folder and "
    "moved into DIR only when all are complete. "
    "--camera-shake-mrad/--camera-shake-mm shake the camera (a tripod resonance of 5-15 Hz "
    "plus a slow sway; the truth stays in plane coordinates, the camera's own motion goes to "
    "DIR/camera_motion.csv); --references N adds fixed reference tags spread over the view."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run", "parse_occlusion", "parse_resolution"]


_MAX_FRAMES = 1_000_000


def parse_resolution(text: str) -> tuple[int, int]:
    """``"1280x720"`` -> ``(1280, 720)``."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise UserError(f"--resolution must be WIDTHxHEIGHT (e.g. 1280x720), got {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if w < 64 or h < 64 or w > 8192 or h > 8192:
        raise UserError(f"--resolution {w}x{h} is out of range (64..8192 px per side)")
    return w, h


def parse_occlusion(text: str) -> tuple[str, float, float]:
    """``"floor1:1.5:2.0"`` -> ``("floor1", 1.5, 2.0)``."""
    parts = text.split(":")
    if len(parts) != 3 or not parts[0]:
        raise UserError(f"--occlude must be NAME:T0:T1 (seconds), got {text!r}")
    try:
        t0, t1 = float(parts[1]), float(parts[2])
    except ValueError:
        raise UserError(f"--occlude {text!r}: T0 and T1 must be numbers (seconds)") from None
    if not (math.isfinite(t0) and math.isfinite(t1)):
        raise UserError(f"--occlude {text!r}: T0 and T1 must be finite (seconds)")
    if not t1 > t0:
        raise UserError(f"--occlude {text!r}: T1 must be greater than T0")
    return parts[0], t0, t1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _add_video_options(parser)
    _add_scene_options(parser)
    _add_output_options(parser)


def _add_video_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument(
        "--duration-s",
        dest="duration",
        type=arg_float(0, 3600, lo_open=True, unit="s"),
        default=5.0,
        metavar="S",
        help="video length in seconds",
    )
    deprecated_alias(parser, "--duration", "--duration-s")
    parser.add_argument(
        "--fps",
        type=arg_float(0, 10_000, lo_open=True, unit="frames/s"),
        default=120.0,
        metavar="F",
        help="frame rate in frames per second",
    )
    parser.add_argument(
        "--resolution", default="1280x720", metavar="WxH", help="image size in pixels"
    )
    parser.add_argument(
        "--seed",
        type=arg_seed,
        default=0,
        metavar="N",
        help="random seed (motion, textures, noise); same seed, same files",
    )
    parser.add_argument(
        "--noise-grey",
        dest="noise",
        type=arg_float(0, 100, unit="grey levels"),
        default=2.0,
        metavar="SIGMA",
        help="sensor noise standard deviation in grey levels (0..255 scale)",
    )
    deprecated_alias(parser, "--noise", "--noise-grey")
    parser.add_argument(
        "--exposure-fraction",
        dest="exposure",
        type=arg_float(0, 1, lo_open=True),
        default=0.5,
        metavar="F",
        help="exposure time as a fraction of the frame interval (0 < F <= 1)",
    )
    deprecated_alias(parser, "--exposure", "--exposure-fraction")


def _add_scene_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--size-mm",
        dest="tag_mm",
        type=arg_float(0, 2000, lo_open=True, unit="mm"),
        default=150.0,
        metavar="MM",
        help="edge of each tag's border square in mm (the outer black border of the classic "
        "families; ~75 px at 720p; <= ~200 fit)",
    )
    deprecated_alias(parser, "--tag-mm", "--size-mm")
    parser.add_argument(
        "--family",
        default="tag36h11",
        help=f"AprilTag family ({', '.join(FAMILIES)})",
        metavar="FAMILY",
    )
    parser.add_argument(
        "--peak-disp-mm",
        dest="peak_mm",
        type=arg_float(0, 1000, unit="mm"),
        default=30.0,
        metavar="MM",
        help="peak table displacement of the synthetic record in mm",
    )
    deprecated_alias(parser, "--peak-mm", "--peak-disp-mm")
    parser.add_argument(
        "--motion",
        metavar="FILE",
        default=None,
        help="table displacement CSV with columns time_s,disp_mm; without it, a synthetic "
        "earthquake-like record made from --seed and --peak-disp-mm",
    )
    parser.add_argument(
        "--f1-hz",
        type=arg_float(0, 100, lo_open=True, unit="Hz"),
        default=3.0,
        metavar="HZ",
        help="first-mode frequency of the two-storey shear frame in Hz",
    )
    parser.add_argument(
        "--zeta",
        type=arg_float(0, 2),
        default=0.03,
        help="modal damping ratio of the shear frame",
        metavar="RATIO",
    )
    parser.add_argument(
        "--vertical-mm",
        type=arg_float(0, 1000, unit="mm"),
        default=0.0,
        metavar="MM",
        help="peak of an optional small vertical table motion in mm",
    )
    parser.add_argument(
        "--occlude",
        action="append",
        default=[],
        metavar="NAME:T0:T1",
        help="hide target NAME from T0 to T1 seconds (repeatable)",
    )
    _add_camera_options(parser)


def _add_camera_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--camera-shake-mrad",
        type=float,
        default=0.0,
        metavar="R",
        help="RMS rotation of the camera about each of its axes, mrad (a tripod resonance "
        "plus a slow sway, seeded by --seed)",
    )
    parser.add_argument(
        "--camera-shake-mm",
        type=float,
        default=0.0,
        metavar="T",
        help="RMS displacement of the camera's optical centre along each of its axes, mm",
    )
    parser.add_argument(
        "--camera-resonance-hz",
        type=float,
        default=None,
        metavar="HZ",
        help="tripod resonance (default: drawn from --seed in 5-15 Hz)",
    )
    parser.add_argument(
        "--references",
        type=int,
        default=0,
        metavar="N",
        help="extra fixed reference tags (ref1..refN, role: reference) spread over the view",
    )
    parser.add_argument(
        "--glued-reference",
        action="append",
        default=[],
        metavar="NAME",
        help="an extra reference (ref1..) that moves with the table, a mistake the "
        "measurement must detect (repeatable)",
    )


def _add_output_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--codec",
        choices=("ffv1", "mp4v", "raw"),
        default="ffv1",
        help="ffv1: lossless video.mkv; mp4v: lossy video.mp4; raw: uncompressed 8-bit grey "
        "video.avi (fast to decode, 0.9 MB per 720p frame)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_force_argument(parser)


def run(args: argparse.Namespace) -> int:
    from stvision.outputs import StagedDir, check_output_dir
    from stvision.synth.render import render_scene
    from stvision.synth.scene import MotionSpec, SceneSpec
    from stvision.synth.shake import ShakeSpec

    w, h = parse_resolution(args.resolution)
    occl = tuple(parse_occlusion(o) for o in args.occlude)
    if args.peak_mm < 0:
        raise UserError(f"--peak-disp-mm must be >= 0, got {args.peak_mm}")
    if args.duration > 3600:
        raise UserError(f"--duration-s {args.duration} s is too long (max 3600 s)")
    if args.duration * args.fps > _MAX_FRAMES:
        raise UserError(
            f"--duration-s {args.duration:g} s at --fps {args.fps:g} is "
            f"{args.duration * args.fps:.0f} frames (at most {_MAX_FRAMES})"
        )
    motion = MotionSpec(
        peak_mm=args.peak_mm,
        csv=args.motion,
        f1_hz=args.f1_hz,
        zeta=args.zeta,
        vertical_peak_mm=args.vertical_mm,
    )
    spec = SceneSpec(
        width=w,
        height=h,
        fps=args.fps,
        duration_s=args.duration,
        seed=args.seed,
        noise_sigma=args.noise,
        exposure=args.exposure,
        tag_mm=args.tag_mm,
        family=args.family,
        occlusions=occl,
        motion=motion,
        shake=ShakeSpec(
            rotation_mrad=args.camera_shake_mrad,
            translation_mm=args.camera_shake_mm,
            resonance_hz=args.camera_resonance_hz,
        ),
        extra_references=args.references,
        glued_references=tuple(args.glued_reference),
    )
    check_output_dir(args.out, inputs=[args.motion], force=args.force)
    out = Path(args.out)
    # rendered into a staging folder; the files are moved into --out once all are complete
    with StagedDir(out) as stage:
        paths = render_scene(
            spec, stage.staging, codec=args.codec, progress=None if not args.no_progress else False
        )
        _check_video(paths["video"], spec.frame_count, out / paths["video"].name)
    paths = {k: out / Path(v).name for k, v in paths.items()}
    print(f"wrote {spec.frame_count} frames to {paths['video']}")
    for key in ("truth", "camera", "targets", "scene", "camera_motion"):
        if key in paths:
            print(f"  {key}: {paths[key]}")
    return 0


def _check_video(path: Path, frames: int, final: Path) -> None:
    """The video writer reports no error (a full disk leaves a short file): count frames."""
    import cv2

    from stvision.outputs import OutputError

    cap = cv2.VideoCapture(str(path))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    if n != frames:
        raise OutputError(
            f"cannot write {final}: the video holds {n} of {frames} frames (disk full?); "
            "nothing was written"
        )
