"""`stvision calibrate`: calibrate a camera from board images or videos."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterator
from pathlib import Path

from stvision.outputs import add_force_argument
from stvision.validate import arg_float, arg_int

HELP = "calibrate a camera from board images or videos"
DESCRIPTION = (
    "Detect the board's corners (sub-pixel) in every image or video frame, reject outlier "
    "views and points, solve the intrinsics and distortion and write an OpenCV FileStorage "
    "camera file (or ROS camera_info with --ros). Prints a report: RMS, per-view RMS, "
    "image coverage, standard deviation of every parameter (formal, and leave-one-view-out "
    "linearised and re-solved) and warnings. --corners writes every corner found and whether "
    "it was used; --overlay draws them on each view. The output may not be one of the inputs; "
    "an existing one needs --force and is replaced only once the new file is complete."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run", "iter_frames"]

log = logging.getLogger(__name__)

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}
VIDEO_EXTS = {".mp4", ".mkv", ".avi", ".mov", ".m4v", ".webm", ".mpg", ".mpeg"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "inputs", nargs="+", metavar="INPUT", help="image files, folders of images, or videos"
    )
    parser.add_argument(
        "--board",
        required=True,
        metavar="BOARD.yaml",
        help="board definition (checkerboard, charuco or aprilgrid)",
    )
    parser.add_argument(
        "-o", "--output", required=True, metavar="camera.yaml", help="camera file to write"
    )
    parser.add_argument(
        "--model",
        default="pinhole",
        choices=["pinhole", "pinhole4", "rational", "fisheye"],
        help="distortion model: 5 coefficients, 4 (k3 = 0), rational 8, or fisheye (equidistant)",
    )
    parser.add_argument(
        "--every",
        type=arg_int(1, 1_000_000),
        default=10,
        metavar="N",
        help="use every N-th frame of videos",
    )
    parser.add_argument(
        "--ros",
        action="store_true",
        help="write a ROS camera_info YAML instead of OpenCV FileStorage",
    )
    parser.add_argument(
        "--max-blur-px",
        type=arg_float(0, 100, lo_open=True, unit="px"),
        default=2.5,
        help="skip views whose edge blur sigma exceeds this (px)",
        metavar="PX",
    )
    parser.add_argument(
        "--min-views",
        type=arg_int(1, 100_000),
        default=None,
        help="fewest usable views accepted (None: what the model needs)",
        metavar="N",
    )
    add_force_argument(parser)
    parser.add_argument(
        "--point-sigma",
        type=arg_float(0, 1000, lo_open=True),
        default=5.0,
        help="reject points beyond this many robust sigmas",
        metavar="SIGMA",
    )
    parser.add_argument(
        "--corners",
        metavar="CSV",
        default=None,
        help="write every detected corner: image,corner,u_px,v_px,used (1 = in the solution)",
    )
    parser.add_argument(
        "--overlay",
        metavar="DIR",
        default=None,
        help="draw the corners on each view into DIR (green used, red outlier, orange "
        "dropped by the refinement; squares: refinement windows)",
    )


def iter_frames(inputs: list[str], every: int = 1) -> Iterator[tuple[str, object]]:
    """Yield ``(name, image or None)`` for every image file, folder image and video frame.

    ``None`` means the file could not be read (the caller names it and skips it).
    """
    import cv2

    from stvision.errors import InputError

    for item in inputs:
        path = Path(item)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTS | VIDEO_EXTS)
            if not files:
                log.warning("no images or videos in folder %s", path)
        elif path.exists():
            files = [path]
        else:
            raise InputError(f"input not found: {path}")
        for f in files:
            if f.suffix.lower() in VIDEO_EXTS:
                cap = cv2.VideoCapture(str(f))
                if not cap.isOpened():
                    yield str(f), None
                    continue
                k = 0
                try:
                    while True:
                        ok = cap.grab()
                        if not ok:
                            break
                        if k % max(every, 1) == 0:
                            ok, frame = cap.retrieve()
                            if ok:
                                yield f"{f}#{k}", frame
                        k += 1
                finally:
                    cap.release()
                if k == 0:
                    yield str(f), None
            else:
                img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                yield str(f), img


def run(args: argparse.Namespace) -> int:
    from calib.boards import load_board
    from calib.detect import Detector
    from calib.report import format_report
    from calib.solve import calibrate
    from stvision.errors import InputError
    from stvision.outputs import atomic_path, check_outputs

    out = Path(args.output)
    outputs = {"-o": out}
    if args.corners:
        outputs["--corners"] = Path(args.corners)
    check_outputs(outputs, inputs=[args.board, *_input_files(args.inputs)], force=args.force)
    board = load_board(args.board)
    detector = Detector(board, max_blur_px=args.max_blur_px)
    detections = []
    found = []  # every detection with corners, usable or not (for --corners / --overlay)
    skipped: list[tuple[str, str]] = []
    size: tuple[int, int] | None = None
    first_name = ""
    n_frames = 0
    for name, img in iter_frames(args.inputs, args.every):
        if img is None:
            print(
                f"skipped {name}: unreadable (not an image or video OpenCV can decode)",
                file=sys.stderr,
            )
            skipped.append((name, "unreadable"))
            continue
        n_frames += 1
        s = (int(img.shape[1]), int(img.shape[0]))
        if size is None:
            size, first_name = s, name
        elif s != size:
            raise InputError(
                f"images of different sizes: {name} is {s[0]}x{s[1]} but {first_name} is "
                f"{size[0]}x{size[1]}; calibrate one camera setting at a time"
            )
        det = detector.detect(img, name)
        if det.n or det.dropped_ids.size:
            found.append(det)
        if det.ok:
            detections.append(det)
            log.info("%s: %d corners", name, det.n)
        else:
            print(f"skipped {name}: {det.reason}", file=sys.stderr)
            skipped.append((name, det.reason or ""))
    if n_frames == 0:
        raise InputError("no readable image or video frame in the inputs")
    if not detections:
        raise InputError(
            f"no usable board view in {n_frames} image(s): check --board "
            f"({board.describe()}) matches the printed board"
        )
    assert size is not None
    cal = calibrate(
        detections, size, model=args.model, min_views=args.min_views, point_k=args.point_sigma
    )
    print(format_report(cal, skipped=skipped, detections=detections))
    if args.corners:
        from calib.export import write_corners_csv

        with atomic_path(Path(args.corners)) as tmp:
            write_corners_csv(tmp, found, cal)
        print(f"wrote {args.corners}")
    if args.overlay:
        n = _write_overlays(Path(args.overlay), args.inputs, args.every, found, cal, skipped)
        print(f"wrote {n} overlays to {args.overlay}")
    with atomic_path(out) as tmp:  # renamed into place once written and read back
        if args.ros:
            cal.camera.save_ros(tmp, camera_name=out.stem)
        else:
            cal.camera.save(
                tmp,
                board=board.to_dict(),
                model_name=args.model,
                views_used=len(cal.views),
                views_rejected=len(cal.rejected_views),
                points_rejected=cal.n_rejected_points,
            )
        _read_back(tmp, out, cal.camera)
    print(f"wrote {out}")
    return 0


def _input_files(inputs: list[str]) -> list[Path]:
    """The files among the inputs, folders' images and videos included."""
    files: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files += [f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXTS | VIDEO_EXTS]
        elif p.exists():
            files.append(p)
    return files


def _read_back(tmp: Path, out: Path, camera: object) -> None:
    """Check the written camera file reads back as the camera solved (a writer that failed
    silently, e.g. on a full disk, leaves a short file)."""
    import numpy as np

    from stvision.camera import CameraModel
    from stvision.outputs import OutputError

    try:
        back = CameraModel.load(tmp)
        ok = np.allclose(back.K, camera.K, rtol=1e-9, atol=1e-9)  # type: ignore[attr-defined]
    except Exception as exc:  # noqa: BLE001 - any failure to read back is a failed write
        raise OutputError(f"cannot write {out}: it does not read back ({exc})") from None
    if not ok:
        raise OutputError(f"cannot write {out}: it reads back differently")


def _write_overlays(
    folder: Path,
    inputs: list[str],
    every: int,
    found: list,
    cal: object,
    skipped: list[tuple[str, str]],
) -> int:
    """Draw every view that had corners (second pass over the inputs); how many were written."""
    import cv2

    from calib.export import draw_overlay, overlay_name
    from stvision.outputs import OutputError, atomic_path

    folder.mkdir(parents=True, exist_ok=True)
    by_name = {d.name: d for d in found}
    why = dict(skipped)
    n = 0
    for name, img in iter_frames(inputs, every):
        det = by_name.get(name)
        if det is None or img is None:
            continue
        status = f"skipped: {why[name]}" if name in why else ""
        rejected = dict(getattr(cal, "rejected_views", []))
        if name in rejected:
            status = f"rejected: {rejected[name]}"
        target = folder / overlay_name(name)
        with atomic_path(target) as tmp:
            if not cv2.imwrite(str(tmp), draw_overlay(img, det, cal, status)):
                raise OutputError(f"--overlay: cannot write {target}")
        n += 1
    return n
