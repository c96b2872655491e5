"""AprilTag family data (stvision/tags.py): one pattern printed, rendered, fitted and decoded."""

from __future__ import annotations

import numpy as np
import pytest

from stvision import tags
from stvision.errors import ConfigError
from stvision.tags import FAMILIES, tag_cells

OPENCV = {
    "tag36h11": "DICT_APRILTAG_36h11",
    "tag36h10": "DICT_APRILTAG_36h10",
    "tag25h9": "DICT_APRILTAG_25h9",
    "tag16h5": "DICT_APRILTAG_16h5",
}


def _detect(img: np.ndarray, family: str) -> dict[int, np.ndarray]:
    """Detected IDs -> corners (TL, TR, BR, BL, OpenCV pixel convention)."""
    import apriltag

    from stvision.track.apriltag_tracker import corners_from_detection

    det = apriltag.apriltag(family, decimate=1.0, blur=0.0)
    return {int(d["id"]): corners_from_detection(d) for d in det.detect(np.ascontiguousarray(img))}


def _ids(family: str) -> list[int]:
    n = tags.family(family).n_ids
    return [0, 5, n - 1]


def test_family_geometry():
    expect = {  # name: (border cells, pattern cells, outer border)
        "tag36h11": (8, 8, True),
        "tag36h10": (8, 8, True),
        "tag25h9": (7, 7, True),
        "tag16h5": (6, 6, True),
        "tagCircle21h7": (5, 9, False),
        "tagStandard41h12": (5, 9, False),
    }
    assert set(expect) == set(FAMILIES)
    for name, (b, p, outer) in expect.items():
        f = tags.family(name)
        assert (f.border_cells, f.pattern_cells, f.outer_border) == (b, p, outer)
        assert f.offset_cells == (p - b) // 2
        c = f.cells(3)
        assert c.shape == (p, p) and c.dtype == np.uint8
        if outer:  # one-cell black border around the bits
            assert not c[0].any() and not c[-1].any() and not c[:, 0].any() and not c[:, -1].any()
    assert tags.family("tag36h11").n_ids == 587
    with pytest.raises(ConfigError, match="unknown AprilTag family"):
        tags.family("tag99")
    with pytest.raises(ConfigError, match="out of range"):
        tag_cells("tag16h5", 30)


@pytest.mark.parametrize("family", sorted(OPENCV))
def test_opencv_dictionaries_hold_the_same_codes(family):
    """OpenCV draws the library's codes rotated 180 degrees: the default orientation."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, OPENCV[family]))
    f = tags.family(family)
    assert d.bytesList.shape[0] == f.n_ids
    for tid in range(f.n_ids):
        cv = cv2.aruco.generateImageMarker(d, tid, f.pattern_cells, borderBits=1) > 127
        np.testing.assert_array_equal(cv, tag_cells(family, tid))
        np.testing.assert_array_equal(cv[::-1, ::-1], tag_cells(family, tid, canonical=True))


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("canonical", [False, True])
def test_every_family_pattern_decodes(family, canonical):
    f = tags.family(family)
    px = 10
    for tid in _ids(family):
        cells = np.pad(f.cells(tid, canonical=canonical), 2, constant_values=1)
        img = np.pad((30 + 190 * np.kron(cells, np.ones((px, px)))).astype(np.uint8), 5)
        img[:5], img[-5:], img[:, :5], img[:, -5:] = 220, 220, 220, 220
        found = _detect(img, family)
        assert list(found) == [tid]
        # the detector's square is border_cells wide, centred on the pattern
        edge = np.linalg.norm(found[tid][1] - found[tid][0])
        assert abs(edge - px * f.border_cells) < 0.5
        np.testing.assert_allclose(found[tid].mean(axis=0), (img.shape[1] - 1) / 2, atol=0.5)


@pytest.mark.parametrize("family", FAMILIES)
def test_tag_sheet_prints_what_the_tracker_fits(family):
    """The sheet's border squares are --size-mm; its cells are the model fit's pattern."""
    import cv2

    from stvision.commands.tags import render_tags
    from stvision.track.model_fit import SUPPORTED_FAMILIES, fit_tag_model, tag_code_cells

    f = tags.family(family)
    size_mm, dpi = 8.0, 254.0  # 10 px per mm
    ids = _ids(family)
    img, pos = render_tags(ids, size_mm, dpi, family)
    found = _detect(img, family)
    assert sorted(found) == ids
    cell_px = size_mm * 10 / f.border_cells
    photo = cv2.GaussianBlur(img, (0, 0), 1.0)  # as a camera would see the print
    for tid in ids:
        tl = np.asarray(pos[tid]) * 10 - 0.5  # pixel centres at integers
        c = found[tid]
        np.testing.assert_allclose(c[0], tl, atol=0.3)
        np.testing.assert_allclose(c[2], tl + size_mm * 10, atol=0.3)
        # the printed cells, sampled at their centres
        k = np.arange(f.pattern_cells) - f.offset_cells
        cx = np.round(tl[0] + (k + 0.5) * cell_px).astype(int)
        cy = np.round(tl[1] + (k + 0.5) * cell_px).astype(int)
        printed = img[np.ix_(cy, cx)] > 127
        np.testing.assert_array_equal(printed, tag_cells(family, tid))
        if family in SUPPORTED_FAMILIES:
            np.testing.assert_array_equal(printed, tag_code_cells(family, tid))
            res, info = fit_tag_model(photo, c, tid, family, return_info=True)
            assert res is not None and info.rotation == 0  # the pattern as printed
            assert np.abs(res.corners_px - c).max() < 0.3
        else:
            assert tag_code_cells(family, tid) is None


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_synthetic_scene_and_tag_scene(family):
    from stvision.synth.scene import Scene, SceneSpec
    from stvision.synth.tagscene import TagScene, default_camera

    small = {"table": (-1.0, 1.0, -1.0, 1.0)}
    spec = SceneSpec(
        width=640,
        height=400,
        tag_mm=120.0,
        family=family,
        targets=(("ground", 0), ("table", 3)),
        samples_per_px=2,
    )
    sc = Scene(spec, travel_mm=small)
    assert sc.targets_config().family == family
    img = sc.render(0.0, {})
    found = _detect(img, family)
    assert {0, 3} <= set(found)
    np.testing.assert_allclose(found[3], sc.tag_corners_px("table"), atol=0.5)

    cam = default_camera(640, 360)
    placed = [("a", 1, (-150.0, 0.0)), ("b", 2, (150.0, 0.0))]
    ts = TagScene.with_tags(cam, placed, 60.0, 900.0, S=2, family=family)
    found = _detect(ts.render(noise=0.0), family)
    assert {1, 2} <= set(found)  # tag16h5 also finds false tags in the random background
    truth = ts.truth_px("a", (0.0, 0.0))
    np.testing.assert_allclose(found[1].mean(axis=0), truth, atol=0.5)


def test_users_agree_on_families_cells_and_border():
    from calib.boards import APRILGRID_FAMILIES, AprilGrid
    from stvision.camera import CameraModel
    from stvision.synth.spec import SceneSpec
    from stvision.targets import FAMILIES as TARGET_FAMILIES
    from stvision.targets import parse_targets
    from stvision.track.apriltag_tracker import AprilTagTracker
    from stvision.track.model_fit import SUPPORTED_FAMILIES, tag_code_cells

    assert TARGET_FAMILIES == FAMILIES
    outer = tuple(f for f in FAMILIES if tags.family(f).outer_border)
    assert SUPPORTED_FAMILIES == APRILGRID_FAMILIES == outer
    cam = CameraModel(640, 480, np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]))
    for name in FAMILIES:
        f = tags.family(name)
        cfg = parse_targets(
            {
                "family": name,
                "targets": [
                    {"name": "g", "tag_id": 0, "size_mm": 50, "role": "reference"},
                    {"name": "t", "tag_id": f.n_ids - 1, "size_mm": 50},
                ],
            }
        )
        trk = AprilTagTracker([t for t in cfg.targets], cfg.family, cam)
        assert trk.tag_family is f
        spec = SceneSpec(family=name, tag_mm=50.0, quiet_cells=2)
        assert spec.plate_mm == pytest.approx(50.0 / f.border_cells * (f.pattern_cells + 4))
        if name in outer:
            np.testing.assert_array_equal(tag_code_cells(name, 7), tag_cells(name, 7))
            # the aprilgrid prints the canonical pattern, the border square tag_mm wide
            grid = AprilGrid((2, 1), 30.0, 0.3, name, margin_mm=0.0)
            img = grid.render(254.0)
            x0, y0 = (np.asarray(grid.origin_mm) * 10).round().astype(int)
            centres = np.round((np.arange(f.border_cells) + 0.5) * 300 / f.border_cells).astype(int)
            printed = img[np.ix_(y0 + centres, x0 + centres)] > 127
            np.testing.assert_array_equal(printed, tag_cells(name, 0, canonical=True))
        else:
            assert tag_code_cells(name, 7) is None
            with pytest.raises(ConfigError, match="aprilgrid family"):
                AprilGrid((2, 1), 30.0, 0.3, name)
    with pytest.raises(ConfigError, match="tag IDs 0..29"):
        parse_targets(
            {
                "family": "tag16h5",
                "targets": [
                    {"name": "g", "tag_id": 0, "size_mm": 50, "role": "reference"},
                    {"name": "t", "tag_id": 30, "size_mm": 50},
                ],
            }
        )


@pytest.mark.slow
@pytest.mark.parametrize("family", ["tag25h9", "tagStandard41h12"])
def test_extract_end_to_end_other_families(tmp_path, capsys, family):
    """`stvision synth --family` then `stvision extract`: every frame of every target."""
    from stvision.cli import main
    from stvision.sinks.csv import read_result_csv

    d = tmp_path / "scene"
    args = ["synth", "--out", str(d), "--codec", "raw", "--duration-s", "0.5", "--fps", "60"]
    args += [
        "--resolution",
        "640x400",
        "--size-mm",
        "80",
        "--peak-disp-mm",
        "5",
        "--family",
        family,
    ]
    args += ["--no-progress"]
    assert main(args) == 0
    out = tmp_path / "r.csv"
    args = ["extract", str(d / "video.avi"), "--camera", str(d / "camera.yaml")]
    args += ["--targets", str(d / "targets.yaml"), "-o", str(out)]
    assert main(args) == 0
    capsys.readouterr()
    res, tru = read_result_csv(out), read_result_csv(d / "truth.csv")
    for name in ("table", "floor1", "floor2"):
        assert np.all(res[name]["valid"] == 1)
        assert np.sqrt(np.mean((res[name]["x_mm"] - tru[name]["x_mm"]) ** 2)) < 0.5
