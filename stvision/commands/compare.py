"""`stvision compare`: a result CSV against a synthetic scene's truth, as the demo prints it."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

from stvision.validate import arg_float

if TYPE_CHECKING:
    from stvision.evaluate import TargetAccuracy

HELP = "compare a result CSV with a synthetic scene's truth.csv (accuracy per target)"
DESCRIPTION = (
    "Match RESULT.csv (stvision extract -o) and TRUTH.csv (stvision synth) frame by frame and "
    "target by target and print, per moving target: the share of valid frames, the "
    "displacement RMS error in mm (x and y) and in pixel-equivalent units (from the scene's "
    "scene.json beside TRUTH.csv, when there), and the NRMSE of displacement, velocity and "
    "acceleration along x (RMS error / peak of the truth, percent). The fixed reference is "
    "left out. Also reports the time offset between the two files' time_s columns (a result "
    "stamped at exposure start instead of mid-exposure shows as a constant offset). --json "
    "prints the same as JSON."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run", "format_accuracy", "time_offset_s"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("result", metavar="RESULT.csv", help="stvision extract output")
    parser.add_argument("truth", metavar="TRUTH.csv", help="the scene's truth.csv")
    parser.add_argument(
        "--scene",
        metavar="SCENE.json",
        default=None,
        help="scene.json with the pixel footprint (default: beside TRUTH.csv, if there)",
    )
    parser.add_argument(
        "--skip-s",
        type=arg_float(0, 1e7, unit="s"),
        default=0.0,
        metavar="S",
        help="leave out the first S seconds (estimator start-up)",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _fmt(v: float, nd: int = 4) -> str:
    return "-" if v != v else f"{v:.{nd}g}"


def format_accuracy(rows: list[TargetAccuracy]) -> str:
    """The demo's accuracy table."""
    lines = [
        "target   valid %  disp RMS x mm  y mm     px-equiv  NRMSE d %  v %     a %",
    ]
    for r in rows:
        lines.append(
            f"{r.target:<8} {100 * r.valid_share:7.1f}  {_fmt(r.rms_x_mm):<13}  "
            f"{_fmt(r.rms_y_mm):<7}  {_fmt(r.rms_px):<8}  {_fmt(r.nrmse_disp_pct):<9}  "
            f"{_fmt(r.nrmse_vel_pct):<6}  {_fmt(r.nrmse_acc_pct)}"
        )
    return "\n".join(lines)


def footprint(scene_json: str | Path | None) -> dict[str, float]:
    """``{target: mm_per_px}`` from a scene.json (empty when absent)."""
    import json

    from stvision.errors import InputError

    if scene_json is None or not Path(scene_json).is_file():
        return {}
    try:
        fp = json.loads(Path(scene_json).read_text()).get("pixel_footprint", {})
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {scene_json}: {exc}") from None
    return {k: float(v["mm_per_px"]) for k, v in fp.items() if "mm_per_px" in v}


def time_offset_s(result_csv: str | Path, truth_csv: str | Path) -> float:
    """Median of ``truth time_s - result time_s`` over the frames both files hold (NaN when
    none): 0 when the result is stamped at mid-exposure like the truth."""
    import numpy as np

    from stvision.evaluate import read_table

    res, tru = read_table(result_csv), read_table(truth_csv)
    d: list[np.ndarray] = []
    for name, r in res.items():
        if name in tru and "time_s" in r and "time_s" in tru[name]:
            _, ir, it = np.intersect1d(r["frame"], tru[name]["frame"], return_indices=True)
            d.append(tru[name]["time_s"][it] - r["time_s"][ir])
    if not d:
        return math.nan
    all_d = np.concatenate(d)
    all_d = all_d[np.isfinite(all_d)]
    return float(np.median(all_d)) if all_d.size else math.nan


def run(args: argparse.Namespace) -> int:
    import json

    from stvision.errors import InputError
    from stvision.evaluate import compare_to_truth

    for p in (args.result, args.truth):
        if not Path(p).is_file():
            raise InputError(f"file not found: {p}")
    scene = args.scene if args.scene is not None else Path(args.truth).with_name("scene.json")
    rows = compare_to_truth(args.result, args.truth, footprint(scene), skip_s=args.skip_s)
    if not rows:
        raise InputError(
            f"{args.result} and {args.truth} have no moving target and frame in common "
            "(a result of another scene?)"
        )
    dt = time_offset_s(args.result, args.truth)
    if args.json:
        print(json.dumps({"targets": [r.as_row() for r in rows], "time_offset_s": dt}, indent=1))
        return 0
    print(format_accuracy(rows))
    if math.isfinite(dt):
        note = (
            "the result's time_s is the truth's mid-exposure time"
            if abs(dt) < 1e-5
            else "a constant offset: the result is stamped at another point of the exposure "
            "(give the camera file exposure_s: see the README)"
        )
        print(f"time_s offset (truth - result): {dt * 1e3:+.3f} ms; {note}")
    return 0
