"""`stvision synth-calib`: render calibration views of a board through a known camera.

A dry run of calibration with exact truth: the views are rendered by
:mod:`stvision.synth.calibration` (every pixel integrates rays traced through the camera's
exact distortion onto the board, then optical blur and sensor noise), so ``stvision
calibrate`` on them can be checked against the camera file that made them.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from stvision.cli_options import deprecated_alias
from stvision.outputs import add_force_argument
from stvision.validate import arg_float, arg_int

if TYPE_CHECKING:
    from calib.boards import Board
    from stvision.camera import CameraModel
    from stvision.synth.calibration import RenderedView

HELP = "render calibration views of a board through a known camera (a calibration dry run)"
DESCRIPTION = (
    "Render N views of the board of BOARD.yaml seen by the camera of CAMERA.yaml at varied "
    "poses covering the image (board tilted up to --max-tilt-deg, filling 35-70 percent of "
    "the image width), with optical blur and sensor noise. Writes DIR/view_NN.png, "
    "DIR/camera_truth.yaml (the camera that rendered them), DIR/board.yaml and DIR/poses.json "
    "(each view's board pose: X_cam = R(rvec) x_board + tvec, mm). Then: 'stvision calibrate "
    "--board DIR/board.yaml -o camera.yaml DIR/view_*.png' and 'stvision synth-calib "
    "--check camera.yaml DIR' compares the result with the truth. A DIR that exists and is "
    "not empty needs --force; the files are moved into DIR only when all are complete."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run", "render_views", "compare_cameras"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--board", metavar="BOARD.yaml", help="board definition (see 'stvision board --help')"
    )
    parser.add_argument(
        "--camera", metavar="CAMERA.yaml", help="the camera to render through (OpenCV or ROS YAML)"
    )
    parser.add_argument(
        "--views", type=arg_int(3, 200), default=12, metavar="N", help="number of views to render"
    )
    parser.add_argument("-o", "--out", metavar="DIR", help="output folder")
    parser.add_argument(
        "--seed", type=arg_int(0, 2**32 - 1), default=0, metavar="N", help="poses and noise seed"
    )
    parser.add_argument(
        "--noise-grey",
        dest="noise",
        type=arg_float(0, 255, unit="grey levels"),
        default=2.0,
        metavar="SIGMA",
        help="sensor noise standard deviation in grey levels",
    )
    deprecated_alias(parser, "--noise", "--noise-grey")
    parser.add_argument(
        "--blur-px",
        type=arg_float(0, 50, unit="px"),
        default=0.7,
        metavar="PX",
        help="optical blur sigma in pixels",
    )
    parser.add_argument(
        "--max-tilt-deg",
        type=arg_float(0, 80, unit="deg"),
        default=40.0,
        metavar="DEG",
        help="largest board tilt about the image axes",
    )
    parser.add_argument(
        "--samples",
        type=arg_int(1, 8),
        default=2,
        metavar="S",
        help="sub-pixel samples per axis (pixel-area integration; 4 is exact to ~0.01 px, "
        "four times slower)",
    )
    parser.add_argument(
        "--check",
        nargs=2,
        metavar=("CALIBRATED.yaml", "DIR"),
        default=None,
        help="instead of rendering: compare a calibrated camera file with DIR's "
        "camera_truth.yaml (fx, fy, cx, cy, k1 errors and the scale error they make)",
    )
    add_force_argument(parser)


def render_views(
    board: Board,
    camera: CameraModel,
    n: int,
    *,
    seed: int = 0,
    noise_sigma: float = 2.0,
    blur_px: float = 0.7,
    max_tilt_deg: float = 40.0,
    samples: int = 2,
    progress: Callable[[int], None] | None = None,
) -> list[RenderedView]:
    """Render ``n`` views of ``board`` through ``camera`` (see
    :func:`stvision.synth.calibration.render_view`); returns the ``RenderedView`` list.

    ``progress(k)`` is called after each view when given.
    """
    import numpy as np

    from stvision.synth.calibration import random_poses, render_view

    rng = np.random.default_rng(seed)
    try:
        poses = random_poses(board, camera, n, rng, max_tilt_deg=max_tilt_deg)
    except RuntimeError as exc:
        from stvision.errors import InputError

        raise InputError(
            f"{exc}: the board does not fit the image at these poses (a smaller board, or "
            "fewer --views)"
        ) from None
    views = []
    for k, (rvec, tvec) in enumerate(poses):
        views.append(
            render_view(
                board,
                camera,
                rvec,
                tvec,
                S=samples,
                blur_px=blur_px,
                noise_sigma=noise_sigma,
                rng=rng,
            )
        )
        if progress is not None:
            progress(k + 1)
    return views


#: Parameters compared by :func:`compare_cameras`.
PARAMS = ("fx", "fy", "cx", "cy", "k1")


def compare_cameras(calibrated: CameraModel, truth: CameraModel) -> dict[str, float]:
    """Errors of a calibrated camera against the truth.

    Returns ``{"fx": err_px, ..., "k1": err, "fx_pct": ..., "fy_pct": ...,
    "scale_pct": ...}``: the focal-length errors in pixels and percent, the principal
    point errors in pixels, the ``k1`` error, and ``scale_pct`` = the largest error of
    the pixel-to-mm scale over the image that these errors make at a fixed distance (the
    displacement error, in percent of the displacement, of a target seen at that image
    point when the plane's pose is solved with the same camera).
    """
    import numpy as np

    c, t = calibrated, truth
    out: dict[str, float] = {}
    for k in ("fx", "fy", "cx", "cy"):
        out[k] = float(getattr(c, k) - getattr(t, k))
    k1c = float(c.dist[0]) if c.dist.size else 0.0
    k1t = float(t.dist[0]) if t.dist.size else 0.0
    out["k1"] = k1c - k1t
    out["fx_pct"] = 100.0 * out["fx"] / t.fx
    out["fy_pct"] = 100.0 * out["fy"] / t.fy
    # local scale (normalised units per pixel) over a grid of image points: one pixel step
    # in u, through each model's undistortion
    W, H = t.width, t.height
    u, v = np.meshgrid(np.linspace(0.05, 0.95, 9) * W, np.linspace(0.05, 0.95, 7) * H)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    worst = 0.0
    for d in ((1.0, 0.0), (0.0, 1.0)):
        step = uv + np.array(d)
        sc = np.linalg.norm(c.undistort(step) - c.undistort(uv), axis=1)
        st = np.linalg.norm(t.undistort(step) - t.undistort(uv), axis=1)
        worst = max(worst, float(np.max(np.abs(sc / st - 1.0))))
    out["scale_pct"] = 100.0 * worst
    return out


def format_comparison(err: dict[str, float], calibrated: CameraModel, truth: CameraModel) -> str:
    """Lines of :func:`compare_cameras` for people."""
    t = truth
    lines = [
        "calibration against the camera that rendered the views",
        f"  fx {err['fx']:+.3f} px ({err['fx_pct']:+.4f} %), fy {err['fy']:+.3f} px "
        f"({err['fy_pct']:+.4f} %) of {t.fx:.1f} / {t.fy:.1f} px",
        f"  cx {err['cx']:+.3f} px, cy {err['cy']:+.3f} px; k1 {err['k1']:+.5f} "
        f"(truth {float(t.dist[0]) if t.dist.size else 0.0:+.4f})",
        f"  largest pixel-to-mm scale error over the image: {err['scale_pct']:.4f} % "
        "(a displacement of 10 mm measured at most "
        f"{err['scale_pct'] * 0.1:.4f} mm off)",
    ]
    std = getattr(calibrated, "std_intrinsics", None) or {}
    if std:
        z = [
            f"{k} {abs(err[k]) / std[k]:.1f}"
            for k in ("fx", "fy", "cx", "cy", "k1")
            if std.get(k, 0) > 0
        ]
        lines.append("  |error| / stated standard deviation: " + ", ".join(z))
    return "\n".join(lines)


def _check(args: argparse.Namespace) -> int:
    from stvision.camera import CameraModel
    from stvision.errors import InputError

    cal_path, folder = args.check
    truth_path = Path(folder) / "camera_truth.yaml"
    if not truth_path.is_file():
        raise InputError(f"--check: {truth_path} not found (a folder written by synth-calib)")
    cal, truth = CameraModel.load(cal_path), CameraModel.load(truth_path)
    if cal.size != truth.size:
        raise InputError(
            f"--check: {cal_path} is {cal.width}x{cal.height} but the views are "
            f"{truth.width}x{truth.height}"
        )
    print(format_comparison(compare_cameras(cal, truth), cal, truth))
    return 0


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    import cv2

    from calib.boards import load_board
    from stvision.camera import CameraModel
    from stvision.errors import InputError
    from stvision.outputs import StagedDir, check_output_dir

    if args.check is not None:
        return _check(args)
    for opt, val in (("--board", args.board), ("--camera", args.camera), ("-o/--out", args.out)):
        if not val:
            raise InputError(f"{opt} is required (or --check CALIBRATED.yaml DIR)")
    if args.views < 1 or args.views > 200:
        raise InputError(f"--views must be 1..200, got {args.views}")
    if args.samples < 1 or args.samples > 8:
        raise InputError(f"--samples must be 1..8, got {args.samples}")
    if args.noise < 0 or args.blur_px < 0:
        raise InputError("--noise-grey and --blur-px must be >= 0")
    check_output_dir(args.out, inputs=[args.board, args.camera], force=args.force)
    board = load_board(args.board)
    camera = CameraModel.load(args.camera)
    out = Path(args.out)
    print(
        f"rendering {args.views} views of {board.describe()} through {args.camera} "
        f"({camera.width}x{camera.height}, fx {camera.fx:.1f} px)",
        file=sys.stderr,
        flush=True,
    )

    def progress(k: int) -> None:
        print(f"\r  view {k}/{args.views}", end="", file=sys.stderr, flush=True)

    views = render_views(
        board,
        camera,
        args.views,
        seed=args.seed,
        noise_sigma=args.noise,
        blur_px=args.blur_px,
        max_tilt_deg=args.max_tilt_deg,
        samples=args.samples,
        progress=progress,
    )
    print(file=sys.stderr)
    poses = []
    with StagedDir(out) as stage:
        for k, v in enumerate(views):
            name = f"view_{k:02d}.png"
            if not cv2.imwrite(str(stage.staging / name), v.image):
                raise InputError(f"cannot write {out / name}")
            poses.append(
                {
                    "image": name,
                    "rvec": [float(x) for x in v.rvec],
                    "tvec_mm": [float(x) for x in v.tvec],
                    "points_in_view": int(len(v.ids)),
                }
            )
        camera.save(stage.staging / "camera_truth.yaml", synthetic=1)
        _save_board(board, stage.staging / "board.yaml")
        (stage.staging / "poses.json").write_text(
            json.dumps(
                {
                    "convention": "X_cam = R(rvec) x_board + tvec (mm); board frame as in "
                    "calib.boards",
                    "seed": args.seed,
                    "noise_sigma": args.noise,
                    "blur_px": args.blur_px,
                    "samples": args.samples,
                    "views": poses,
                },
                indent=1,
            )
            + "\n"
        )
    print(f"wrote {len(views)} views to {out}/view_*.png, camera_truth.yaml, board.yaml")
    print(
        f"next: stvision calibrate --board {out}/board.yaml -o camera.yaml {out}/view_*.png\n"
        f"      stvision synth-calib --check camera.yaml {out}"
    )
    return 0


def _save_board(board: Board, path: Path) -> None:
    import yaml

    path.write_text(yaml.safe_dump(board.to_dict(), sort_keys=False))
