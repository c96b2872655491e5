"""`stvision demo`: the whole story on a built-in synthetic scene, checked against truth.

1. render a short shake-table video with exact ground truth (``stvision synth``);
2. calibrate the scene's camera from rendered board views (``stvision synth-calib``,
   ``stvision calibrate``) and print how far the calibration is from the true camera;
3. extract every target's displacement, velocity and acceleration from the video with the
   *calibrated* camera (``stvision extract``), print the accuracy against truth
   (``stvision compare``) and the effect of the calibration error on displacement (the
   same extraction with the true camera beside it);
4. simulate the closed loop on the two-storey specimen with every registered controller
   (``stvision simulate --compare``) and print the NRMSE table;
5. close the loop through the camera: the MRAC's floor feedback measured from frames
   rendered from the simulated motion (``stvision simulate --feedback vision``), beside the
   same run with ideal sensors.

It needs no camera, no download and no file outside the package. Each step prints the
equivalent command, so the demo doubles as a tour of the command line.
"""

from __future__ import annotations

import argparse
import shlex
import time
from pathlib import Path

from stvision.cli_options import deprecated_alias
from stvision.errors import UserError
from stvision.validate import arg_float, arg_int, arg_seed

HELP = "render a synthetic scene, extract it, simulate the control loop; print accuracy vs truth"

__all__ = ["HELP", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "-o",
        "--out",
        type=Path,
        default=Path("stvision-demo"),
        metavar="DIR",
        help="folder for every file written",
    )
    parser.add_argument(
        "--duration-s",
        dest="duration",
        type=arg_float(0, 3600, lo_open=True, unit="s"),
        default=4.0,
        help="video length, s",
        metavar="S",
    )
    deprecated_alias(parser, "--duration", "--duration-s")
    parser.add_argument(
        "--fps",
        type=arg_float(0, 10_000, lo_open=True, unit="frames/s"),
        default=120.0,
        help="camera frame rate, frames/s",
        metavar="FPS",
    )
    parser.add_argument(
        "--seed", type=arg_seed, default=0, help="seed of the scene and its motion", metavar="N"
    )
    parser.add_argument(
        "--sim-duration-s",
        dest="sim_duration",
        type=arg_float(1, 3600, unit="s"),
        default=20.0,
        help="length of the simulated record, s",
        metavar="S",
    )
    deprecated_alias(parser, "--sim-duration", "--sim-duration-s")
    parser.add_argument(
        "--codec",
        choices=("ffv1", "mp4v", "raw"),
        default="ffv1",
        help="video of the scene: ffv1 lossless (~0.45 MB per frame: ~210 MB for the default "
        "4 s at 120 frames/s), mp4v lossy (~30x smaller, less accurate), raw uncompressed",
    )
    parser.add_argument(
        "--calib-views",
        type=arg_int(0, 200),
        default=10,
        metavar="N",
        help="rendered calibration views (0: skip calibration, extract with the true camera)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="a shorter run (2 s video, 6 calibration views, 8 s record) for a smoke test",
    )


def _step(title: str, argv: list[str]) -> int:
    from stvision.cli import main

    print(f"\n== {title}\n$ stvision {shlex.join(argv)}", flush=True)
    t0 = time.perf_counter()
    code = main(argv)
    print(f"[{time.perf_counter() - t0:.1f} s]", flush=True)
    if code != 0:
        raise UserError(f"demo step '{title}' failed (exit {code})")
    return code


#: bytes per pixel of the scene video by codec (measured on the demo scene: sensor noise
#: makes FFV1 close to incompressible; mp4v at OpenCV's default quality)
_BYTES_PER_PX = {"ffv1": 0.48, "mp4v": 0.014, "raw": 1.0}

#: The board of the demo's calibration step (a 9 x 6 inner-corner checkerboard).
DEMO_BOARD = {"kind": "checkerboard", "inner_corners": [9, 6], "square_mm": 30}


def _size_text(n_bytes: float) -> str:
    return f"{n_bytes / 1e6:.0f} MB" if n_bytes >= 1e6 else f"{n_bytes / 1e3:.0f} kB"


def _render(args: argparse.Namespace, scene: Path, duration: float) -> Path:
    """Step 1: render the scene into ``scene``; returns the video's path."""
    frames = int(round(duration * args.fps))
    guess = frames * 1280 * 720 * _BYTES_PER_PX[args.codec]
    name = {"ffv1": "video.mkv", "mp4v": "video.mp4", "raw": "video.avi"}[args.codec]
    print(
        f"the scene's video goes to {(scene / name).resolve()}: {frames} frames of 1280x720, "
        f"about {_size_text(guess)} ({args.codec}"
        + ("; --codec mp4v writes a ~30x smaller, lossy one" if args.codec == "ffv1" else "")
        + ")",
        flush=True,
    )
    _step(
        "1. render a synthetic shake-table video with exact ground truth",
        [
            "synth",
            "--out",
            str(scene),
            "--duration-s",
            f"{duration:g}",
            "--fps",
            f"{args.fps:g}",
            "--seed",
            str(args.seed),
            "--codec",
            args.codec,
        ],
    )
    video = scene / name
    if not video.exists():
        raise UserError(f"the renderer wrote no video into {scene}")
    print(f"  {video}: {_size_text(video.stat().st_size)}")
    return video


def _calibrate(args: argparse.Namespace, out: Path, scene: Path, n_views: int) -> Path:
    """Step 2: render board views through the scene's camera, calibrate from them and
    print the calibration's errors against that camera; returns the calibrated file."""
    import yaml

    board = out / "board.yaml"
    board.write_text(yaml.safe_dump(DEMO_BOARD, sort_keys=False))
    views = out / "calibration-views"
    _step(
        "2a. render calibration views of a board through the scene's (true) camera",
        [
            "synth-calib",
            "--board",
            str(board),
            "--camera",
            str(scene / "camera.yaml"),
            "--views",
            str(n_views),
            "--seed",
            str(args.seed),
            "-o",
            str(views),
            "--force",
        ],
    )
    camera = out / "camera.yaml"
    _step(
        "2b. calibrate the camera from those views, as from photos of a printed board",
        [
            "calibrate",
            "--board",
            str(board),
            "-o",
            str(camera),
            "--force",
            *sorted(str(p) for p in views.glob("view_*.png")),
        ],
    )
    _step(
        "2c. the calibrated camera against the true one",
        ["synth-calib", "--check", str(camera), str(views)],
    )
    return camera


def _exposure_ms(scene: Path) -> float:
    """The scene's exposure time, ms (scene.json: a fraction of the frame interval)."""
    import json

    info = json.loads((scene / "scene.json").read_text())
    return 1e3 * float(info["exposure"]) / float(info["fps"])


def _extract(video: Path, scene: Path, camera: Path, result: Path, *, title: str) -> Path:
    """Extract ``video`` with ``camera`` into ``result`` (+ plot and MCAP beside it); the
    exposure is given, as a lab gives its camera's setting, so time_s is mid-exposure."""
    _step(
        title,
        [
            "extract",
            str(video),
            "--exposure-ms",
            f"{_exposure_ms(scene):.6g}",
            "--camera",
            str(camera),
            "--targets",
            str(scene / "targets.yaml"),
            "-o",
            str(result),
            "--plot",
            str(result.with_suffix(".png")),
            "--mcap",
            str(result.with_suffix(".mcap")),
            "--force",
        ],
    )
    return result


def _print_accuracy(
    result: Path, scene: Path, truth_camera_result: Path | None, camera: Path | None = None
) -> None:
    from stvision.commands.compare import footprint, format_accuracy, time_offset_s
    from stvision.evaluate import compare_to_truth

    print(f"\n$ stvision compare {result} {scene / 'truth.csv'}")
    rows = compare_to_truth(result, scene / "truth.csv", footprint(scene / "scene.json"))
    print("accuracy of the extraction against the renderer's truth")
    print(format_accuracy(rows))
    dt = time_offset_s(result, scene / "truth.csv")
    print(f"time_s offset (truth - result): {dt * 1e3:+.3f} ms")
    if truth_camera_result is None:
        return
    import numpy as np

    from stvision.evaluate import read_table

    ref = compare_to_truth(truth_camera_result, scene / "truth.csv")
    by = {r.target: r for r in ref}
    a, b = read_table(result), read_table(truth_camera_result)
    worst = (0.0, 0.0)  # (largest |difference|, the peak of its target) mm
    print("effect of the calibration on displacement (the video extracted with the true camera)")
    print("target   x RMS error mm: calibrated  true camera | calibrated - true: RMS mm  peak mm")
    for r in rows:
        t = by.get(r.target)
        if t is None or r.target not in a or r.target not in b:
            continue
        d = a[r.target]["x_mm"] - b[r.target]["x_mm"]
        d = d[np.isfinite(d)]
        peak = float(np.nanmax(np.abs(b[r.target]["x_mm"])))
        print(
            f"{r.target:<8} {_fmt(r.rms_x_mm):>25}  {_fmt(t.rms_x_mm):>11} | "
            f"{_fmt(float(np.sqrt(np.mean(d**2)))):>24}  {_fmt(float(np.abs(d).max())):>7}"
            f" (of a {peak:.1f} mm peak)"
        )
        worst = max(worst, (float(np.abs(d).max()), peak))
    if camera is not None and worst[1] > 0:
        from stvision.camera import CameraModel
        from stvision.commands.synth_calib import compare_cameras

        err = compare_cameras(CameraModel.load(camera), CameraModel.load(scene / "camera.yaml"))
        bound = err["scale_pct"] / 100 * worst[1]
        verdict = "consistent" if worst[0] <= 1.5 * bound + 0.005 else "LARGER than expected"
        print(
            f"  the calibration's largest scale error ({err['scale_pct']:.4f} %) predicts at most "
            f"{bound:.4f} mm at the {worst[1]:.1f} mm peak; measured {worst[0]:.4f} mm: {verdict}"
        )


def _fmt(v: float, nd: int = 4) -> str:
    return "-" if v != v else f"{v:.{nd}g}"


def _simulate(out: Path, sim_duration: float, quick: bool) -> None:
    """Steps 3 and 4: every controller with ideal sensors, then the MRAC through the camera."""
    _step(
        "4. closed-loop simulation: two-storey specimen, every controller, ideal sensors",
        [
            "simulate",
            "--compare",
            "--specimen",
            "two-storey",
            "--duration",
            f"{sim_duration:g}",
            "-o",
            str(out / "simulation"),
        ],
    )
    vision_s = min(sim_duration, 3.0 if quick else 6.0)
    _step(
        "5. vision in the loop: the MRAC fed by the camera pipeline (rendered frames, 240 "
        "frames/s), beside the same run with ideal sensors",
        [
            "simulate",
            "--feedback",
            "vision",
            "--camera-fps",
            "240",
            "--duration",
            f"{vision_s:g}",
            "-o",
            str(out / "vision-in-the-loop"),
        ],
    )


def run(args: argparse.Namespace) -> int:
    duration = 2.0 if args.quick else args.duration
    sim_duration = 8.0 if args.quick else args.sim_duration
    n_views = min(args.calib_views, 6) if args.quick else args.calib_views
    if duration <= 0 or sim_duration <= 0 or args.fps <= 0:
        raise UserError("--duration-s, --sim-duration-s and --fps must be > 0")
    if n_views < 0 or 0 < n_views < 4:
        raise UserError(f"--calib-views must be 0 (no calibration) or at least 4, got {n_views}")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    print(f"stvision demo: writing into {out.resolve()}")
    scene = out / "scene"
    video = _render(args, scene, duration)
    truth_result = None
    if n_views:
        camera = _calibrate(args, out, scene, n_views)
        result = _extract(
            video,
            scene,
            camera,
            out / "result.csv",
            title="3. extract displacement, velocity and acceleration of every target with "
            "the calibrated camera",
        )
        truth_result = _extract(
            video,
            scene,
            scene / "camera.yaml",
            out / "result-true-camera.csv",
            title="3b. the same with the true camera (what the calibration error costs)",
        )
    else:
        result = _extract(
            video,
            scene,
            scene / "camera.yaml",
            out / "result.csv",
            title="3. extract displacement, velocity and acceleration of every target",
        )
    _print_accuracy(result, scene, truth_result, camera if n_views else None)
    _simulate(out, sim_duration, args.quick)
    print(f"\nstvision demo: done in {time.perf_counter() - t_all:.0f} s; files in {out}")
    return 0
