"""Geometry against analytic projections through a distorted camera."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvision.camera import CameraModel
from stvision.errors import InputError
from stvision.geometry import (
    PlaneMapper,
    check_resolution,
    estimate_plane_pose,
    order_corners,
    rest_positions,
    tag_object_points,
)

CAM = CameraModel(
    1280,
    720,
    np.array([[1100.0, 0, 645.2], [0, 1090.0, 357.9], [0, 0, 1]]),
    np.array([-0.28, 0.11, 0.0012, -0.0007, -0.02]),
)
FLIP = np.diag([1.0, -1.0, -1.0])  # plane x right, y up -> camera x right, y down, z away


def rot(rx: float = 0.0, ry: float = 0.0, rz: float = 0.0) -> np.ndarray:
    Rx = cv2.Rodrigues(np.array([np.radians(rx), 0, 0]))[0]
    Ry = cv2.Rodrigues(np.array([0, np.radians(ry), 0]))[0]
    Rz = cv2.Rodrigues(np.array([0, 0, np.radians(rz)]))[0]
    return Rx @ Ry @ Rz


def rot2(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def project_plane(R: np.ndarray, t: np.ndarray, pts_mm: np.ndarray) -> np.ndarray:
    """Project plane points (x, y) through the distorted camera."""
    P = np.column_stack([pts_mm, np.zeros(len(pts_mm))])
    return CAM.project_world(P, cv2.Rodrigues(R)[0], t)


def tag_corners(R, t, centre_mm, size_mm, spin_deg=0.0):
    obj = tag_object_points(size_mm)[:, :2] @ rot2(spin_deg).T + np.asarray(centre_mm)
    return project_plane(R, t, obj)


@pytest.mark.parametrize(
    "angles,t",
    [
        ((0, 0, 0), (0, 0, 1800)),
        ((15, -20, 5), (120, -60, 2200)),
        ((-25, 30, -8), (-200, 100, 2600)),
        ((35, 10, 12), (50, 40, 1500)),
    ],
)
def test_points_map_back_to_exact_mm(angles, t):
    R = FLIP @ rot(*angles)
    t = np.array(t, float)
    c = tag_corners(R, t, (0, 0), 120)
    m = PlaneMapper.from_reference(CAM, c[None], 120)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-500, 500, (50, 2))
    uv = project_plane(R, t, pts)
    inside = np.all((uv > 0) & (uv < [1279, 719]), axis=1)
    assert inside.sum() > 10
    xy = m.map_px(uv[inside])
    np.testing.assert_allclose(xy, pts[inside], atol=1e-6)
    assert m.pose.reproj_rms_px < 1e-6
    assert m.mode == "reference" and m.metadata()["geometry_mode"] == "reference"


@pytest.mark.parametrize("spin", [0.0, 30.0, 44.0, 60.0, -40.0, 100.0, 170.0, -130.0])
def test_axes_follow_image_not_tag_orientation(spin):
    """World x = the tag edge nearest image-horizontal, +right; y perpendicular, +up."""
    R = FLIP @ rot(8, -6, 0)  # nearly frontal: plane x ~ image right, plane y ~ image up
    t = np.array([30.0, -20.0, 2000.0])
    c = tag_corners(R, t, (0, 0), 150, spin)
    m = PlaneMapper.from_reference(CAM, c[None], 150)
    eff = ((spin + 45.0) % 90.0) - 45.0  # the edge nearest the horizontal
    pts = np.array([[200.0, 0.0], [0.0, 150.0], [-120.0, -80.0], [300, 200]])
    xy = m.map_px(project_plane(R, t, pts))
    np.testing.assert_allclose(xy, pts @ rot2(-eff).T, atol=1e-6)


def test_corner_order_does_not_matter():
    R = FLIP @ rot(20, 15, 3)
    t = np.array([0.0, 0.0, 2000.0])
    c = tag_corners(R, t, (0, 0), 120)
    ref = estimate_plane_pose(CAM, c, 120)
    for perm in ([1, 2, 3, 0], [3, 2, 1, 0], [2, 0, 3, 1]):
        p = estimate_plane_pose(CAM, c[perm], 120)
        np.testing.assert_allclose(p.R, ref.R, atol=1e-9)
        np.testing.assert_allclose(p.t, ref.t, atol=1e-6)
    oc = order_corners(c[[2, 0, 3, 1]])
    assert oc[0, 0] < oc[1, 0] and oc[0, 1] < oc[3, 1]  # TL left of TR, above BL


def test_order_corners_follows_the_top_edge_not_the_centroid_directions():
    """A sheared quadrilateral: the top edge is 16 deg from the horizontal, the left edge
    (BL -> TL) 35 deg. Its top-left corner starts the top edge, although another corner
    lies nearer the up-left direction from the centroid (where sorting by the corners'
    angles alone would start)."""
    tl, tr, br, bl = [207.4, 165.1], [262.1, 181.0], [180.3, 269.4], [153.6, 202.2]
    expect = np.array([tl, tr, br, bl])
    for perm in ([0, 1, 2, 3], [2, 3, 0, 1], [3, 2, 1, 0], [1, 3, 0, 2]):
        np.testing.assert_array_equal(order_corners(expect[perm]), expect)
    batch = np.stack([expect[[1, 2, 3, 0]], expect[[3, 0, 2, 1]]])
    np.testing.assert_array_equal(order_corners(batch), np.stack([expect, expect]))


def test_pose_averaging_and_outlier_rejection():
    """Many noisy frames beat one; a wild frame is rejected."""
    R = FLIP @ rot(25, -20, 4)
    t = np.array([50.0, 20.0, 2200.0])
    c = tag_corners(R, t, (0, 0), 100)
    rng = np.random.default_rng(7)
    far = np.array([[600.0, 300.0], [-600.0, -250.0]])
    uv_far = project_plane(R, t, far)
    err1, errN = [], []
    for _ in range(8):
        noisy = c[None] + rng.normal(0, 0.3, (40, 4, 2))
        noisy[5, 2] += 25.0  # one wild frame
        one = PlaneMapper.from_reference(CAM, noisy[0:1], 100)
        many = PlaneMapper.from_reference(CAM, noisy, 100)
        assert many.pose.n_frames == 39
        err1.append(np.abs(one.map_px(uv_far) - far).max())
        errN.append(np.abs(many.map_px(uv_far) - far).max())
    assert np.median(errN) < 0.4 * np.median(err1)


def test_tag_centre_from_corner_rays_is_exact():
    """Corner rays averaged in the plane give the square's centre; the image mean does not."""
    R = FLIP @ rot(35, 25, 0)
    t = np.array([0.0, 0.0, 1200.0])
    m = PlaneMapper.from_reference(CAM, tag_corners(R, t, (0, 0), 100)[None], 100)
    centre = np.array([[350.0, -150.0]])
    c = tag_corners(R, t, centre[0], 160)
    xy, _ = m.map_arrays(np.full((1, 2), np.nan), c[None], None)
    np.testing.assert_allclose(xy, centre, atol=1e-6)
    naive = m.map_px(c.mean(axis=0, keepdims=True))
    assert np.abs(naive - centre).max() > 1e-2  # the perspective bias the corner rays avoid


def test_covariance_matches_monte_carlo():
    R = FLIP @ rot(20, -25, 5)
    t = np.array([0.0, 0.0, 2000.0])
    m = PlaneMapper.from_reference(CAM, tag_corners(R, t, (0, 0), 120)[None], 120)
    uv0 = project_plane(R, t, np.array([[-500.0, 250.0]]))
    C = np.array([[0.04, 0.01], [0.01, 0.02]])
    _, cov = m.map_arrays(uv0, None, C[None])
    rng = np.random.default_rng(3)
    s = rng.multivariate_normal(uv0[0], C, 20000)
    mc = np.cov(m.map_px(s).T)
    np.testing.assert_allclose(cov[0], mc, rtol=0.05, atol=1e-4 * np.abs(mc).max())
    # frontal, no distortion: mm per px = Z / f, y flipped
    cam0 = CameraModel(640, 480, np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]]), [])
    R0 = FLIP
    obj = tag_object_points(100)
    c0 = cam0.project_world(obj, cv2.Rodrigues(R0)[0], np.array([0, 0, 1600.0]))
    m0 = PlaneMapper.from_reference(cam0, c0[None], 100)
    _, cov0 = m0.map_arrays(np.array([[100.0, 50.0]]), None, C[None])
    np.testing.assert_allclose(
        cov0[0], (1600 / 800) ** 2 * np.array([[0.04, -0.01], [-0.01, 0.02]]), rtol=1e-6
    )


def test_scale_mode():
    m = PlaneMapper.from_scale(None, 0.5)
    np.testing.assert_allclose(m.map_px(np.array([[10.0, 20.0]])), [[5.0, -10.0]])
    assert m.metadata()["geometry_mode"] == "scale"
    assert "ignored" in m.metadata()["distortion"]
    md = PlaneMapper.from_scale(CAM, 0.25)
    uv = np.array([[100.0, 80.0], [1200.0, 650.0]])
    und = CAM.undistort_px(uv)
    np.testing.assert_allclose(
        md.map_px(uv), np.column_stack([0.25 * und[:, 0], -0.25 * und[:, 1]])
    )
    _, cov = md.map_arrays(np.array([[640.0, 360.0]]), None, np.diag([0.01, 0.01])[None])
    assert cov[0, 0, 0] == pytest.approx(0.25**2 * 0.01, rel=0.05)


def test_rest_positions_and_nan_rows():
    t = np.arange(6) * 0.1
    xy = np.zeros((6, 2, 2))
    xy[:, 0, 0] = [np.nan, 1, 2, 3, 4, 5]
    xy[:, 1, 1] = [7, 8, 9, 10, 11, 12]
    valid = np.isfinite(xy).all(axis=2)
    r, n = rest_positions(t, xy, valid)
    np.testing.assert_allclose(r, [[1, 0], [0, 7]])
    r, n = rest_positions(t, xy, valid, (0.15, 0.35))
    np.testing.assert_allclose(r, [[2.5, 0], [0, 9.5]])
    assert list(n) == [2, 2]
    m = PlaneMapper.from_scale(None, 1.0)
    assert np.all(np.isnan(m.map_px(np.array([[np.nan, 1.0]]))))


def test_errors():
    with pytest.raises(InputError, match="640x480"):
        check_resolution(CAM, (640, 480), "the video")
    check_resolution(CAM, (1280, 720), "the video")
    with pytest.raises(InputError, match="no frame"):
        estimate_plane_pose(CAM, np.full((3, 4, 2), np.nan), 100)


def test_rest_homographies_identity_and_scale_mode():
    """Per-row rest homographies: the identity changes nothing; in scale mode a known
    homography of normalised coordinates acts on the undistorted pixels."""
    R = FLIP @ rot(12, -8, 3)
    t = np.array([60.0, -40.0, 2000.0])
    m = PlaneMapper.from_reference(CAM, tag_corners(R, t, (0, 0), 120)[None], 120)
    uv = np.array([[100.0, 200.0], [640.0, 360.0], [1100.0, 650.0], [np.nan, 3.0]])
    I = np.broadcast_to(np.eye(3), (4, 3, 3))
    np.testing.assert_allclose(m.map_px(uv, I), m.map_px(uv), atol=1e-9, equal_nan=True)
    xy, cov = m.map_arrays(uv, None, np.broadcast_to(np.eye(2) * 0.01, (4, 2, 2)), I)
    xy0, cov0 = m.map_arrays(uv, None, np.broadcast_to(np.eye(2) * 0.01, (4, 2, 2)))
    np.testing.assert_allclose(xy, xy0, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(cov, cov0, rtol=1e-6, equal_nan=True)
    s = PlaneMapper.from_scale(CAM, 0.5)
    shift = np.array([[1.0, 0, 0.01], [0, 1.0, -0.02], [0, 0, 1.0]])  # normalised units
    got = s.map_px(uv[:3], shift) - s.map_px(uv[:3])
    np.testing.assert_allclose(got[:, 0], 0.5 * CAM.fx * 0.01, rtol=1e-9)
    np.testing.assert_allclose(got[:, 1], -0.5 * CAM.fy * -0.02, rtol=1e-9)
    # the Jacobian of mm in rest normalised coordinates, against central differences
    x0 = CAM.undistort(uv[:3])
    J = m.rest_jacobian(x0)
    h = 1e-6
    for k in range(2):
        d = np.zeros(2)
        d[k] = h
        H1 = np.array([[1, 0, d[0]], [0, 1, d[1]], [0, 0, 1.0]])
        H2 = np.array([[1, 0, -d[0]], [0, 1, -d[1]], [0, 0, 1.0]])
        num = (m.map_px(uv[:3], H1) - m.map_px(uv[:3], H2)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], num, rtol=1e-5)
