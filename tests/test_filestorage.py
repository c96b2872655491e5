"""The FileStorage reader against OpenCV's own writer (YAML, JSON, XML), and its refusals."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvision.camera import CameraModel
from stvision.errors import InputError
from stvision.filestorage import read_filestorage

K = np.array([[512.25, 0.0, 323.2], [0.0, 511.75, 177.1], [0.0, 0.0, 1.0]])
DIST = np.array([[-0.1, 0.04, 0.0006, -0.0004, 0.00125]])


@pytest.mark.parametrize("suffix", [".yaml", ".json", ".xml"])
def test_reads_what_opencv_writes(tmp_path, suffix: str) -> None:
    p = tmp_path / f"cam{suffix}"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 360)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", DIST)
    fs.write("distortion_model", "pinhole")
    fs.write("rms_px", 0.3125)
    fs.write("note", "made by OpenCV")
    rgb = np.arange(2 * 3 * 3, dtype=np.float64).reshape(2, 3, 3)
    fs.write("multi", rgb)
    fs.release()
    data = read_filestorage(p, p.read_text())
    np.testing.assert_array_equal(data["camera_matrix"], K)
    np.testing.assert_array_equal(data["distortion_coefficients"], DIST)
    np.testing.assert_array_equal(data["multi"], rgb)
    assert data["image_width"] == 640 and data["rms_px"] == 0.3125
    assert data["note"] == "made by OpenCV" and data["distortion_model"] == "pinhole"
    cam = CameraModel.load(p)
    np.testing.assert_array_equal(cam.K, K)
    np.testing.assert_array_equal(cam.dist, DIST.ravel())
    assert cam.meta["note"] == "made by OpenCV"


def test_skew_is_refused_clearly(tmp_path) -> None:
    p = tmp_path / "skew.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 360)
    Ks = K.copy()
    Ks[0, 1] = 0.5
    fs.write("camera_matrix", Ks)
    fs.release()
    with pytest.raises(InputError, match="skew must be 0"):
        CameraModel.load(p)


@pytest.mark.slow
def test_refusals_name_the_file(tmp_path) -> None:
    p = tmp_path / "c.xml"
    bomb = '<?xml version="1.0"?><!DOCTYPE a [<!ENTITY x "xx">]><opencv_storage/>'
    with pytest.raises(InputError, match="DOCTYPE"):
        read_filestorage(p, bomb)
    big = "%YAML:1.0\nm: !!opencv-matrix\n  rows: 100000\n  cols: 100000\n  dt: d\n  data: []\n"
    with pytest.raises(InputError, match="'m'.*small integer"):
        read_filestorage(p, big)
    with pytest.raises(InputError, match="malformed matrix 'm'"):
        read_filestorage(p, "%YAML:1.0\nm: !!opencv-matrix\n  rows: 2\n  cols: 2\n  data: [1]\n")
    with pytest.raises(InputError, match="data must be numbers"):
        read_filestorage(p, "%YAML:1.0\nm: !!opencv-matrix\n  rows: 1\n  cols: 1\n  data: [x]\n")
    with pytest.raises(InputError, match="not valid JSON"):
        read_filestorage(p, "{ nope")
    with pytest.raises(InputError, match="top level is not a mapping"):
        read_filestorage(p, "%YAML:1.0\n- 1\n- 2\n")
    deep = "%YAML:1.0\na: " + "[" * 5000 + "]" * 5000 + "\n"
    with pytest.raises(InputError, match=str(p.name)):
        read_filestorage(p, deep)
