"""The tags' declared sizes checked against each other (stvision.track.sizes), against exact
projections of a known scene and end to end on a rendered one."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvision.camera import CameraModel
from stvision.records import Frame
from stvision.targets import parse_targets
from stvision.track.sizes import size_consistency

CAM = CameraModel(
    1280,
    720,
    np.array([[1100.0, 0, 642.0], [0, 1102.0, 357.0], [0, 0, 1]]),
    np.array([-0.2, 0.05, 0.001, -0.0005, 0.0]),
)
R = np.diag([1.0, -1.0, -1.0]) @ cv2.Rodrigues(np.radians([10.0, -14.0, 3.0]))[0]
T = np.array([30.0, -20.0, 2500.0])
# tag centres (plane mm) and true edges (mm)
TAGS = {"ground": ((-400, -200), 150.0), "table": ((350, -180), 150.0), "f1": ((0, 250), 100.0)}


def _corners(centre, size, rng, noise=0.02, n=10):
    """Exact projections of a tag's corners (TL, TR, BR, BL as seen), plus noise, n frames."""
    h = size / 2
    c = np.array([[-h, h], [h, h], [h, -h], [-h, -h]]) + np.asarray(centre, float)
    P = np.column_stack([c, np.zeros(4)])
    uv = CAM.project_world(P, cv2.Rodrigues(R)[0], T)
    return uv[None] + rng.normal(0, noise, (n, 4, 2))


def _check(declared, tags=TAGS, camera=CAM):
    rng = np.random.default_rng(0)
    names = list(tags)
    corners = np.stack([_corners(*tags[n], rng) for n in names], axis=1)  # (N, T, 4, 2)
    items = [
        {"name": n, "tag_id": i, "size_mm": declared.get(n, tags[n][1])}
        | ({"role": "reference"} if n == "ground" else {})
        for i, n in enumerate(names)
    ]
    cfg = parse_targets({"targets": items}, "t.yaml")
    return size_consistency(cfg, camera, names, corners, np.ones(corners.shape[:2], bool))


def test_consistent_sizes_pass():
    assert _check({}) == []
    assert _check({"f1": 101.0}) == []  # 1 %: within the tolerance


def test_wrong_size_named_with_the_size_it_appears_to_have():
    (w,) = _check({"table": 120.0})
    assert "'table'" in w and "120" in w and "20.0 % nearer" in w
    appears = float(w.split("appears to be ")[1].split(" mm")[0])
    assert appears == pytest.approx(150.0, rel=0.003)
    (w,) = _check({"f1": 104.0})  # 4 % off
    assert "'f1'" in w and float(w.split("appears to be ")[1].split(" mm")[0]) == pytest.approx(
        100.0, rel=0.003
    )


def test_two_tags_disagreeing_and_one_tag():
    two = {k: TAGS[k] for k in ("ground", "table")}
    (w,) = _check({"table": 120.0}, tags=two)
    assert "disagree" in w and "'table' appears to be 150.0 mm" in w
    # one tag (the reference) and a template target
    cfg = parse_targets(
        {
            "targets": [
                {"name": "ground", "tag_id": 0, "size_mm": 150, "role": "reference"},
                {"name": "p", "template": {"center_px": [600, 300], "size_px": 24}},
            ]
        }
    )
    c = _corners(*TAGS["ground"], np.random.default_rng(0))[:, None]
    (note,) = size_consistency(
        cfg, CAM, ["ground", "p"], np.concatenate([c, c], 1), np.ones((10, 2), bool)
    )
    assert "scale rests on the declared size_mm of 'ground' (150 mm)" in note
    assert _check({"table": 120.0}, camera=None) == []  # nothing checked without a camera


def test_end_to_end_warning_in_the_summary():
    """A rendered scene whose second tag is declared 120 mm though it is 150 mm."""
    from stvision.pipeline import ExtractOptions, run_offline
    from stvision.synth.tagscene import TagScene, default_camera
    from stvision.track import make_tracker

    cam = default_camera()
    tags = [("ref", 0, (-380.0, -180.0)), ("a", 1, (380.0, -180.0)), ("b", 2, (0.0, 190.0))]
    sc = TagScene.with_tags(cam, tags, 150.0, 2500.0, travel_mm=5.0, S=2, seed=0)
    rng = np.random.default_rng(1)
    frames = [
        Frame(k, k / 30, sc.render({"a": (2 * np.sin(k), 0.0)}, noise=1.5, blur_px=0.7, rng=rng))
        for k in range(8)
    ]
    items = [
        {"name": "ref", "tag_id": 0, "size_mm": 150, "role": "reference"},
        {"name": "a", "tag_id": 1, "size_mm": 120},
        {"name": "b", "tag_id": 2, "size_mm": 150},
    ]
    cfg = parse_targets({"targets": items}, "t.yaml")
    res = run_offline(
        frames, make_tracker(cfg, camera=cam), cfg, cam, options=ExtractOptions(estimate=False)
    )
    text = res.summary_text()
    assert "tag 'a': declared size_mm 120" in text and "appears to be 150." in text, text
