"""Tracking benchmark: accuracy and speed vs the anchor, and the recorded video's consistency.

Anchor: full-frame apriltag detection on every frame (apriltag-python defaults: decimate 2,
no blur), tag centre = mean of its four corners. Ours: ``stvision.track.make_tracker``.

Scenes (rendered with :mod:`stvision.synth`, see :func:`_render`): 720p, four tags (one
fixed), shake-table motion, mid-exposure truth.

- clean: ~75 px tags, noise sigma 1.5, lens blur 0.7 px.
- hard: ~37 px tags, noise sigma 3, lens blur 1.0 px + full-interval motion blur, lighting
  drift +-20 %, one tag occluded for 10 % of the clip; and the same frames through mp4v.

Metric: displacement RMS error in pixels (position minus its frame-0 value, against the
same for the truth projected through the true camera), over frames where the method
reports the tag (both methods' coverage reported).

Besides, :mod:`benchmarks.track_real`: the real clipboard photos and beam recording, a
re-acquisition scene and small tags.

Recorded video (the ``building-model-4storey`` dataset, in a ``shared/datasets/`` folder
beside the checkout; skipped when absent): share of the 28 dots valid in every frame, and
floor consistency: per floor, each dot's x (and y) displacement fitted to the mean
displacement of the other six with its own gain and offset; RMS of the residuals, and, as
diagnostics, with the floor's mean x, y displacement and in-plane rotation as regressors
(rotation during the pull is not a linear gain), per dot for the worst floor, and the same
metric on independent positions (darkness-weighted dot centroids, :func:`dark_centroids`):
where those reach the same figure, the excess over a linear gain is in the scene (the floor
twisting, the hand on the right-hand column), not in the tracker.
"""

from __future__ import annotations

import glob
import time
from pathlib import Path

import numpy as np

from stvision.records import Frame
from stvision.targets import load_targets
from stvision.track import make_tracker
from stvision.track.apriltag_tracker import corners_from_detection

REPO = Path(__file__).resolve().parents[1]
VIDEO = REPO.parent / "shared" / "datasets" / "building-model-4storey"


def _render(hard: bool, n: int):
    """Frames, truth tag-centre pixels (N, 4, 2), camera and targets of a synthetic scene.

    Scenes from :mod:`stvision.synth` (exact distortion, pixel-area integration, mid-exposure
    truth): 720p, the default four tags (reference ``ground``, ``table``, ``floor1``,
    ``floor2``). clean: ~75 px tags (``tag_mm`` 150), noise sigma 1.5, lens blur 0.7 px.
    hard: ~37 px tags (``tag_mm`` 75), noise sigma 3, lens blur 1.0 px, exposure = the
    whole frame interval (motion blur), lighting drift +-20 %, ``floor1`` occluded for 10 %
    of the clip.
    """
    from stvision.synth.render import SynthSource
    from stvision.synth.scene import SceneSpec

    if hard:
        spec = SceneSpec(
            noise_sigma=3.0,
            tag_mm=75.0,
            exposure=1.0,
            psf_px=1.0,
            gain_drift=0.2,
            gain_period_s=3.0,
            duration_s=n / 120.0,
            seed=12,
            occlusions=(("floor1", 0.4 * n / 120, 0.5 * n / 120),),
        )
    else:
        spec = SceneSpec(
            noise_sigma=1.5, gain_drift=0.0, exposure=0.3, psf_px=0.7, duration_s=n / 120, seed=11
        )
    src = SynthSource(spec)
    sc = src.scene
    names = [nm for nm, _ in spec.targets]
    frames, truth = [], []
    for i in range(len(src)):
        fr, _ = src.frame(i)
        t = float(spec.frame_time_s(i))
        frames.append(fr.image)
        truth.append([sc.target_center_px(nm, src.displacement_mm(nm, t)[0]) for nm in names])
    return sc.camera, sc.targets_config(), frames, np.array(truth)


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


#: Frames at the start of a track that fit the reference tag's model (ref_refine_frames):
#: a one-off start-up cost, timed apart from the steady state.
STARTUP_FRAMES = 30


def _run_ours(cam, cfg, frames, startup=None, **opts):
    """Positions and the steady-state tracking rate (frames/s after the start-up frames);
    the start-up time (s) goes into ``startup`` when given (a dict)."""
    trk = make_tracker(cfg, camera=cam, **opts)
    P = np.full((len(frames), len(cfg.targets), 2), np.nan)
    times = np.zeros(len(frames))
    for k, img in enumerate(frames):
        t0 = time.perf_counter()
        obs = trk.track(Frame(k, k / 30.0, img))
        times[k] = time.perf_counter() - t0
        for j, o in enumerate(obs):
            P[k, j] = (o.u_px, o.v_px)
    n0 = min(STARTUP_FRAMES, len(frames) // 2)
    if startup is not None:
        startup["s"] = float(times[:n0].sum())
    return P, (len(frames) - n0) / max(float(times[n0:].sum()), 1e-9)


def _run_anchor(frames, cfg):
    import apriltag

    det = apriltag.apriltag("tag36h11")
    P = np.full((len(frames), len(cfg.targets), 2), np.nan)
    t0 = time.perf_counter()
    for k, img in enumerate(frames):
        found = {d["id"]: d for d in det.detect(img)}
        for j, tid in enumerate(t.tag_id for t in cfg.targets):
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
    n = 90 if quick else 240
    return _clean_rows(n) + _hard_rows(n)


def _clean_rows(n: int) -> list[dict]:
    """The clean scene: accuracy, speed and start-up against the anchor, other modes."""
    rows = []
    cam, cfg, frames, truth = _render(False, n)
    start: dict = {}
    P, fps = _run_ours(cam, cfg, frames, startup=start)
    A, fps_a = _run_anchor(frames, cfg)
    r, cov = _disp_rms(P, truth)
    ra, cova = _disp_rms(A, truth)
    rows.append(
        _row(
            "clean 75px",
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
            "clean 75px",
            "tracking fps (720p, 4 tags), steady state",
            round(fps, 1),
            round(fps_a, 1),
            ">= 300 and >= 10x anchor",
            fps >= 300 and fps >= 10 * fps_a,
            ratio=round(fps / fps_a, 2),
        )
    )
    rows.append(
        _row(
            "clean 75px",
            f"start-up s (first {STARTUP_FRAMES} frames: detection + reference model fits)",
            round(start["s"], 3),
            None,
            "report",
            None,
        )
    )
    for label, opts in (("warp affine", {"warp": "affine"}), ("mode detect", {"mode": "detect"})):
        Po, fpo = _run_ours(cam, cfg, frames, **opts)
        ro, _ = _disp_rms(Po, truth)
        rows.append(
            _row(
                f"clean 75px {label}",
                "disp RMS px",
                round(ro, 4),
                round(ra, 4),
                "info",
                True,
                fps=round(fpo, 1),
            )
        )
    return rows


def _hard_rows(n: int) -> list[dict]:
    """The hard scene, as rendered and through mp4v: accuracy against the anchor."""
    import tempfile

    rows = []
    cam, cfg, frames, truth = _render(True, n)
    P, fps = _run_ours(cam, cfg, frames)
    A, fps_a = _run_anchor(frames, cfg)
    r, cov = _disp_rms(P, truth)
    ra, cova = _disp_rms(A, truth)
    rows.append(
        _row(
            "hard 37px",
            "disp RMS px",
            round(r, 4),
            round(ra, 4),
            "<= anchor",
            r <= ra,
            coverage=f"{cov:.2f}/{cova:.2f}",
        )
    )
    rows.append(_row("hard 37px", "tracking fps", round(fps, 1), round(fps_a, 1), "info", True))
    with tempfile.TemporaryDirectory() as tmp:
        dec, dec_fps = _mp4v(frames, Path(tmp))
    P, fps = _run_ours(cam, cfg, dec)
    A, fps_a = _run_anchor(dec, cfg)
    r, cov = _disp_rms(P, truth[: len(dec)])
    ra, cova = _disp_rms(A, truth[: len(dec)])
    rows.append(
        _row(
            "hard 37px mp4v",
            "disp RMS px",
            round(r, 4),
            round(ra, 4),
            "<= anchor",
            r <= ra,
            coverage=f"{cov:.2f}/{cova:.2f}",
        )
    )
    rows.append(
        _row("hard 37px mp4v", "decode fps (720p mp4v)", round(dec_fps, 1), None, "info", True)
    )
    return rows


def floor_consistency(
    P: np.ndarray, x0: np.ndarray, exclude: slice | None = None
) -> dict[str, np.ndarray]:
    """Per floor (7 consecutive targets): RMS of gain-fitted residuals (x, y; and with rotation).

    ``exclude``: frames left out of the RMS (not of the fit), for diagnostics.
    """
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
            r = np.array(res[k])
            if exclude is not None:
                f_ok = np.nonzero(ok)[0]
                r = r[:, ~((f_ok >= exclude.start) & (f_ok < exclude.stop))]
            out[k].append(float(np.sqrt(np.mean(np.square(r)))))
    return {k: np.array(v) for k, v in out.items()}


def dark_centroids(files: list[str], P: np.ndarray, r: int = 14) -> np.ndarray:
    """Independent positions: the darkness-weighted centroid of each dot near the track.

    Per frame and target, in the ``(2r+1)^2`` window centred on the tracked position
    rounded to a pixel: weight ``w = clip((white - g) / (white - min), 0, 1)`` with ``white``
    the window's 90th percentile, weights below 0.25 set to 0 (the white square's noise).
    A cross-check of the tracker that shares nothing with it but the window's place.
    """
    import cv2

    Q = np.full_like(P, np.nan)
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    for k, f in enumerate(files):
        g = cv2.imread(f, cv2.IMREAD_GRAYSCALE).astype(float)
        for j in range(P.shape[1]):
            if not np.all(np.isfinite(P[k, j])):
                continue
            cu, cv_ = (int(round(c)) for c in P[k, j])
            c = g[cv_ - r : cv_ + r + 1, cu - r : cu + r + 1]
            if c.shape != xx.shape:
                continue
            white, dark = np.percentile(c, 90), c.min()
            w = np.clip((white - c) / max(white - dark, 1e-9), 0.0, 1.0)
            w[w < 0.25] = 0.0
            Q[k, j] = (cu + (w * xx).sum() / w.sum(), cv_ + (w * yy).sum() / w.sum())
    return Q


def _per_dot(P: np.ndarray, floor: int) -> np.ndarray:
    """x residual RMS of each of the floor's 7 dots against the other six (own gain)."""
    D = P - P[0]
    idx = list(range(7 * floor, 7 * floor + 7))
    ok = np.isfinite(D[:, idx]).all(axis=(1, 2))
    out = []
    for i in idx:
        ref = D[ok][:, [j for j in idx if j != i], 0].mean(axis=1)
        A = np.stack([np.ones(ok.sum()), ref], axis=1)
        y = D[ok][:, i, 0]
        out.append(np.sqrt(np.mean((y - A @ np.linalg.lstsq(A, y, rcond=None)[0]) ** 2)))
    return np.array(out)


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
        return [_row("recorded video", "skipped (no shared/datasets)", None, None, "-", True)]
    P, fps, dfps = track_video(200 if quick else None)
    valid = np.isfinite(P[..., 0])
    cons = floor_consistency(P, P[0, :, 0])
    files = sorted(glob.glob(str(VIDEO / "frames" / "*.jpg")))[: P.shape[0]]
    Q = dark_centroids(files, P)
    cons_q = floor_consistency(Q, Q[0, :, 0])
    d = (P - P[0]) - (Q - Q[0])
    pull = floor_consistency(P, P[0, :, 0], exclude=slice(50, 87))
    label = f"recorded ({P.shape[0]} frames)"
    rows = [
        _row(
            label,
            "targets valid in every frame",
            int(valid.all(axis=0).sum()),
            None,
            "28",
            bool(valid.all()),
        ),
        *_consistency_rows(label, P, Q, cons, cons_q, pull, d),
        _row(
            label,
            "tracking fps (28 dots, 1300x2046)",
            round(fps, 1),
            None,
            "report",
            True,
            decode_fps=round(dfps, 1),
        ),
    ]
    return rows


def _consistency_rows(label, P, Q, cons, cons_q, pull, d) -> list[dict]:
    """Floor-consistency rows of the recorded video (tracker ``P``, dark centroids ``Q``)."""
    worst = int(np.argmax(cons["gain_x"]))
    right = 7 * worst + 6  # the floor's rightmost dot, on the column the hand touches
    return [
        _row(
            label,
            "worst floor x RMS px (own gain)",
            round(float(cons["gain_x"].max()), 3),
            None,
            "<= 0.2",
            bool(cons["gain_x"].max() <= 0.2),
            per_floor=np.round(cons["gain_x"], 3).tolist(),
        ),
        _row(
            label,
            "worst floor y RMS px (own gain)",
            round(float(cons["gain_y"].max()), 3),
            None,
            "info",
            True,
            per_floor=np.round(cons["gain_y"], 3).tolist(),
        ),
        _row(
            label,
            "worst floor x/y RMS px (gain + floor rotation)",
            round(float(max(cons["rot_x"].max(), cons["rot_y"].max())), 3),
            None,
            "info",
            True,
            per_floor_x=np.round(cons["rot_x"], 3).tolist(),
            per_floor_y=np.round(cons["rot_y"], 3).tolist(),
        ),
        _row(
            label,
            "cross-check: worst floor x RMS px (own gain) of independent dark centroids",
            round(float(cons_q["gain_x"].max()), 3),
            None,
            "diagnostic",
            True,
            per_floor=np.round(cons_q["gain_x"], 3).tolist(),
            tracker_minus_centroid_rms_px=round(float(np.sqrt(np.nanmean(d**2))), 3),
        ),
        _row(
            label,
            "worst floor: x RMS px (own gain) per dot, left to right",
            round(float(cons["gain_x"].max()), 3),
            None,
            "diagnostic",
            True,
            floor=worst,
            per_dot=np.round(_per_dot(P, worst), 3).tolist(),
            rightmost_dot_per_dot_centroids=round(float(_per_dot(Q, worst)[6]), 3),
            rightmost_dot=right,
        ),
        _row(
            label,
            "floor x RMS px (own gain) w/o the pull, frames 50-86",
            round(float(pull["gain_x"].max()), 3),
            None,
            "diagnostic",
            True,
            per_floor=np.round(pull["gain_x"], 3).tolist(),
        ),
    ]


def run(quick: bool = False) -> list[dict]:
    """All rows of the tracking benchmark (the real photos and hard synthetic cases:
    :mod:`benchmarks.track_real`)."""
    from benchmarks.track_real import real_rows

    return _scenes(quick) + _video(quick) + real_rows(quick)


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
            f"{'-' if row['pass'] is None else 'PASS' if row['pass'] else 'FAIL'} {extra or ''}"
        )
