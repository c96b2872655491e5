"""`stvision demo`: the whole story on a built-in synthetic scene, checked against truth.

1. render a short shake-table video with exact ground truth (``stvision synth``);
2. extract every target's displacement, velocity and acceleration from it
   (``stvision extract``) and print the accuracy against truth;
3. simulate the closed loop on the two-storey specimen with every registered controller
   (``stvision simulate --compare``) and print the NRMSE table;
4. close the loop through the camera: the MRAC's floor feedback measured from frames
   rendered from the simulated motion (``stvision simulate --feedback vision``), beside the
   same run with ideal sensors.

It needs no camera, no download and no file outside the package. Each step prints the
equivalent command, so the demo doubles as a tour of the command line.
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path

from stvision.errors import UserError

HELP = "render a synthetic scene, extract it, simulate the control loop; print accuracy vs truth"

__all__ = ["HELP", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, default=Path("stvision-demo"), help="folder for every file written"
    )
    parser.add_argument("--duration", type=float, default=4.0, help="video length, s")
    parser.add_argument("--fps", type=float, default=120.0, help="camera frame rate, frames/s")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene and its motion")
    parser.add_argument(
        "--sim-duration", type=float, default=20.0, help="length of the simulated record, s"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="a shorter run (2 s video, 8 s record) for a smoke test",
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


def _fmt(v: float, nd: int = 4) -> str:
    return "-" if v != v else f"{v:.{nd}g}"


def _extract(args: argparse.Namespace, out: Path, duration: float) -> Path:
    """Steps 1 and 2: render the scene into ``out/scene``, extract it; returns result.csv."""
    scene = out / "scene"
    _step(
        "1. render a synthetic shake-table video with exact ground truth",
        [
            "synth",
            "--out",
            str(scene),
            "--duration",
            f"{duration:g}",
            "--fps",
            f"{args.fps:g}",
            "--seed",
            str(args.seed),
        ],
    )
    video = next((p for p in (scene / "video.mkv", scene / "video.mp4") if p.exists()), None)
    if video is None:
        raise UserError(f"the renderer wrote no video into {scene}")

    result = out / "result.csv"
    _step(
        "2. extract displacement, velocity and acceleration of every target",
        [
            "extract",
            str(video),
            "--camera",
            str(scene / "camera.yaml"),
            "--targets",
            str(scene / "targets.yaml"),
            "-o",
            str(result),
            "--plot",
            str(out / "result.png"),
            "--mcap",
            str(out / "result.mcap"),
        ],
    )
    return result


def _print_accuracy(result: Path, scene: Path) -> None:
    from stvision.evaluate import compare_to_truth

    mm_per_px = {}
    scene_json = scene / "scene.json"
    if scene_json.exists():
        fp = json.loads(scene_json.read_text()).get("pixel_footprint", {})
        mm_per_px = {k: float(v["mm_per_px"]) for k, v in fp.items() if "mm_per_px" in v}
    rows = compare_to_truth(result, scene / "truth.csv", mm_per_px)
    print("\naccuracy of the extraction against the renderer's truth")
    print("target   valid %  disp RMS x mm  y mm     px-equiv  NRMSE d %  v %     a %")
    for r in rows:
        print(
            f"{r.target:<8} {100 * r.valid_share:7.1f}  {_fmt(r.rms_x_mm):<13}  "
            f"{_fmt(r.rms_y_mm):<7}  {_fmt(r.rms_px):<8}  {_fmt(r.nrmse_disp_pct):<9}  "
            f"{_fmt(r.nrmse_vel_pct):<6}  {_fmt(r.nrmse_acc_pct)}"
        )


def _simulate(out: Path, sim_duration: float, quick: bool) -> None:
    """Steps 3 and 4: every controller with ideal sensors, then the MRAC through the camera."""
    _step(
        "3. closed-loop simulation: two-storey specimen, every controller, ideal sensors",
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
        "4. vision in the loop: the MRAC fed by the camera pipeline (rendered frames, 240 "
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
    if duration <= 0 or sim_duration <= 0 or args.fps <= 0:
        raise UserError("--duration, --sim-duration and --fps must be > 0")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    print(f"stvision demo: writing into {out.resolve()}")
    result = _extract(args, out, duration)
    _print_accuracy(result, out / "scene")
    _simulate(out, sim_duration, args.quick)
    print(f"\nstvision demo: done in {time.perf_counter() - t_all:.0f} s; files in {out}")
    return 0
