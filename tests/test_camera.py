"""CameraModel: projection against OpenCV, exact undistortion, file round trips."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stvision.camera import CameraModel
from stvision.errors import InputError

K = [[1000.0, 0.0, 640.0], [0.0, 1010.0, 360.0], [0.0, 0.0, 1.0]]
DISTS = {
    "none": np.zeros(5),
    "plumb_bob": np.array([-0.3, 0.15, 0.001, -0.001, -0.05]),
    "rational": np.array([-0.3, 0.15, 0.001, -0.001, -0.05, 0.01, 0.02, 0.003]),
}


def _points(n: int = 200, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-1.0, -0.55, 0.0], [1.0, 0.55, 0.0], (n, 3)) + [0.0, 0.0, 2.0]


@pytest.mark.parametrize("name", list(DISTS))
def test_project_matches_opencv(name: str) -> None:
    cam = CameraModel(1280, 720, K, DISTS[name])
    X = _points()
    ref, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(X), ref.reshape(-1, 2), atol=1e-9)


def test_fisheye_matches_opencv() -> None:
    cam = CameraModel(1280, 720, K, [0.01, -0.02, 0.003, 0.0], "fisheye")
    X = _points()
    ref, _ = cv2.fisheye.projectPoints(
        X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist
    )
    np.testing.assert_allclose(cam.project(X), ref.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(cam.undistort(cam.project(X)), X[:, :2] / X[:, 2:], atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(u=st.floats(0, 1279), v=st.floats(0, 719), name=st.sampled_from(["plumb_bob", "rational"]))
def test_undistort_inverts_distort_everywhere(u: float, v: float, name: str) -> None:
    """Undistortion is exact to 1e-6 px over the whole image (OpenCV's default is not)."""
    cam = CameraModel(1280, 720, K, DISTS[name])
    xy = cam.undistort(np.array([[u, v]]))
    np.testing.assert_allclose(cam.distort(xy), [[u, v]], atol=1e-6)


def test_undistort_px_is_ideal_pinhole() -> None:
    cam = CameraModel(1280, 720, K, DISTS["plumb_bob"])
    X = _points()
    ideal = X[:, :2] / X[:, 2:] @ np.diag([cam.fx, cam.fy]) + [cam.cx, cam.cy]
    np.testing.assert_allclose(cam.undistort_px(cam.project(X)), ideal, atol=1e-7)


@pytest.mark.parametrize("name", ["plumb_bob", "rational"])
def test_filestorage_round_trip(tmp_path, name: str) -> None:
    cam = CameraModel(
        1280, 720, K, DISTS[name], rms_px=0.05, std_intrinsics={"fx": 0.5, "k1": 1e-3}
    )
    path = cam.save(tmp_path / "camera.yaml", board={"kind": "checkerboard", "square_mm": 30.0})
    # readable by plain OpenCV, with the contract's key names
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert int(fs.getNode("image_width").real()) == 1280
    assert int(fs.getNode("image_height").real()) == 720
    np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), cam.K)
    np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(), cam.dist)
    fs.release()
    back = CameraModel.load(path)
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    assert back.rms_px == pytest.approx(0.05)
    assert back.std_intrinsics == {"fx": 0.5, "k1": 1e-3}
    assert back.meta["tool"].startswith("stvision")


@pytest.mark.parametrize(
    "model,dist",
    [
        ("pinhole", DISTS["plumb_bob"]),
        ("pinhole", DISTS["rational"]),
        ("fisheye", np.array([0.01, -0.02, 0.003, 0.0])),
    ],
)
def test_ros_round_trip(tmp_path, model: str, dist: np.ndarray) -> None:
    cam = CameraModel(640, 480, K, dist, model, rms_px=0.04, std_intrinsics={"fx": 0.3})
    back = CameraModel.load(cam.save_ros(tmp_path / "ros.yaml"))
    assert back.rms_px == 0.04 and back.std_intrinsics == {"fx": 0.3}
    assert back.model == model and back.size == (640, 480)
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)


def test_reads_hand_written_ros_file(tmp_path) -> None:
    p = tmp_path / "cam.yaml"
    p.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: narrow\n"
        "camera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0.1, -0.2, 0, 0, 0]}\n"
    )
    cam = CameraModel.load(p)
    assert cam.fx == 500 and cam.dist[1] == -0.2 and cam.meta["camera_name"] == "narrow"


@pytest.mark.parametrize(
    "text,match",
    [
        ("image_width: 640\n", "lacks 'image_height'"),
        ("image_width: 640\nimage_height: 480\n", "lacks 'camera_matrix'"),
        ("- a\n- b\n", "not a YAML mapping"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {data: [1, 2]}\n", "3, 3"),
        ("%YAML:1.0\n---\nimage_width: 640\n", "lacks 'image_height'"),
    ],
)
def test_bad_camera_files(tmp_path, text: str, match: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        CameraModel.load(p)


def test_missing_camera_file(tmp_path) -> None:
    with pytest.raises(InputError, match="not found"):
        CameraModel.load(tmp_path / "nope.yaml")


def test_bad_parameters() -> None:
    with pytest.raises(InputError):
        CameraModel(640, 480, K, [0.1, 0.2, 0.3])
    with pytest.raises(InputError):
        CameraModel(640, 480, [[0, 0, 1], [0, 1, 1], [0, 0, 1]])
