"""Calibration benchmark: our pipeline vs plain OpenCV on the same synthetic board views.

~18 views of a 9x6 checkerboard (30 mm squares) rendered by :mod:`calib.render` (exact
distortion, 16 samples per pixel, blur 0.7 px, noise sigma 2 grey levels) through a known
1280x720 camera with strong barrel distortion. *Ours*: :class:`calib.detect.Detector` +
:func:`calib.solve.calibrate` (5-coefficient model). *Anchor*: plain
``cv2.findChessboardCorners`` + ``cv2.calibrateCamera`` (its standard deviations from
``cv2.calibrateCameraExtended`` on the same corners, same 5-coefficient model).

Real views (when a ``shared/datasets/real`` folder sits beside the checkout): OpenCV's 13
``left*.jpg`` (9x6 inner corners, the outer squares cut short by the board's edge). *Ours*: the
same pipeline; *anchor*: OpenCV's own published result (``left_intrinsics.yml``, RMS 0.393 px)
and, measured in this run, the OpenCV tutorial recipe (``findChessboardCorners`` + an 11x11
``cornerSubPix`` + ``calibrateCameraExtended``). Rows: corners used, RMS, and the std's agreement
with the leave-one-view-out spread (ours: linearised / re-solved; anchor: the formal std /
re-solved leave-one-view-out spread of the anchor's own corners).

Run: ``python -m benchmarks.bench_calib [--quick]``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "real"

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
    rows.append(_ratio_row(cal))
    for x in rows:
        x["metric"] = "synthetic: " + x["metric"]
    return rows + real_rows()


def _ratio_row(cal) -> dict:
    """The agreement of the linearised and the re-solved leave-one-view-out std."""
    r = cal.std_ratio()
    return {
        "benchmark": "calib",
        "metric": "std LOO-lin / LOO (min..max)",
        "ours": f"{min(r.values()):.2f}..{max(r.values()):.2f}",
        "anchor": "-",
        "target": "1/1.5..1.5",
        "pass": all(1 / 1.5 <= x <= 1.5 for x in r.values()),
    }


def _tutorial(files: list[Path], pattern: tuple[int, int], square: float):
    """The OpenCV tutorial recipe on the real views: corners, its calibration and formal std."""
    import cv2

    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square
    O, I = [], []
    for f in files:
        g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        ok, c = cv2.findChessboardCorners(g, pattern)
        if ok:
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
            O.append(obj)
            I.append(cv2.cornerSubPix(g, c, (11, 11), (-1, -1), crit))
    rms, K, D, _, _, std, _, _ = cv2.calibrateCameraExtended(O, I, (640, 480), None, None)
    n = len(O)
    loo = []
    for i in range(n):
        keep = [j for j in range(n) if j != i]
        _, Ki, Di, _, _ = cv2.calibrateCamera(
            [O[j] for j in keep], [I[j] for j in keep], (640, 480), None, None
        )
        loo.append([Ki[0, 0], Ki[1, 1], Ki[0, 2], Ki[1, 2], *Di.ravel()[:5]])
    L = np.array(loo)
    jack = np.sqrt((n - 1) / n * np.sum((L - L.mean(axis=0)) ** 2, axis=0))
    return float(rms), n * obj.shape[0], np.ravel(std)[:9] / jack


def real_rows() -> list[dict]:
    """OpenCV's real sample views: ours beside OpenCV's published result and its tutorial."""
    import cv2

    from calib.boards import Checkerboard
    from calib.detect import Detector
    from calib.solve import calibrate

    folder = REAL / "opencv-chessboard-left"
    files = sorted(folder.glob("left*.jpg"))
    rows: list[dict] = []

    def row(metric, o, a, target, ok):
        rows.append(
            {
                "benchmark": "calib",
                "metric": "OpenCV sample: " + metric,
                "ours": o,
                "anchor": a,
                "target": target,
                "pass": ok,
            }
        )

    if not files:
        row("skipped (no shared/datasets/real)", "-", "-", "-", None)
        return rows
    fs = cv2.FileStorage(str(folder / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    published = fs.getNode("avg_reprojection_error").real()
    fs.release()
    det = Detector(Checkerboard((9, 6), 25.0))
    dets = [det.detect(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), f.name) for f in files]
    cal = calibrate(dets, (640, 480), "pinhole")
    found = sum(d.n + d.dropped_ids.size for d in dets)
    t_rms, t_n, t_ratio = _tutorial(files, (9, 6), 25.0)
    frac = cal.n_points / found
    row(
        "corners used",
        f"{cal.n_points}/{found} ({frac:.1%})",
        f"{t_n}/{t_n} (tutorial)",
        ">= 98 %",
        frac >= 0.98,
    )
    row(
        "RMS reprojection px",
        round(cal.rms_px, 3),
        f"{published:.3f} published, {t_rms:.3f} tutorial",
        "<= 0.22",
        cal.rms_px <= 0.22,
    )
    r = cal.std_ratio()
    row(
        "std / leave-one-view-out (min..max over 9)",
        f"{min(r.values()):.2f}..{max(r.values()):.2f} (LOO-lin / LOO)",
        f"{t_ratio.min():.2f}..{t_ratio.max():.2f} (formal / LOO)",
        "1/1.5..1.5",
        all(1 / 1.5 <= x <= 1.5 for x in r.values()),
    )
    formal = (
        [cal.std_formal[k] / cal.std_jackknife[k] for k in cal.std_formal]
        if cal.std_jackknife
        else []
    )
    if formal:
        row(
            "our formal std / LOO (min..max)",
            f"{min(formal):.2f}..{max(formal):.2f}",
            "-",
            "(why the formal one is not used)",
            None,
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
