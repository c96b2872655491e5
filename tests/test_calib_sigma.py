"""The calibration's standard deviations against independent truth: OpenCV's own formal
covariance, synthetic views with errors correlated within each view, and OpenCV's real sample."""

from __future__ import annotations

import copy

import cv2
import numpy as np
import pytest

from calib.boards import Checkerboard
from calib.detect import Detector
from calib.report import format_report, warnings
from calib.solve import calibrate
from stvision.camera import CameraModel
from stvision.synth.calibration import random_poses, render_view

CAM = CameraModel(
    480, 360, [[420.0, 0, 243.0], [0, 421.0, 178.0], [0, 0, 1]], [-0.22, 0.06, 0.0008, -0.0005, 0.0]
)
BOARD = Checkerboard((7, 5), 20.0)
TRUTH = dict(fx=420.0, fy=421.0, cx=243.0, cy=178.0, k1=-0.22, k2=0.06, p1=0.0008, p2=-0.0005)
TRUTH["k3"] = 0.0


@pytest.fixture(scope="module")
def detections():
    rng = np.random.default_rng(7)
    poses = random_poses(BOARD, CAM, 12, rng, fill=(0.4, 0.7), max_tilt_deg=40)
    det = Detector(BOARD)
    return [
        det.detect(render_view(BOARD, CAM, r, t, S=2, rng=rng).image, f"v{k:02d}")
        for k, (r, t) in enumerate(poses)
    ]


def test_formal_std_is_opencvs(detections):
    """The formal std computed here (numerical Jacobian, Schur complement of the poses) is the
    one cv2.calibrateCameraExtended reports for the same corners and solution."""
    cal = calibrate(detections, CAM.size, "pinhole")
    obj = [v.object_mm.astype(np.float32) for v in cal.views]
    img = [v.image_px.astype(np.float32) for v in cal.views]
    K, D = cal.camera.K.copy(), cal.camera.dist.copy()
    out = cv2.calibrateCameraExtended(
        obj, img, CAM.size, K, D, flags=cv2.CALIB_USE_INTRINSIC_GUESS, criteria=(3, 200, 1e-12)
    )
    std_cv = np.ravel(out[5])[:9]
    ours = np.array([cal.std_formal[k] for k in TRUTH])
    np.testing.assert_allclose(ours, std_cv, rtol=0.02)


@pytest.mark.slow
def test_std_honest_with_errors_correlated_within_views(detections):
    """Each view's corners shifted together by a random smooth field (~0.3 px, as from a board
    that is not flat): over 12 draws the truth's z-scores have RMS ~1 with the reported std,
    while the formal std (independent errors) is several times too small."""
    z_std, z_formal, ratios = [], [], []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        dets = copy.deepcopy(detections)
        for d in dets:
            c = (d.image_px - [240.0, 180.0]) / 240.0
            quad = np.column_stack([c[:, 0] ** 2, c[:, 0] * c[:, 1], c[:, 1] ** 2])
            d.image_px = (
                d.image_px
                + rng.normal(0, 0.25, 2)
                + c @ rng.normal(0, 0.25, (2, 2)).T
                + quad @ rng.normal(0, 0.25, (2, 3)).T
            )
        cal = calibrate(dets, CAM.size, "pinhole")
        z_std += [(cal.params[k] - t) / cal.std[k] for k, t in TRUTH.items()]
        z_formal += [(cal.params[k] - t) / cal.std_formal[k] for k, t in TRUTH.items()]
        ratios += list(cal.std_ratio().values())
    z_std, z_formal = np.array(z_std), np.array(z_formal)
    rms = float(np.sqrt(np.mean(z_std**2)))
    assert 0.7 < rms < 1.5, rms
    assert np.mean(np.abs(z_std) > 3) <= 0.05
    assert np.sqrt(np.mean(z_formal**2)) > 2.5  # the test has teeth: formal is too small
    assert all(1 / 1.5 <= r <= 1.5 for r in ratios), (min(ratios), max(ratios))


def test_truth_inside_3_sigma_clean_views(detections):
    cal = calibrate(detections, CAM.size, "pinhole")
    for k, t in TRUTH.items():
        assert abs(cal.params[k] - t) <= 3 * cal.std[k], (k, cal.params[k], t, cal.std[k])
    assert cal.std_jackknife is not None
    assert all(1 / 1.5 <= r <= 1.5 for r in cal.std_ratio().values()), cal.std_ratio()
    assert cal.camera.std_intrinsics == cal.std
    text = format_report(cal)
    assert "LOO-lin / LOO" in text and "agree within 1.5x: yes" in text


def test_three_views_no_jackknife(detections):
    cal = calibrate(detections[:3], CAM.size, "pinhole")
    assert cal.std_jackknife is None and cal.std == pytest.approx(cal.std_linearised)
    assert any("too few views to leave one out" in w for w in warnings(cal))


def test_opencv_sample_std_matches_leave_one_out(shared_dir):
    """OpenCV's 13 real views: the linearised and re-solved leave-one-view-out std agree within
    1.5x on every parameter, and the formal std is >2x below them for cx and k1 (errors are
    correlated within these views)."""
    folder = shared_dir / "datasets" / "real" / "opencv-chessboard-left"
    det = Detector(Checkerboard((9, 6), 25.0))
    dets = [
        det.detect(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), f.name)
        for f in sorted(folder.glob("left*.jpg"))
    ]
    cal = calibrate(dets, (640, 480), "pinhole")
    ratio = cal.std_ratio()
    assert len(ratio) == 9 and all(1 / 1.5 <= r <= 1.5 for r in ratio.values()), ratio
    for k in ("cx", "k1"):
        assert cal.std[k] > 2 * cal.std_formal[k], (k, cal.std[k], cal.std_formal[k])
    # OpenCV's published solution (fixed aspect ratio, k3 free) lies within our 3 sigma
    fs = cv2.FileStorage(str(folder / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    fs.release()
    for k, v in (("cx", K[0, 2]), ("cy", K[1, 2])):
        assert abs(cal.params[k] - v) <= 3 * cal.std[k], (k, cal.params[k], v, cal.std[k])
