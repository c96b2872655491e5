"""Tracking rows on real photos and on the hard synthetic cases (part of ``bench_track``).

- **clipboard** (``shared/datasets/real/apriltag-clipboard``, 10 webcam frames, ~30 tag36h11
  tags of 12-41 px): sightings of our tracker (default mode and ``--track detect``) against
  the plain ``apriltag`` detector with its defaults (171 sightings); a sighting is false when
  it is more than 0.3 tag spacings from where the clipboard's 6 x 5 grid puts its ID (a
  homography fitted robustly to the plain detector's and OpenCV's ArUco detector's sightings).
- **beam** (``shared/datasets/real/pyidi-beam-showcase``, 75 frames 640 x 40 of a vibrating
  beam with horizontal bands): templates on the band: refused without ``axes``; with
  ``axes: [y]``, y against an independent Lucas-Kanade (:func:`lucas_kanade_y`: one-parameter
  Gauss-Newton with gain and offset on the raw images, no pre-filter) on the same windows.
- **re-acquisition** (rendered): a tag hidden for 1 s while it turns 20 degrees and the light
  halves; frames from its reappearance to its first valid observation, ours beside the plain
  detector run on every frame.
- **small tags** (rendered, 16, 20 and 28 px): tags found in the first frame and displacement
  RMS against the truth, ours beside the plain detector's corner means.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stvision.records import Frame
from stvision.targets import parse_targets
from stvision.track import make_tracker
from stvision.track.apriltag_tracker import corners_from_detection

__all__ = ["real_rows", "lucas_kanade_y", "grid_truth"]

REAL = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "real"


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


def grid_truth(img: np.ndarray) -> tuple[np.ndarray, float]:
    """Where the clipboard's grid (id = 5 column + row) puts each of its 30 tags, and the
    grid spacing (px), from the plain detector's and the ArUco detector's sightings."""
    import apriltag
    import cv2

    G, I = [], []
    for d in apriltag.apriltag("tag36h11").detect(img):
        G.append([d["id"] // 5, d["id"] % 5])
        I.append(corners_from_detection(d).mean(axis=0))
    dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    c, ids, _ = cv2.aruco.ArucoDetector(dic).detectMarkers(img)
    for cc, i in zip(c, [] if ids is None else ids.ravel(), strict=False):
        if i < 30:
            G.append([i // 5, i % 5])
            I.append(cc.reshape(4, 2).mean(axis=0))
    H, _ = cv2.findHomography(np.array(G, float), np.array(I, float), cv2.RANSAC, 3.0)
    T = cv2.perspectiveTransform(np.array([[[i // 5, i % 5] for i in range(30)]], float), H)[0]
    return T, float(np.median(np.linalg.norm(np.diff(T.reshape(6, 5, 2), axis=1), axis=2)))


def _clipboard_rows() -> list[dict]:
    import apriltag
    import cv2

    files = sorted((REAL / "apriltag-clipboard").glob("clipboard*.png"))
    if not files:
        return [_row("clipboard", "skipped (no shared/datasets/real)", None, None, "-", None)]
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    cfg = parse_targets(
        {
            "targets": [{"name": f"t{i}", "tag_id": i, "size_mm": 20} for i in range(30)],
            "scale_mm_per_px": 1.0,
        }
    )
    det = apriltag.apriltag("tag36h11")
    plain = [
        {d["id"]: corners_from_detection(d).mean(axis=0) for d in det.detect(g)} for g in frames
    ]
    truth = [grid_truth(g) for g in frames]
    n_plain = sum(len(p) for p in plain)
    n_plain_false = sum(
        int(np.hypot(*(c - truth[k][0][i])) > 0.3 * truth[k][1])
        for k, p in enumerate(plain)
        for i, c in p.items()
        if i < 30
    )
    rows = []
    for label, mode in (("default (ecc)", "ecc"), ("--track detect", "full")):
        trk = make_tracker(cfg, mode=mode)
        hits = ours = false = 0
        for k, g in enumerate(frames):
            obs = trk.track(Frame(k, k / 10, g))
            T, sp = truth[k]
            for j, o in enumerate(obs):
                if o.valid:
                    ours += 1
                    false += int(np.hypot(o.u_px - T[j, 0], o.v_px - T[j, 1]) > 0.3 * sp)
            for i, c in plain[k].items():
                o = obs[i]
                hits += int(o.valid and np.hypot(o.u_px - c[0], o.v_px - c[1]) < 2.0)
        rows.append(
            _row(
                f"clipboard (real) {label}",
                "recall of the plain detector's sightings; false sightings",
                f"{hits}/{n_plain} ({hits / n_plain:.1%}); {false} false",
                f"{n_plain} sightings, {n_plain_false} false",
                ">= 95 %, 0 false",
                hits >= 0.95 * n_plain and false == 0,
                all_sightings=ours,
            )
        )
    return rows


def lucas_kanade_y(ref: np.ndarray, img: np.ndarray, box: tuple[int, int, int, int]) -> float:
    """Vertical shift of ``img`` against ``ref`` in ``box`` (x, y, w, h): Gauss-Newton on
    ``img(x, y + d) = a ref(x, y) + b`` with the reference's central-difference gradient."""
    import cv2

    x0, y0, w, h = box
    ref = ref.astype(np.float32)
    img = img.astype(np.float32)
    T = ref[y0 : y0 + h, x0 : x0 + w].astype(np.float64).ravel()
    gy = 0.5 * (ref[y0 + 1 : y0 + h + 1, x0 : x0 + w] - ref[y0 - 1 : y0 + h - 1, x0 : x0 + w])
    gy = gy.astype(np.float64).ravel()
    xs, ys = np.meshgrid(
        np.arange(x0, x0 + w, dtype=np.float32), np.arange(y0, y0 + h, dtype=np.float32)
    )
    A = np.stack([T, np.ones_like(T)], axis=1)
    d = 0.0
    for _ in range(30):
        I = cv2.remap(img, xs, ys + np.float32(d), cv2.INTER_LINEAR).astype(np.float64).ravel()
        r = I - A @ np.linalg.lstsq(A, I, rcond=None)[0]
        step = -float(gy @ r) / float(gy @ gy)
        d += step
        if abs(step) < 1e-6:
            break
    return d


def _beam_rows() -> list[dict]:
    import cv2

    from stvision.errors import ConfigError

    files = sorted((REAL / "pyidi-beam-showcase").glob("f*.png"))
    if not files:
        return [_row("beam", "skipped (no shared/datasets/real)", None, None, "-", None)]
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    xs = (100, 250, 400, 550)
    items = [{"name": f"p{x}", "template": {"center_px": [x, 20], "size_px": 24}} for x in xs]
    refused = 0
    for it in items:
        try:
            make_tracker(parse_targets({"targets": [it], "scale_mm_per_px": 1.0})).track(
                Frame(0, 0.0, frames[0])
            )
        except ConfigError:
            refused += 1
    cfg = parse_targets(
        {"targets": [{**it, "axes": ["y"]} for it in items], "scale_mm_per_px": 1.0}
    )
    from stvision.pipeline import ExtractOptions, run_offline

    trk = make_tracker(cfg)
    P = np.array([[o.v_px for o in trk.track(Frame(k, k / 150, g))] for k, g in enumerate(frames)])
    res = run_offline(
        [Frame(k, k / 150, g) for k, g in enumerate(frames)],
        make_tracker(cfg),
        cfg,
        None,
        options=ExtractOptions(estimate=False),
    )
    x_empty = bool(np.all(np.isnan(res.measured_mm[..., 0])))
    y_full = bool(np.all(np.isfinite(res.measured_mm[..., 1])))
    L = np.array([[lucas_kanade_y(frames[0], g, (x - 12, 8, 24, 24)) for x in xs] for g in frames])
    ours = P - P[0]
    diff = ours - L
    rms_diff = float(np.sqrt(np.mean(diff**2)))
    return [
        _row(
            "beam (real)",
            "templates on a band refused without axes",
            f"{refused}/{len(xs)}",
            None,
            f"{len(xs)}/{len(xs)}",
            refused == len(xs),
        ),
        _row(
            "beam (real) axes: [y]",
            "y vs independent Lucas-Kanade, RMS difference px",
            round(rms_diff, 4),
            f"LK: y RMS {np.sqrt(np.mean((L - L.mean(axis=0)) ** 2)):.3f}, "
            f"p2p {np.ptp(L, axis=0).mean():.2f} px",
            "<= 0.01",
            rms_diff <= 0.01,
            per_point=np.round(np.sqrt(np.mean(diff**2, axis=0)), 4).tolist(),
            valid=f"{int(np.isfinite(P).sum())}/{P.size}",
        ),
        _row(
            "beam (real) axes: [y]",
            "extraction output: x empty, y in every frame",
            f"x empty {x_empty}, y full {y_full}",
            None,
            "both",
            x_empty and y_full,
        ),
    ]


def _reacquire_row() -> dict:
    import apriltag

    from stvision.synth.tagscene import TagScene, default_camera

    cam = default_camera(960, 540)
    tags = [("ref", 0, (-300.0, -150.0)), ("a", 1, (300.0, -150.0))]
    sc = TagScene.with_tags(cam, tags, 100.0, 1500.0, travel_mm=15.0, S=2, seed=0)
    cfg = parse_targets(
        {
            "targets": [
                {"name": "ref", "tag_id": 0, "size_mm": 100.0, "role": "reference"},
                {"name": "a", "tag_id": 1, "size_mm": 100.0},
            ]
        }
    )
    fps, hide0 = 30, 10
    hide1 = hide0 + fps
    trk = make_tracker(cfg, camera=cam)
    det = apriltag.apriltag("tag36h11")
    rng = np.random.default_rng(1)
    first = first_a = None
    err = []
    for k in range(hide1 + 10):
        d = {"a": (5 * np.sin(0.2 * k), 3 * np.cos(0.15 * k))}
        f = float(np.clip((k - hide0) / (hide1 - hide0), 0, 1))
        img = sc.render(
            d,
            noise=1.5,
            blur_px=0.7,
            gain=1.0 - 0.5 * f,
            occlude={"a": 1.0} if hide0 <= k < hide1 else None,
            rot_deg={"a": 20.0 * f},
            rng=rng,
        )
        a = {o.target: o for o in trk.track(Frame(k, k / fps, img))}["a"]
        if k >= hide1 and a.valid:
            first = k if first is None else first
            err.append(np.hypot(*(np.array([a.u_px, a.v_px]) - sc.truth_px("a", d["a"]))))
        if k >= hide1 and first_a is None and any(x["id"] == 1 for x in det.detect(img)):
            first_a = k
    n = None if first is None else first - hide1
    return _row(
        "re-acquisition (rendered)",
        "frames from reappearing (turned 20 deg, light halved) to valid",
        n,
        None if first_a is None else first_a - hide1,
        "<= 2",
        n is not None and n <= 2,
        max_error_after_px=round(float(max(err)), 4) if err else None,
    )


def _small_rows(sizes=(16, 20, 28)) -> list[dict]:
    import apriltag

    from stvision.synth.tagscene import TagScene, default_camera

    rows = []
    cam = default_camera()
    for px in sizes:
        dist = 1500.0
        size = px * dist / cam.fx
        names = [
            ("ref", 0, (-300.0, -150.0)),
            ("a", 1, (300.0, -150.0)),
            ("b", 2, (0.0, 150.0)),
            ("c", 3, (-300.0, 150.0)),
        ]
        sc = TagScene.with_tags(cam, names, size, dist, travel_mm=8.0, S=3, seed=0)
        cfg = parse_targets(
            {
                "targets": [
                    {"name": n, "tag_id": i, "size_mm": size}
                    | ({"role": "reference"} if n == "ref" else {})
                    for n, i, _ in names
                ]
            }
        )
        trk = make_tracker(cfg, camera=cam)
        det = apriltag.apriltag("tag36h11")
        rng = np.random.default_rng(2)
        P, A, T = [], [], []
        found0 = seen0 = 0
        for k in range(60):
            d = {
                "a": (3 * np.sin(0.3 * k), 2 * np.cos(0.2 * k)),
                "b": (-2 * np.sin(0.25 * k), 2 * np.sin(0.33 * k)),
                "c": (2 * np.sin(0.4 * k), -np.sin(0.2 * k)),
            }
            img = sc.render(d, noise=2.0, blur_px=0.8, rng=rng)
            obs = trk.track(Frame(k, k / 30, img))
            found = {x["id"]: corners_from_detection(x).mean(axis=0) for x in det.detect(img)}
            if k == 0:
                found0, seen0 = sum(o.valid for o in obs), len(found)
            P.append([[o.u_px, o.v_px] for o in obs])
            A.append([found.get(i, [np.nan, np.nan]) for i in range(4)])
            T.append([sc.truth_px(n, d.get(n, (0.0, 0.0))) for n, _, _ in names])
        P, A, T = map(np.array, (P, A, T))

        r, cov = _disp_rms(P, T)
        ra, cova = _disp_rms(A, T)
        rows.append(
            _row(
                f"small tags {px}px (rendered)",
                "tags found in frame 0; disp RMS px",
                f"{found0}/4; {r:.4f}",
                f"{seen0}/4; {ra:.4f}",
                "found >= anchor; RMS <= anchor",
                found0 >= seen0 and r <= ra,
                coverage=f"{cov:.2f}/{cova:.2f}",
            )
        )
    return rows


def _disp_rms(X: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """Displacement RMS (px, per axis) of the moving tags from frame 0, and coverage."""
    e = ((X - X[0]) - (T - T[0]))[:, 1:]
    ok = np.isfinite(e).all(axis=2)
    if not ok.any():
        return float("nan"), 0.0
    return float(np.sqrt(np.mean(e[ok] ** 2) * 2)), float(ok.mean())


def real_rows(quick: bool = False) -> list[dict]:
    """Every row of this module."""
    return _clipboard_rows() + _beam_rows() + [_reacquire_row()] + _small_rows()
