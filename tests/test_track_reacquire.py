"""Tags that leave and come back changed, small tags, and real photos: against rendered truth,
the plain detector and the clipboard's own grid."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.records import Frame
from stvision.synth.tagscene import TagScene, default_camera
from stvision.targets import parse_targets
from stvision.track import make_tracker, tracker_notes
from stvision.track.apriltag_tracker import corners_from_detection

FPS = 30


def _two_tags(size_mm=100.0, width=960, height=540):
    cam = default_camera(width, height)
    tags = [("ref", 0, (-300.0, -150.0)), ("a", 1, (300.0, -150.0))]
    sc = TagScene.with_tags(cam, tags, size_mm, 1500.0, travel_mm=15.0, S=2, seed=0)
    cfg = parse_targets(
        {
            "targets": [
                {"name": "ref", "tag_id": 0, "size_mm": size_mm, "role": "reference"},
                {"name": "a", "tag_id": 1, "size_mm": size_mm},
            ]
        }
    )
    return cam, sc, cfg


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["ecc", "detect", "full"])
def test_hidden_tag_comes_back_turned_and_darker(mode):
    """Hidden for 1 s while it turns 20 degrees and the light halves: re-acquired within 2
    frames of reappearing, at its true place."""
    cam, sc, cfg = _two_tags()
    trk = make_tracker(cfg, camera=cam, mode=mode)
    rng = np.random.default_rng(1)
    hide0, hide1 = 10, 10 + FPS
    first = None
    for k in range(hide1 + 8):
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
        a = {o.target: o for o in trk.track(Frame(k, k / FPS, img))}["a"]
        if hide0 <= k < hide1:
            assert not a.valid
        elif k >= hide1 and a.valid:
            first = k if first is None else first
            err = np.hypot(
                a.u_px - sc.truth_px("a", d["a"])[0], a.v_px - sc.truth_px("a", d["a"])[1]
            )
            assert err < 0.05, (k, err)
        elif k < hide0:
            assert a.valid
    assert first is not None and first - hide1 <= 1, first
    if mode == "ecc":
        assert "'a' re-acquired at a new appearance" in " ".join(tracker_notes(trk))


@pytest.mark.parametrize("px", [15, 16, 20, 28])
def test_small_tags_acquired_and_tracked(px):
    """Tags of 15-28 px: the first frame finds every tag the plain detector (its defaults)
    finds, and displacement is at least as accurate as the detector's corners."""
    import apriltag

    cam = default_camera(960, 540)
    dist = 1500.0
    size = px * dist / cam.fx
    names = [("ref", 0, (-300.0, -150.0)), ("a", 1, (300.0, -150.0)), ("b", 2, (0.0, 150.0))]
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
    for k in range(30):
        d = {"a": (3 * np.sin(0.3 * k), 2 * np.cos(0.2 * k)), "b": (-2 * np.sin(0.25 * k), 0.0)}
        img = sc.render(d, noise=2.0, blur_px=0.8, rng=rng)
        obs = trk.track(Frame(k, k / FPS, img))
        found = {x["id"]: corners_from_detection(x).mean(axis=0) for x in det.detect(img)}
        if k == 0:
            assert all(obs[i].valid for i in found), (px, sorted(found))
        P.append([[o.u_px, o.v_px] for o in obs])
        A.append([found.get(i, [np.nan, np.nan]) for i in range(3)])
        T.append([sc.truth_px(n, d.get(n, (0.0, 0.0))) for n, _, _ in names])
    P, A, T = map(np.array, (P, A, T))
    assert np.all(np.isfinite(P)), px

    def rms(X):
        """Displacement RMS (px) of the moving tags, each from its first sighting."""
        e = []
        for j in (1, 2):
            ok = np.isfinite(X[:, j]).all(axis=1)
            if ok.sum() >= 2:
                i0 = int(np.argmax(ok))
                e.append(((X[ok, j] - X[i0, j]) - (T[ok, j] - T[i0, j])).ravel())
        return float(np.sqrt(np.mean(np.concatenate(e) ** 2))) if e else float("nan")

    anchor = rms(A)  # at 15 px the detector misses the moving tags in most frames
    assert rms(P) <= max(anchor if np.isfinite(anchor) else 0.05, 0.03), (px, rms(P), anchor)
    assert np.max(np.linalg.norm(P - T, axis=2)) < 0.2  # absolute, not only displacement


# ------------------------------------------------------------------ real photos
def _clipboard(shared_dir):
    import cv2

    folder = shared_dir / "datasets" / "real" / "apriltag-clipboard"
    files = sorted(folder.glob("clipboard*.png"))
    assert len(files) == 10
    return [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]


def _grid_truth(img):
    """The clipboard's 6 x 5 grid of tags (id = 5 col + row) from the plain detector's and
    OpenCV's ArUco detector's sightings: a homography fitted robustly, each tag's place."""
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
    grid = np.array([[[i // 5, i % 5] for i in range(30)]], float)
    Tg = cv2.perspectiveTransform(grid, H)[0]
    spacing = float(np.median(np.linalg.norm(np.diff(Tg.reshape(6, 5, 2), axis=1), axis=2)))
    return Tg, spacing


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["ecc", "full"])
def test_clipboard_recall_vs_plain_detector_no_false_sightings(shared_dir, mode):
    import apriltag

    frames = _clipboard(shared_dir)
    cfg = parse_targets(
        {
            "targets": [{"name": f"t{i}", "tag_id": i, "size_mm": 20} for i in range(30)],
            "scale_mm_per_px": 1.0,
        }
    )
    trk = make_tracker(cfg, mode=mode)
    det = apriltag.apriltag("tag36h11")
    hits = ref = false = ours = 0
    for k, img in enumerate(frames):
        obs = trk.track(Frame(k, k / 10, img))
        truth, spacing = _grid_truth(img)
        for j, o in enumerate(obs):
            if o.valid:
                ours += 1
                false += np.hypot(o.u_px - truth[j, 0], o.v_px - truth[j, 1]) > 0.3 * spacing
        for d in det.detect(img):
            ref += 1
            o = obs[d["id"]]
            c = corners_from_detection(d).mean(axis=0)
            hits += bool(o.valid and np.hypot(o.u_px - c[0], o.v_px - c[1]) < 2.0)
    assert ref == 171
    assert hits >= 0.95 * ref, (hits, ref)
    assert false == 0 and ours >= ref, (false, ours)


@pytest.mark.slow
def test_extract_track_detect_on_the_clipboard(shared_dir, tmp_path, capsys):
    """`stvision extract --track detect` on the real frames: every tag the plain detector sees
    in a frame is valid in that frame's rows."""
    import csv

    import apriltag

    from stvision.cli import main

    folder = shared_dir / "datasets" / "real" / "apriltag-clipboard"
    lines = ["targets:"] + [f"  - {{name: t{i}, tag_id: {i}, size_mm: 20}}" for i in range(30)]
    (tmp_path / "t.yaml").write_text("\n".join(lines + ["scale_mm_per_px: 0.5"]) + "\n")
    out = tmp_path / "r.csv"
    args = ["extract", str(folder), "--fps", "10", "--targets", str(tmp_path / "t.yaml")]
    assert main([*args, "-o", str(out), "--track", "detect", "--no-estimate"]) == 0
    valid = {
        (int(r["frame"]), r["target"]) for r in csv.DictReader(out.open()) if r["valid"] == "1"
    }
    det = apriltag.apriltag("tag36h11")
    seen = {
        (k, f"t{d['id']}")
        for k, img in enumerate(_clipboard(shared_dir))
        for d in det.detect(img)
        if d["id"] < 30
    }
    assert len(seen) == 171 and seen <= valid, len(seen - valid)
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "stvision", *args, "-o", str(out), "--track", "nonsense"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "--track" in r.stderr and len(r.stderr.strip().splitlines()) == 1
