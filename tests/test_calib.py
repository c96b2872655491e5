"""Tests of calib/: boards, detection, solving, report, and the calibrate/board/tags commands."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.boards import AprilGrid, CharucoBoard, Checkerboard, load_board, parse_board
from calib.detect import Detector, estimate_blur_px
from calib.report import coverage_grid, format_report, warnings
from calib.solve import calibrate
from stvision.camera import CameraModel
from stvision.cli import main
from stvision.errors import ConfigError, InputError
from stvision.synth.calibration import random_poses, render_view

CAM = CameraModel(
    480, 360, [[420.0, 0, 243.0], [0, 421.0, 178.0], [0, 0, 1]], [-0.22, 0.06, 0.0008, -0.0005, 0.0]
)
BOARD = Checkerboard((7, 5), 20.0)
BOARD_YAML = "kind: checkerboard\ninner_corners: [7, 5]\nsquare_mm: 20\n"


@pytest.fixture(scope="module")
def views():
    """12 rendered checkerboard views with truth (S=2, blur 0.7, noise sigma 2)."""
    rng = np.random.default_rng(7)
    poses = random_poses(BOARD, CAM, 12, rng, fill=(0.4, 0.7), max_tilt_deg=40)
    return [render_view(BOARD, CAM, r, t, S=2, rng=rng) for r, t in poses]


@pytest.fixture(scope="module")
def image_dir(views, tmp_path_factory):
    d = tmp_path_factory.mktemp("calib_images")
    for k, v in enumerate(views):
        cv2.imwrite(str(d / f"view{k:02d}.png"), v.image)
    (d / "board.yaml").write_text(BOARD_YAML)
    return d


# ------------------------------------------------------------------ boards
def test_parse_board_kinds_and_errors(tmp_path):
    b = parse_board(
        {
            "kind": "charuco",
            "squares": [5, 4],
            "square_mm": 40,
            "marker_mm": 30,
            "dictionary": "DICT_5X5_100",
        }
    )
    assert isinstance(b, CharucoBoard) and b.object_points()[1].shape == (12, 3)
    a = parse_board({"kind": "aprilgrid", "tags": [3, 2], "tag_mm": 60, "spacing": 0.3})
    assert isinstance(a, AprilGrid) and a.object_points()[1].shape == (24, 3)
    p = tmp_path / "b.yaml"
    p.write_text(BOARD_YAML)
    assert load_board(p) == BOARD
    with pytest.raises(ConfigError, match="unknown board kind"):
        parse_board({"kind": "circles"})
    with pytest.raises(ConfigError, match="square_mm"):
        parse_board({"kind": "checkerboard", "inner_corners": [9, 6]})
    with pytest.raises(InputError):
        load_board(tmp_path / "missing.yaml")


def test_aprilgrid_layout_is_kalibr():
    a = AprilGrid((3, 2), 60.0, 0.25)
    ids, pts = a.object_points()
    # tag 0 is bottom-left, tag 1 to its right, tag 3 above tag 0 (board y down)
    tl = {t: pts[4 * t + 3, :2] for t in range(6)}
    assert tl[1][0] - tl[0][0] == pytest.approx(75.0) and tl[1][1] == tl[0][1]
    assert tl[0][1] - tl[3][1] == pytest.approx(75.0)
    # corner order bottom-left, bottom-right, top-right, top-left
    np.testing.assert_allclose(pts[0:4, :2] - tl[0], [[0, 60], [60, 60], [60, 0], [0, 0]])
    assert a.pattern_size_mm == pytest.approx((3 * 60 + 4 * 15, 2 * 60 + 3 * 15))


@pytest.mark.parametrize(
    "board",
    [
        Checkerboard((9, 6), 25.0),
        CharucoBoard((6, 5), 40.0, 30.0, "DICT_5X5_100"),
        AprilGrid((4, 3), 50.0, 0.3),
    ],
)
def test_object_points_match_printed_image(board):
    """Corners detected in the printout land where object points x dpi say (< 0.12 px)."""
    import apriltag

    dpi = 120.0
    img = board.render(dpi)
    s = dpi / 25.4
    w, h = board.size_mm
    assert img.shape == (round(h * s), round(w * s))
    ids, xy = board.points_print_mm()
    want = xy * s - 0.5  # pixel (0, 0) covers [0, 1/s] mm: centre at 0.5/s mm
    if isinstance(board, Checkerboard):
        ok, c = cv2.findChessboardCorners(img, board.inner_corners)
        assert ok
        got = cv2.cornerSubPix(img, c, (5, 5), (-1, -1), (3, 50, 1e-4)).reshape(-1, 2)
        got_ids = ids
        if np.linalg.norm(got[0] - want[0]) > 5:  # the detector may start at the other end
            got = got[::-1]
    elif isinstance(board, CharucoBoard):
        cc, ci, _, _ = cv2.aruco.CharucoDetector(board.cv_board()).detectBoard(img)
        got, got_ids = cc.reshape(-1, 2), ci.ravel()
        assert got_ids.size == ids.size
    else:
        dets = apriltag.apriltag("tag36h11", decimate=1.0).detect(img)
        assert len(dets) >= 10
        got_ids = np.concatenate([4 * d["id"] + np.arange(4) for d in dets])
        got = np.vstack([d["lb-rb-rt-lt"] - 0.5 for d in dets])
    err = np.abs(got - want[got_ids])
    assert err.max() < 0.12, err.max()


# ------------------------------------------------------------------ detection
@pytest.mark.slow
def test_checkerboard_detection_accuracy(views):
    det = Detector(BOARD)
    errs = []
    for v in views[:4]:
        d = det.detect(v.image, "v")
        assert d.ok, d.reason
        np.testing.assert_array_equal(d.ids, v.ids)
        e = d.image_px - v.points_px
        if np.abs(e).max() > 5:  # 180-degree symmetric start: compare as a set
            e = d.image_px[::-1] - v.points_px
        errs.append(e)
    rms = np.sqrt(np.mean(np.sum(np.vstack(errs) ** 2, axis=1)))
    assert rms < 0.1, rms  # plain findChessboardCorners: ~0.1-0.2 px


@pytest.mark.parametrize(
    "board", [CharucoBoard((8, 6), 30.0, 22.0, "DICT_5X5_100"), AprilGrid((6, 4), 30.0, 0.3)]
)
@pytest.mark.slow
def test_partial_view_detection(board):
    """A view with part of the board outside the image: found corners match the truth."""
    cam = CameraModel(
        640, 480, [[520.0, 0, 322], [0, 520.0, 238], [0, 0, 1]], [-0.15, 0.03, 0, 0, 0]
    )
    rng = np.random.default_rng(3)
    rvec = np.array([0.35, -0.3, 0.1])
    ids_all, pts = board.object_points()
    centre = pts.mean(axis=0)
    R = cv2.Rodrigues(rvec)[0]
    tvec = np.array([-130.0, 20.0, 330.0]) - R @ centre  # shifted: the left part is cut off
    v = render_view(board, cam, rvec, tvec, S=2, rng=rng)
    assert 0 < v.ids.size < ids_all.size  # really partial
    d = Detector(board).detect(v.image, "partial")
    assert d.ok, d.reason
    assert d.n >= 0.6 * v.ids.size
    truth = dict(zip(v.ids.tolist(), v.points_px, strict=True))
    e = np.array([p - truth[i] for i, p in zip(d.ids.tolist(), d.image_px, strict=True)])
    rms = np.sqrt(np.mean(np.sum(e**2, axis=1)))
    assert rms < 0.1, rms


def test_blur_estimate_and_blurred_view_skipped():
    rng = np.random.default_rng(5)
    rvec, tvec = np.array([0.2, 0.1, 0.0]), np.array([-70.0, -50.0, 330.0])
    sharp = render_view(BOARD, CAM, rvec, tvec, S=2, blur_px=0.7, rng=rng)
    soft = render_view(BOARD, CAM, rvec, tvec, S=2, blur_px=3.0, rng=rng)
    assert estimate_blur_px(sharp.image) == pytest.approx(0.7, abs=0.35)
    assert estimate_blur_px(soft.image) == pytest.approx(3.0, abs=0.6)
    det = Detector(BOARD, max_blur_px=2.0)
    assert det.detect(sharp.image).ok
    d = det.detect(soft.image, "soft")
    assert not d.ok and "blur" in d.reason
    empty = np.full((360, 480), 120, np.uint8)
    assert det.detect(empty).reason == "no board found"


# ------------------------------------------------------------------ solving
@pytest.fixture(scope="module")
def detections(views):
    det = Detector(BOARD)
    return [det.detect(v.image, f"view{k:02d}") for k, v in enumerate(views)]


def test_recovers_known_camera(detections):
    cal = calibrate(detections, CAM.size, "pinhole")
    cam, s = cal.camera, cal.std
    assert cal.rms_px < 0.1
    assert abs(cam.fx / CAM.fx - 1) < 0.003 and abs(cam.fy / CAM.fy - 1) < 0.003
    assert abs(cam.cx - CAM.cx) < 1.5 and abs(cam.cy - CAM.cy) < 1.5
    assert abs(cam.dist[0] - CAM.dist[0]) < 0.01
    truth = {
        "fx": CAM.fx,
        "fy": CAM.fy,
        "cx": CAM.cx,
        "cy": CAM.cy,
        "k1": CAM.dist[0],
        "k2": CAM.dist[1],
        "p1": CAM.dist[2],
        "p2": CAM.dist[3],
    }
    for k, t in truth.items():  # the reported uncertainty is honest (4 sigma: a few params)
        assert abs(cal.params[k] - t) < 4 * s[k], (k, cal.params[k], t, s[k])
    # the image corners of the undistortion agree with the truth to a fraction of a pixel
    edge = np.array([[5.0, 5.0], [474.0, 5.0], [5.0, 354.0], [474.0, 354.0], [240, 180]])
    np.testing.assert_allclose(
        cam.undistort_px(edge) - cam.K[:2, 2], CAM.undistort_px(edge) - CAM.K[:2, 2], atol=1.0
    )
    rep = format_report(cal)
    for word in ("RMS", "per-view", "coverage", "std", "fx", "k1"):
        assert word in rep
    assert coverage_grid(cal).sum() == cal.n_points


@pytest.mark.slow
def test_rational_and_fisheye_models_run(detections):
    rat = calibrate(detections, CAM.size, "rational")
    assert rat.camera.dist.size == 8 and rat.rms_px < 0.1 and "k6" in rat.std
    fe = calibrate(detections, CAM.size, "fisheye")
    assert fe.camera.model == "fisheye" and fe.camera.dist.size == 4
    assert all(np.isfinite(v) and v > 0 for v in fe.std.values())
    assert abs(fe.camera.fx / CAM.fx - 1) < 0.02


def test_outlier_view_and_points_rejected(detections):
    import copy

    dets = copy.deepcopy(detections)
    rng = np.random.default_rng(0)
    dets[3].image_px = dets[3].image_px + rng.normal(0, 2.0, dets[3].image_px.shape)
    dets[5].image_px[7] += (4.0, -3.0)  # one bad corner
    cal = calibrate(dets, CAM.size, "pinhole")
    assert [n for n, _ in cal.rejected_views] == ["view03"]
    v5 = next(v for v in cal.views if v.name == "view05")
    assert int(dets[5].ids[7]) in v5.rejected_ids
    assert cal.rms_px < 0.1
    assert abs(cal.camera.fx / CAM.fx - 1) < 0.003


def test_too_few_views_and_warnings(detections):
    with pytest.raises(InputError, match="needs at least"):
        calibrate(detections[:2], CAM.size, "pinhole")
    cal = calibrate(detections[:4], CAM.size, "pinhole")
    w = warnings(cal)
    assert any("too few views" in x for x in w)


# ------------------------------------------------------------------ command line
def _read_fs(path: Path) -> dict:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    out = {
        "w": int(fs.getNode("image_width").real()),
        "h": int(fs.getNode("image_height").real()),
        "K": fs.getNode("camera_matrix").mat(),
        "D": fs.getNode("distortion_coefficients").mat(),
        "rms": fs.getNode("rms_px").real(),
        "std_fx": fs.getNode("std_intrinsics").getNode("fx").real(),
        "board_kind": fs.getNode("board").getNode("kind").string(),
        "date": fs.getNode("date").string(),
        "tool": fs.getNode("tool").string(),
    }
    fs.release()
    return out


def test_cli_calibrate_writes_filestorage_and_ros(image_dir, tmp_path, capsys):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not an image")
    out = tmp_path / "camera.yaml"
    rc = main(
        [
            "calibrate",
            "--board",
            str(image_dir / "board.yaml"),
            "-o",
            str(out),
            str(image_dir),
            str(bad),
        ]
    )
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "broken.png" in cap.err and "unreadable" in cap.err
    assert "RMS reprojection error" in cap.out
    fs = _read_fs(out)
    assert (fs["w"], fs["h"]) == CAM.size
    assert fs["K"].shape == (3, 3) and fs["D"].size == 5
    assert abs(fs["K"][0, 0] / CAM.fx - 1) < 0.003
    assert 0 < fs["rms"] < 0.1 and fs["std_fx"] > 0
    assert fs["board_kind"] == "checkerboard" and fs["date"] and "stvision" in fs["tool"]
    cam = CameraModel.load(out)
    np.testing.assert_allclose(cam.K, fs["K"])
    assert cam.std_intrinsics["fx"] == pytest.approx(fs["std_fx"])
    ros = tmp_path / "camera_ros.yaml"
    assert (
        main(
            [
                "calibrate",
                "--board",
                str(image_dir / "board.yaml"),
                "-o",
                str(ros),
                "--ros",
                str(image_dir),
            ]
        )
        == 0
    )
    cam_ros = CameraModel.load(ros)
    np.testing.assert_allclose(cam_ros.K, cam.K, rtol=1e-9)
    np.testing.assert_allclose(cam_ros.dist, cam.dist, rtol=1e-9)


def test_cli_no_board_anywhere(tmp_path, capsys):
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"blank{k}.png"), np.full((120, 160), 128, np.uint8))
    (tmp_path / "board.yaml").write_text(BOARD_YAML)
    out = tmp_path / "camera.yaml"
    rc = main(
        [
            "calibrate",
            "--board",
            str(tmp_path / "board.yaml"),
            "-o",
            str(out),
            *[str(tmp_path / f"blank{k}.png") for k in range(3)],
        ]
    )
    cap = capsys.readouterr()
    assert rc == 2 and "no usable board view" in cap.err and "Traceback" not in cap.err
    assert "blank1.png: no board found" in cap.err
    assert not out.exists()


def test_cli_different_sizes(image_dir, tmp_path, capsys):
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((100, 100), 128, np.uint8))
    out = tmp_path / "camera.yaml"
    rc = main(
        [
            "calibrate",
            "--board",
            str(image_dir / "board.yaml"),
            "-o",
            str(out),
            str(image_dir / "view00.png"),
            str(small),
        ]
    )
    cap = capsys.readouterr()
    assert rc == 2 and "small.png" in cap.err and "view00.png" in cap.err
    assert "100x100" in cap.err and "480x360" in cap.err
    assert not out.exists()


def test_cli_too_few_views(image_dir, tmp_path, capsys):
    out = tmp_path / "camera.yaml"
    rc = main(
        [
            "calibrate",
            "--board",
            str(image_dir / "board.yaml"),
            "-o",
            str(out),
            str(image_dir / "view00.png"),
            str(image_dir / "view01.png"),
        ]
    )
    cap = capsys.readouterr()
    assert rc == 2 and "needs at least 3" in cap.err
    assert not out.exists()


def test_cli_board_exact_size(tmp_path, capsys):
    (tmp_path / "b.yaml").write_text(
        "kind: aprilgrid\ntags: [3, 2]\ntag_mm: 40\nspacing: 0.3\nfamily: tag36h11\n"
    )
    out = tmp_path / "board.png"
    assert main(["board", str(tmp_path / "b.yaml"), "-o", str(out), "--dpi", "200"]) == 0
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    b = load_board(tmp_path / "b.yaml")
    w_mm, h_mm = b.size_mm
    assert img.shape == (round(h_mm * 200 / 25.4), round(w_mm * 200 / 25.4))
    assert f"{w_mm:.1f} x {h_mm:.1f} mm" in capsys.readouterr().out
    data = out.read_bytes()
    i = data.index(b"pHYs")
    ppm = int.from_bytes(data[i + 4 : i + 8], "big")
    assert ppm == round(200 / 0.0254)


def test_cli_tags(tmp_path):
    import apriltag

    from stvision.commands.tags import parse_ids, render_tags

    assert parse_ids("0-3,7") == [0, 1, 2, 3, 7]
    with pytest.raises(InputError):
        parse_ids("3-1")
    out = tmp_path / "tags.png"
    assert main(["tags", "--ids", "0-3", "--size-mm", "50", "-o", str(out), "--dpi", "150"]) == 0
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    dets = apriltag.apriltag("tag36h11", decimate=1.0).detect(img)
    assert sorted(d["id"] for d in dets) == [0, 1, 2, 3]
    side_px = 50 * 150 / 25.4
    for d in dets:
        c = d["lb-rb-rt-lt"]
        sides = np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)
        np.testing.assert_allclose(sides, side_px, atol=1.0)
    _, pos = render_tags([0, 1], 50, 150)
    assert set(pos) == {0, 1}
    assert main(["tags", "--ids", "0", "--size-mm", "50", "-o", str(out), "--family", "nope"]) == 2


def test_cli_calibrate_from_video(views, image_dir, tmp_path, capsys):
    video = tmp_path / "board.mkv"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, CAM.size, False)
    if not wr.isOpened():
        pytest.skip("no FFV1 writer in this OpenCV")
    for v in views:
        for _ in range(2):  # each view twice: --every 2 keeps one of each
            wr.write(v.image)
    wr.release()
    out = tmp_path / "cam.yaml"
    rc = main(
        [
            "calibrate",
            "--board",
            str(image_dir / "board.yaml"),
            "-o",
            str(out),
            "--every",
            "2",
            str(video),
        ]
    )
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert f"{video}#22" in cap.out and f"{video}#23" not in cap.out
    assert abs(CameraModel.load(out).fx / CAM.fx - 1) < 0.003
