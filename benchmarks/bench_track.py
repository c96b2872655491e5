"""Tracking benchmark: accuracy and speed vs the anchor, and the recorded video's consistency.

Anchor: full-frame apriltag detection on every frame (apriltag-python defaults: decimate 2,
no blur), tag centre = mean of its four corners. Ours: ``stvision.track.make_tracker``.

Scenes (rendered with :mod:`stvision.track.testing`: exact distortion, pixel-area
integration): 720p, four tags (one fixed), sinusoidal in-plane motion.

- clean: ~77 px tags, noise sigma 1.5, optical blur 0.7 px.
- hard: ~38 px tags, noise sigma 3, optical blur 1.0 px + motion blur, lighting gain drift
  1.0 -> 0.75, one tag occluded for a window of frames; and the same frames through mp4v.

Metric: displacement RMS error in pixels (position minus its frame-0 value, against the
same for the truth projected through the true camera), over frames where the method
reports the tag (both methods' coverage reported).

Recorded video (``../shared/datasets/building-model-4storey``): share of the 28 dots valid in
every frame, and floor consistency: per floor, each dot's x (and y) displacement fitted to
the mean displacement of the other six with its own gain and offset; RMS of the residuals
(the issue's metric), and, as a diagnostic, with the floor's mean x, y displacement and
in-plane rotation as regressors (rotation during the pull is not a linear gain).
"""

from __future__ import annotations

import glob
import time
from pathlib import Path

import numpy as np

from stvision.records import Frame
from stvision.targets import load_targets, parse_targets
from stvision.track import make_tracker
from stvision.track.apriltag_tracker import corners_from_detection
from stvision.track.testing import TagScene, default_camera

REPO = Path(__file__).resolve().parents[1]
VIDEO = REPO.parent / "shared" / "datasets" / "building-model-4storey"
TAGS = [
    ("ref", 0, (-380.0, -180.0)),
    ("t1", 1, (380.0, -180.0)),
    ("t2", 2, (-380.0, 180.0)),
    ("t3", 3, (380.0, 200.0)),
]


def _motion(k: int, amp: float) -> dict[str, tuple[float, float]]:
    d = {"ref": (0.0, 0.0)}
    for j, (n, _, _) in enumerate(TAGS[1:], start=1):
        d[n] = (amp * np.sin(0.11 * k + j), 0.6 * amp * np.sin(0.07 * k + 2 * j))
    return d


def _render(size_mm: float, n: int, hard: bool, seed: int):
    cam = default_camera()
    sc = TagScene.with_tags(cam, TAGS, size_mm, 1500.0, travel_mm=25.0, S=4, seed=seed)
    rng = np.random.default_rng(seed)
    frames, truth = [], []
    amp = 15.0
    for k in range(n):
        d = _motion(k, amp)
        if hard:
            d1 = _motion(k + 0.5, amp)
            d0 = _motion(k - 0.5, amp)
            mot = {t: (0.5 * (d1[t][0] - d0[t][0]), 0.5 * (d1[t][1] - d0[t][1])) for t in d}
            occ = {"t2": 0.6} if n // 2 <= k < n // 2 + 10 else None
            gain = 1.0 - 0.25 * k / max(n - 1, 1)
            img = sc.render(
                d, noise=3.0, blur_px=1.0, gain=gain, motion_mm=mot, occlude=occ, rng=rng
            )
        else:
            img = sc.render(d, noise=1.5, blur_px=0.7, rng=rng)
        frames.append(img)
        truth.append([sc.truth_px(t, d[t]) for t, _, _ in TAGS])
    cfg = parse_targets(
        {
            "targets": [
                {
                    "name": t,
                    "tag_id": i,
                    "size_mm": size_mm,
                    **({"role": "reference"} if t == "ref" else {}),
                }
                for t, i, _ in TAGS
            ]
        }
    )
    return cam, cfg, frames, np.array(truth)


def _mp4v(frames: list[np.ndarray], tmp: Path) -> tuple[list[np.ndarray], float]:
    import cv2

    path = tmp / "hard_mp4v.mp4"
    h, w = frames[0].shape
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h), isColor=False)
    for f in frames:
        vw.write(f)
    vw.release()
    cap = cv2.VideoCapture(str(path))
    out = []
    t0 = time.perf_counter()
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img)
    dt = time.perf_counter() - t0
    return out, len(out) / max(dt, 1e-9)


def _run_ours(cam, cfg, frames):
    trk = make_tracker(cfg, camera=cam)
    P = np.full((len(frames), len(TAGS), 2), np.nan)
    t0 = time.perf_counter()
    for k, img in enumerate(frames):
        for j, o in enumerate(trk.track(Frame(k, k / 30.0, img))):
            P[k, j] = (o.u_px, o.v_px)
    return P, len(frames) / (time.perf_counter() - t0)


def _run_anchor(frames):
    import apriltag

    det = apriltag.apriltag("tag36h11")
    P = np.full((len(frames), len(TAGS), 2), np.nan)
    t0 = time.perf_counter()
    for k, img in enumerate(frames):
        found = {d["id"]: d for d in det.detect(img)}
        for j, (_, tid, _) in enumerate(TAGS):
            if tid in found:
                P[k, j] = corners_from_detection(found[tid]).mean(axis=0)
    return P, len(frames) / (time.perf_counter() - t0)


def _disp_rms(P: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Displacement RMS (px) over moving tags and valid frames, and coverage."""
    e = (P - P[0]) - (truth - truth[0])
    e = e[:, 1:]  # moving tags
    ok = np.isfinite(e).all(axis=2)
    return float(np.sqrt(np.mean(e[ok] ** 2) * 2)), float(ok.mean())


def _row(bench, metric, ours, anchor, target, passed, **extra):
    return {
        "benchmark": bench,
        "metric": metric,
        "ours": ours,
        "anchor": anchor,
        "target": target,
        "pass": passed,
        **extra,
    }


def _scenes(quick: bool) -> list[dict]:
    import tempfile

    n = 40 if quick else 120
    rows = []
    cam, cfg, frames, truth = _render(100.0, n, hard=False, seed=1)
    P, fps = _run_ours(cam, cfg, frames)
    A, fps_a = _run_anchor(frames)
    r, cov = _disp_rms(P, truth)
    ra, cova = _disp_rms(A, truth)
    rows.append(
        _row(
            "clean 77px",
            "disp RMS px",
            round(r, 4),
            round(ra, 4),
            "<= 0.01 and <= anchor",
            r <= 0.01 and r <= ra,
            coverage=f"{cov:.2f}/{cova:.2f}",
        )
    )
    rows.append(
        _row(
            "clean 77px",
            "tracking fps (720p, 4 tags)",
            round(fps, 1),
            round(fps_a, 1),
            ">= 300 and >= 10x anchor",
            fps >= 300 and fps >= 10 * fps_a,
            ratio=round(fps / fps_a, 2),
        )
    )
    cam, cfg, frames, truth = _render(50.0, n, hard=True, seed=2)
    P, fps = _run_ours(cam, cfg, frames)
    A, fps_a = _run_anchor(frames)
    r, cov = _disp_rms(P, truth)
    ra, cova = _disp_rms(A, truth)
    rows.append(
        _row(
            "hard 38px",
            "disp RMS px",
            round(r, 4),
            round(ra, 4),
            "<= anchor",
            r <= ra,
            coverage=f"{cov:.2f}/{cova:.2f}",
        )
    )
    rows.append(_row("hard 38px", "tracking fps", round(fps, 1), round(fps_a, 1), "info", True))
    with tempfile.TemporaryDirectory() as tmp:
        dec, dec_fps = _mp4v(frames, Path(tmp))
    P, fps = _run_ours(cam, cfg, dec)
    A, fps_a = _run_anchor(dec)
    r, cov = _disp_rms(P, truth[: len(dec)])
    ra, cova = _disp_rms(A, truth[: len(dec)])
    rows.append(
        _row(
            "hard 38px mp4v",
            "disp RMS px",
            round(r, 4),
            round(ra, 4),
            "<= anchor",
            r <= ra,
            coverage=f"{cov:.2f}/{cova:.2f}",
        )
    )
    rows.append(
        _row("hard 38px mp4v", "decode fps (720p mp4v)", round(dec_fps, 1), None, "info", True)
    )
    return rows


def floor_consistency(P: np.ndarray, x0: np.ndarray) -> dict[str, np.ndarray]:
    """Per floor (7 consecutive targets): RMS of gain-fitted residuals (x, y; and with rotation)."""
    D = P - P[0]
    out = {"gain_x": [], "gain_y": [], "rot_x": [], "rot_y": []}
    for fl in range(P.shape[1] // 7):
        idx = list(range(7 * fl, 7 * fl + 7))
        res = {k: [] for k in out}
        for i in idx:
            oth = [j for j in idx if j != i]
            ok = np.isfinite(D[:, idx]).all(axis=(1, 2))
            refx, refy = D[ok][:, oth, 0].mean(axis=1), D[ok][:, oth, 1].mean(axis=1)
            xo = x0[oth] - x0[oth].mean()
            rot = np.polyfit(xo, D[ok][:, oth, 1].T, 1)[0]
            one = np.ones(ok.sum())
            for ax, ref in ((0, refx), (1, refy)):
                y = D[ok][:, i, ax]
                A = np.stack([one, ref], axis=1)
                res[f"gain_{'xy'[ax]}"].append(y - A @ np.linalg.lstsq(A, y, rcond=None)[0])
                A2 = np.stack([one, refx, refy, rot], axis=1)
                res[f"rot_{'xy'[ax]}"].append(y - A2 @ np.linalg.lstsq(A2, y, rcond=None)[0])
        for k in out:
            out[k].append(float(np.sqrt(np.mean(np.square(res[k])))))
    return {k: np.array(v) for k, v in out.items()}


def track_video(n: int | None = None) -> tuple[np.ndarray, float, float]:
    """Track the recorded video; returns positions (N, 28, 2), tracking fps, decode fps."""
    import cv2

    cfg = load_targets(REPO / "datasets" / "building-model-4storey.targets.yaml")
    trk = make_tracker(cfg)
    files = sorted(glob.glob(str(VIDEO / "frames" / "*.jpg")))[:n]
    P = np.full((len(files), len(cfg.targets), 2), np.nan)
    t_tr = t_dec = 0.0
    for k, f in enumerate(files):
        t0 = time.perf_counter()
        g = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
        t1 = time.perf_counter()
        for j, o in enumerate(trk.track(Frame(k, k / 20.0, g))):
            P[k, j] = (o.u_px, o.v_px)
        t_dec += t1 - t0
        t_tr += time.perf_counter() - t1
    return P, len(files) / t_tr, len(files) / t_dec


def _video(quick: bool) -> list[dict]:
    if not VIDEO.is_dir():
        return [_row("recorded video", "skipped (no ../shared)", None, None, "-", True)]
    P, fps, dfps = track_video(200 if quick else None)
    valid = np.isfinite(P[..., 0])
    cons = floor_consistency(P, P[0, :, 0])
    n = P.shape[0]
    rows = [
        _row(
            f"recorded ({n} frames)",
            "targets valid in every frame",
            int(valid.all(axis=0).sum()),
            None,
            "28",
            bool(valid.all()),
        ),
        _row(
            f"recorded ({n} frames)",
            "worst floor x RMS px (own gain)",
            round(float(cons["gain_x"].max()), 3),
            None,
            "<= 0.2",
            bool(cons["gain_x"].max() <= 0.2),
            per_floor=np.round(cons["gain_x"], 3).tolist(),
        ),
        _row(
            f"recorded ({n} frames)",
            "worst floor y RMS px (own gain)",
            round(float(cons["gain_y"].max()), 3),
            None,
            "info",
            True,
            per_floor=np.round(cons["gain_y"], 3).tolist(),
        ),
        _row(
            f"recorded ({n} frames)",
            "worst floor x/y RMS px (gain + floor rotation)",
            round(float(max(cons["rot_x"].max(), cons["rot_y"].max())), 3),
            None,
            "info",
            True,
            per_floor_x=np.round(cons["rot_x"], 3).tolist(),
            per_floor_y=np.round(cons["rot_y"], 3).tolist(),
        ),
        _row(
            f"recorded ({n} frames)",
            "tracking fps (28 dots, 1300x2046)",
            round(fps, 1),
            None,
            "report",
            True,
            decode_fps=round(dfps, 1),
        ),
    ]
    return rows


def run(quick: bool = False) -> list[dict]:
    """All rows of the tracking benchmark."""
    return _scenes(quick) + _video(quick)


if __name__ == "__main__":
    import sys

    for row in run(quick="--quick" in sys.argv):
        extra = {
            k: v
            for k, v in row.items()
            if k not in ("benchmark", "metric", "ours", "anchor", "target", "pass")
        }
        print(
            f"{row['benchmark']:<22} {row['metric']:<46} ours={row['ours']!s:<8} "
            f"anchor={row['anchor']!s:<8} target={row['target']:<24} "
            f"{'PASS' if row['pass'] else 'FAIL'} {extra if extra else ''}"
        )
