"""Calibration benchmark: our pipeline vs plain OpenCV on the same synthetic board views.

~18 views of a 9x6 checkerboard (30 mm squares) rendered by :mod:`calib.render` (exact
distortion, 16 samples per pixel, blur 0.7 px, noise sigma 2 grey levels) through a known
1280x720 camera with strong barrel distortion. *Ours*: :class:`calib.detect.Detector` +
:func:`calib.solve.calibrate` (5-coefficient model). *Anchor*: plain
``cv2.findChessboardCorners`` + ``cv2.calibrateCamera`` (its standard deviations from
``cv2.calibrateCameraExtended`` on the same corners, same 5-coefficient model).

Run: ``python -m benchmarks.bench_calib [--quick]``.
"""

from __future__ import annotations

import sys
import time

import numpy as np

TRUTH_K = [[1000.0, 0.0, 645.0], [0.0, 1002.0, 355.0], [0.0, 0.0, 1.0]]
TRUTH_D = [-0.28, 0.10, 0.0005, -0.0003, 0.0]
KEYS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def _views(quick: bool):
    from calib.boards import Checkerboard
    from stvision.camera import CameraModel
    from stvision.synth.calibration import random_poses, render_view

    cam = CameraModel(1280, 720, TRUTH_K, TRUTH_D)
    board = Checkerboard((9, 6), 30.0)
    rng = np.random.default_rng(2024)
    n = 10 if quick else 18
    poses = random_poses(board, cam, n, rng, fill=(0.35, 0.7), max_tilt_deg=40)
    S = 2 if quick else 4
    imgs = [
        render_view(board, cam, r, t, S=S, blur_px=0.7, noise_sigma=2.0, rng=rng).image
        for r, t in poses
    ]
    return cam, board, imgs


def _plain(board, imgs, size):
    import cv2

    obj_all = board.object_points()[1].astype(np.float32)
    obj, img = [], []
    for im in imgs:
        ok, c = cv2.findChessboardCorners(im, board.inner_corners)
        if ok:
            obj.append(obj_all.reshape(-1, 1, 3))
            img.append(c)
    rms, K, D, _, _, std, _, _ = cv2.calibrateCameraExtended(obj, img, size, None, None)
    vals = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *D.ravel()[:5]]
    return (
        dict(zip(KEYS, map(float, vals), strict=True)),
        dict(zip(KEYS, map(float, np.ravel(std)[:9]), strict=True)),
        float(rms),
        len(obj),
    )


def run(quick: bool = False) -> list[dict]:
    """Render, calibrate both ways, compare with the truth; one row per metric."""
    from calib.detect import Detector
    from calib.solve import calibrate

    t0 = time.perf_counter()
    cam, board, imgs = _views(quick)
    t_render = time.perf_counter() - t0
    truth = dict(zip(KEYS, [cam.fx, cam.fy, cam.cx, cam.cy, *TRUTH_D], strict=True))

    t0 = time.perf_counter()
    det = Detector(board)
    dets = [det.detect(im, f"view{k:02d}") for k, im in enumerate(imgs)]
    cal = calibrate([d for d in dets if d.ok], cam.size, "pinhole")
    t_ours = time.perf_counter() - t0
    ours, ours_std = cal.params, cal.std

    t0 = time.perf_counter()
    plain, plain_std, plain_rms, plain_n = _plain(board, imgs, cam.size)
    t_plain = time.perf_counter() - t0

    def inside(p, s):
        return sum(abs(p[k] - truth[k]) <= 3 * s[k] for k in KEYS)

    rows = []

    def row(metric, o, a, target, ok):
        rows.append(
            {
                "benchmark": "calib",
                "metric": metric,
                "ours": o,
                "anchor": a,
                "target": target,
                "pass": bool(ok),
            }
        )

    for k in ("fx", "fy"):
        eo = 100 * abs(ours[k] / truth[k] - 1)
        ea = 100 * abs(plain[k] / truth[k] - 1)
        row(f"{k} error %", round(eo, 4), round(ea, 4), "<= 0.2", eo <= 0.2)
    for k in ("cx", "cy"):
        eo, ea = abs(ours[k] - truth[k]), abs(plain[k] - truth[k])
        row(f"{k} error px", round(eo, 3), round(ea, 3), "<= 2", eo <= 2)
    eo, ea = abs(ours["k1"] - truth["k1"]), abs(plain["k1"] - truth["k1"])
    row("k1 error", round(eo, 5), round(ea, 5), "<= 0.01", eo <= 0.01)
    row(
        "RMS reprojection px",
        round(cal.rms_px, 4),
        round(plain_rms, 4),
        "<= 0.1",
        cal.rms_px <= 0.1,
    )
    io, ia = inside(ours, ours_std), inside(plain, plain_std)
    row(
        "params with truth in 3-sigma",
        f"{io}/{len(KEYS)}",
        f"{ia}/{len(KEYS)}",
        f"{len(KEYS)}/{len(KEYS)}",
        io == len(KEYS),
    )
    for k in ("fx", "cx", "k1"):
        zo = abs(ours[k] - truth[k]) / ours_std[k]
        za = abs(plain[k] - truth[k]) / plain_std[k]
        row(f"{k} |error| / std", round(zo, 2), round(za, 2), "<= 3", zo <= 3)
    row("views used", len(cal.views), plain_n, f"{len(imgs)} rendered", True)
    row("points rejected", cal.n_rejected_points, 0, "-", True)
    row(
        "time s (detect + solve)",
        round(t_ours, 2),
        round(t_plain, 2),
        f"render {t_render:.0f}",
        True,
    )
    return rows


def _print(rows: list[dict]) -> None:
    cols = ["metric", "ours", "anchor", "target", "pass"]
    w = [max(len(c), *(len(str(r[c])) for r in rows)) for c in cols]
    print("calibration: ours (calib/) vs anchor (plain findChessboardCorners + calibrateCamera)")
    print("  ".join(c.ljust(x) for c, x in zip(cols, w, strict=True)))
    for r in rows:
        print("  ".join(str(r[c]).ljust(x) for c, x in zip(cols, w, strict=True)))


if __name__ == "__main__":
    _print(run(quick="--quick" in sys.argv))
