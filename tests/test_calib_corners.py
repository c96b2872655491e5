"""Corner refinement on boards whose outer squares are cut short, the re-do/drop rule, the
``--corners`` / ``--overlay`` outputs, and OpenCV's real sample views."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from calib import corners
from calib.boards import Checkerboard
from calib.detect import Detector
from calib.solve import calibrate
from stvision.camera import CameraModel
from stvision.cli import main
from stvision.synth.calibration import board_texture, random_poses, render_view

CAM = CameraModel(
    640, 480, [[535.0, 0, 342.0], [0, 535.0, 235.0], [0, 0, 1]], [-0.27, 0.05, 0.001, 0, 0.1]
)
BOARD = Checkerboard((9, 6), 25.0)
OUTER = 0.45  # the outer squares keep 0.45 of a square, as on OpenCV's sample board


@pytest.fixture(scope="module")
def truncated_views():
    rng = np.random.default_rng(11)
    poses = random_poses(BOARD, CAM, 8, rng, fill=(0.45, 0.75), max_tilt_deg=40)
    tex = board_texture(BOARD, 0.05, outer_fraction=OUTER)
    return [render_view(BOARD, CAM, r, t, S=2, rng=rng, texture=tex) for r, t in poses]


def _errors(det, view) -> np.ndarray:
    """Distances to the truth, allowing for the detector's 180-degree ambiguity."""
    truth = dict(zip(view.ids.tolist(), view.points_px, strict=True))
    n = BOARD.inner_corners[0] * BOARD.inner_corners[1]
    e = [
        np.linalg.norm(
            np.array([p - truth[m(i)] for i, p in zip(det.ids, det.image_px, strict=True)]), axis=1
        )
        for m in (lambda i: int(i), lambda i: n - 1 - int(i))
    ]
    return min(e, key=np.median)


def test_outer_extent_measured():
    """A frontal view of a board whose outer squares are cut to 0.45: measured 0.45 +- 0.04."""
    rvec, tvec = np.array([0.05, -0.04, 0.0]), np.array([-100.0, -62.0, 400.0])
    tex = board_texture(BOARD, 0.05, outer_fraction=OUTER)
    v = render_view(BOARD, CAM, rvec, tvec, S=2, rng=np.random.default_rng(0), texture=tex)
    ext = corners.outer_extent(v.image, v.points_px, BOARD.inner_corners)
    assert set(ext) == {"top", "bottom", "left", "right"}
    for side, e in ext.items():
        assert e == pytest.approx(OUTER, abs=0.04), (side, e)
    full = render_view(BOARD, CAM, rvec, tvec, S=2, rng=np.random.default_rng(0))
    ext_full = corners.outer_extent(full.image, full.points_px, BOARD.inner_corners)
    # full squares: one square (the homography extrapolated past the corners, under distortion)
    assert all(e == pytest.approx(1.0, abs=0.08) for e in ext_full.values()), ext_full


def test_truncated_board_corners_match_truth(truncated_views):
    """Corners of the cut-short board within 0.1 px RMS of the truth, none worse than 1 px
    (with windows unbounded by the board's edge the outer ones were off by up to 5 px; the
    worst left, ~0.65 px, has a 2 px window in a steeply foreshortened corner)."""
    det = Detector(BOARD)
    errs, dropped = [], 0
    for v in truncated_views:
        d = det.detect(v.image, "v")
        assert d.ok, d.reason
        dropped += d.dropped_ids.size
        errs.append(_errors(d, v))
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(e**2)) < 0.1 and e.max() < 1.0, (np.sqrt(np.mean(e**2)), e.max())
    assert dropped <= 2


def test_far_off_guess_redone_from_neighbours(truncated_views):
    """A start 9 px off (and a tiny window that cannot reach the corner) is re-done from the
    position the neighbours predict and lands on the truth."""
    v = truncated_views[1]
    ids, obj = BOARD.object_points()
    start = v.points_px.copy()
    start[20] += (6.0, -7.0)
    win = np.minimum(
        corners.keepout_windows(obj[:, :2], start, corners.grid_keepouts(BOARD.square_mm)),
        corners.edge_windows(
            start, BOARD.inner_corners, corners.outer_extent(v.image, start, BOARD.inner_corners)
        ),
    )
    win[20] = 2.0
    r = corners.refine(v.image, start, win, obj[:, :2], BOARD.square_mm)
    assert r.status[20] == corners.REDONE
    assert np.linalg.norm(r.image_px[20] - v.points_px[20]) < 0.3
    assert r.n_dropped == 0 and r.n_redone == 1
    plain = corners.refine(v.image, start, win)  # without the neighbour check: stays off
    assert np.linalg.norm(plain.image_px[20] - v.points_px[20]) > 5


def test_corner_too_close_to_the_border_dropped():
    img = np.full((60, 60), 128, np.uint8)
    r = corners.refine(img, np.array([[1.0, 30.0], [30.0, 30.0]]), np.array([5.0, 5.0]))
    assert r.status.tolist() == [corners.DROPPED, corners.OK]


@pytest.mark.slow
def test_cli_corners_csv_and_overlay(truncated_views, tmp_path, capsys):
    for k, v in enumerate(truncated_views):
        cv2.imwrite(str(tmp_path / f"v{k}.png"), v.image)
    (tmp_path / "board.yaml").write_text(
        "kind: checkerboard\ninner_corners: [9, 6]\nsquare_mm: 25\n"
    )
    out, csv_path, ov = tmp_path / "cam.yaml", tmp_path / "corners.csv", tmp_path / "ov"
    args = ["calibrate", "--board", str(tmp_path / "board.yaml"), "-o", str(out)]
    rc = main(
        [
            *args,
            "--corners",
            str(csv_path),
            "--overlay",
            str(ov),
            *map(str, sorted(tmp_path.glob("v*.png"))),
        ]
    )
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "corner refinement:" in cap.out and "LOO-lin / LOO" in cap.out
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["image", "corner", "u_px", "v_px", "used"]
    assert len(rows) == 54 * len(truncated_views)
    n_used = sum(int(r["used"]) for r in rows)
    assert n_used == int(cap.out.split(": ")[1].split()[2])  # "... N views, M points"
    by = {(r["image"].rsplit("/", 1)[-1], int(r["corner"])): r for r in rows}
    v0 = truncated_views[0]
    got = np.array(
        [[float(by[("v0.png", i)]["u_px"]), float(by[("v0.png", i)]["v_px"])] for i in range(54)]
    )
    assert min(np.abs(got - v0.points_px).max(), np.abs(got[::-1] - v0.points_px).max()) < 1.0
    d0 = Detector(BOARD).detect(v0.image, "v0")  # the CSV holds exactly what was detected
    np.testing.assert_allclose(got[d0.ids], d0.image_px, atol=1e-4)
    pngs = sorted(p.name for p in ov.glob("*.png"))
    assert pngs == [f"v{k}.png" for k in range(len(truncated_views))]
    img = cv2.imread(str(ov / "v0.png"))
    assert img.shape == (480, 640, 3)
    green = (img[:, :, 1] > 150) & (img[:, :, 0] < 120) & (img[:, :, 2] < 120)
    assert green.sum() > 100  # the used corners are drawn


# ------------------------------------------------------------------ real views
@pytest.mark.slow
def test_opencv_sample_all_corners_used(shared_dir):
    """OpenCV's 13 sample views: >= 98 % of the 702 corners used, RMS <= 0.22 px."""
    folder = shared_dir / "datasets" / "real" / "opencv-chessboard-left"
    files = sorted(folder.glob("left*.jpg"))
    assert len(files) == 13
    det = Detector(BOARD)
    dets = [det.detect(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), f.name) for f in files]
    assert all(d.ok for d in dets)
    cal = calibrate(dets, (640, 480), "pinhole")
    assert cal.n_points >= 0.98 * 702 and cal.rms_px <= 0.22, (cal.n_points, cal.rms_px)
    # the independent corner detector agrees with ours to a fraction of a pixel
    sb = []
    for f, d in zip(files, dets, strict=True):
        ok, c = cv2.findChessboardCornersSB(
            cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), (9, 6), flags=cv2.CALIB_CB_ACCURACY
        )
        if ok:
            c = c.reshape(-1, 2)
            if np.linalg.norm(c[0] - d.image_px[0]) > 5:
                c = c[::-1]
            sb.append(np.linalg.norm(c[d.ids] - d.image_px, axis=1))
    sb = np.concatenate(sb)
    assert np.median(sb) < 0.3, np.median(sb)
