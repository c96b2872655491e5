"""Pixels to millimetres in the reference plane.

Two modes:

``reference`` (a reference tag of known size, and a calibrated camera)
    The pose of the reference tag's plane is estimated once, robustly, from its four
    corners over several frames (the first frames or a rest window): the corners are
    undistorted to normalised coordinates, the frames whose corners stray from the median
    are dropped, the rest are averaged, and ``solvePnP`` (``IPPE_SQUARE``, both solutions
    compared, then Levenberg-Marquardt refinement) gives the pose. A target's pixel is
    undistorted and its ray intersected with that plane. For tags, the four corner rays are
    intersected and the four plane points averaged: the exact centre of the square (the
    image of a square's centre is not the mean of its corners' images under perspective).

``scale`` (no reference tag: ``scale_mm_per_px`` of the targets file)
    ``x_mm = s * u``, ``y_mm = -s * v`` with ``(u, v)`` undistorted pixels (raw pixels
    when no camera is given; distortion is then ignored).

World axes: origin at the reference tag's centre; x along whichever edge
of the reference tag is closest to the image horizontal, positive toward image-right; y in
the plane, perpendicular to x, positive toward image-up; z = x cross y (toward the camera).
The choice uses only the image geometry, never the tag's internal orientation (generators
disagree on it). Corner order on input does not matter beyond being cyclic.

Covariances are propagated with the Jacobian of the px -> mm map at the observed centre
(central differences through the exact undistortion and the ray-plane intersection).

A moving camera (:mod:`stvision.camera_motion`): the mapping takes per-row homographies
``hc`` that carry each row's undistorted normalised coordinates back to where the point
would be seen from the camera's rest pose; the plane (or scale) map then applies as for a
still camera.

Displacement relative to the start or a rest window: :func:`rest_positions`.

(About 600 lines: the mapper's still- and moving-camera paths share its projective map and
its covariance stencil, so they stay in one class.)
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from stvision.camera import CameraModel
from stvision.camera_motion.points import ImageModel
from stvision.errors import InputError
from stvision.records import Observation, PlanePoint

__all__ = [
    "PlanePose",
    "PlaneMapper",
    "estimate_plane_pose",
    "order_corners",
    "choose_axes",
    "tag_object_points",
    "rest_positions",
    "check_resolution",
]

log = logging.getLogger(__name__)

_JAC_STEP_PX = 0.25
_JAC_OFFSETS = np.array(
    [[_JAC_STEP_PX, 0], [-_JAC_STEP_PX, 0], [0, _JAC_STEP_PX], [0, -_JAC_STEP_PX]]
)


def tag_object_points(size_mm: float) -> np.ndarray:
    """Corners of a square tag of edge ``size_mm`` in its own plane (z = 0).

    Order: (-h, h), (h, h), (h, -h), (-h, -h) — the order ``SOLVEPNP_IPPE_SQUARE`` expects,
    matching image corners given clockwise on screen from the top-left.
    """
    h = 0.5 * float(size_mm)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def order_corners(corners: np.ndarray) -> np.ndarray:
    """Put four image corners in the order TL, TR, BR, BL as seen in the image (v downward).

    The corners are sorted by their angle about the centroid (clockwise on screen: the
    cyclic order of a convex quadrilateral, whatever the input order), and the cycle starts
    at the corner from which the edge pointing most nearly toward image-right leaves: the
    top edge, the one nearest the image horizontal (exact ties: the first corner in angle
    order). The start follows the edges, not the corners' directions from the centroid,
    which shear and perspective turn away from the edges' directions.

    Parameters
    ----------
    corners : ndarray
        ``(4, 2)`` or ``(..., 4, 2)`` corners in any order.

    Returns
    -------
    ndarray
        Same shape, float64: TL, TR, BR, BL (each group of four reordered).
    """
    c = np.asarray(corners, dtype=np.float64)
    if c.ndim > 2:
        return np.stack([order_corners(x) for x in c.reshape(-1, 4, 2)]).reshape(c.shape)
    c = c.reshape(4, 2)
    centre = c.mean(axis=0)
    ang = np.arctan2(c[:, 1] - centre[1], c[:, 0] - centre[0])  # increasing = clockwise
    c = c[np.argsort(ang)]
    d = np.roll(c, -1, axis=0) - c
    cosx = d[:, 0] / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    k = int(np.argmax(cosx + 1e-9 * np.arange(4)[::-1]))  # near ties: the first corner wins
    return np.roll(c, -k, axis=0)


@dataclass(frozen=True)
class PlanePose:
    """The reference plane's pose: ``X_cam = R @ X_world + t`` (mm).

    Attributes
    ----------
    R : ndarray, (3, 3)
        Rotation world -> camera; its columns are the world axes in the camera frame.
    t : ndarray, (3,)
        World origin (the reference tag's centre) in the camera frame, mm.
    reproj_rms_px : float
        RMS reprojection error of the averaged corners (distorted pixels).
    n_frames : int
        Frames averaged.
    corner_std_px : float
        RMS scatter of the per-frame corners about their mean (px), a noise estimate.
    alt_ratio : float
        Reprojection error of IPPE's other solution over the chosen one's (a large ratio
        means the tilt is well determined).
    """

    R: np.ndarray
    t: np.ndarray
    reproj_rms_px: float = float("nan")
    n_frames: int = 1
    corner_std_px: float = float("nan")
    alt_ratio: float = float("nan")

    @property
    def normal(self) -> np.ndarray:
        """Plane normal (world z) in the camera frame."""
        return self.R[:, 2]

    @property
    def tilt_deg(self) -> float:
        """Angle between the plane's normal and the optical axis."""
        return float(np.degrees(np.arccos(min(1.0, abs(self.R[2, 2])))))

    def rvec(self) -> np.ndarray:
        import cv2

        return cv2.Rodrigues(self.R)[0].ravel()


def choose_axes(R_tag: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation ``A`` from world axes to the axes of a tag at pose ``(R_tag, t)``.

    The world axes of the module docstring, chosen from the image geometry only: x the
    tag's in-plane axis pointing most nearly toward image-right, y perpendicular to it in the
    plane toward image-up, z = x cross y. The plane's rotation is ``R_tag @ A``.
    """
    cands = [np.array(v, float) for v in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0))]
    c0 = t / t[2]
    step = 1e-3 * np.linalg.norm(t)

    def img_dir(a: np.ndarray) -> np.ndarray:
        p = t + step * (R_tag @ a)
        d = p[:2] / p[2] - c0[:2]
        return d / np.linalg.norm(d)

    # image direction (normalised undistorted coords: x right, y down) of each candidate
    best = max(cands, key=lambda a: img_dir(a)[0])  # most toward image-right
    x_axis = best
    y_axis = np.cross(np.array([0.0, 0.0, 1.0]), x_axis)  # in-plane perpendicular
    if img_dir(y_axis)[1] > 0:  # pointing image-down: flip toward image-up
        y_axis = -y_axis
    z_axis = np.cross(x_axis, y_axis)
    return np.stack([x_axis, y_axis, z_axis], axis=1)


def estimate_plane_pose(
    camera: CameraModel,
    corners_px: np.ndarray,
    size_mm: float,
    *,
    reject_sigma: float = 4.0,
) -> PlanePose:
    """Estimate the reference plane's pose from the reference tag's corners.

    Parameters
    ----------
    camera : CameraModel
        Calibrated camera.
    corners_px : ndarray
        ``(M, 4, 2)`` (or ``(4, 2)``) distorted corner pixels in M frames (OpenCV
        convention; any cyclic order — they are re-ordered here). NaN frames are ignored.
    size_mm : float
        The tag's outer border edge.
    reject_sigma : float
        Frames with a corner farther than this many robust standard deviations from the
        median corner are left out of the average.

    Returns
    -------
    PlanePose

    Raises
    ------
    InputError
        If no frame has finite corners or the pose cannot be solved.
    """
    import cv2

    c = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    c = c[np.all(np.isfinite(c), axis=(1, 2))]
    if len(c) == 0:
        raise InputError("reference tag: no frame with its four corners")
    c = order_corners(c).reshape(-1, 4, 2)
    xy = camera.undistort(c.reshape(-1, 2)).reshape(-1, 4, 2)  # normalised
    f = 0.5 * (camera.fx + camera.fy)
    med = np.median(xy, axis=0)
    dev_px = np.linalg.norm(xy - med, axis=2) * f  # (M, 4)
    mad = 1.4826 * np.median(dev_px) + 1e-3
    keep = np.all(dev_px <= reject_sigma * mad + 0.05, axis=1)
    if not np.any(keep):
        keep[:] = True
    xy_mean = xy[keep].mean(axis=0)
    scatter = float(np.sqrt(np.mean(np.sum((xy[keep] - xy_mean) ** 2, axis=2)))) * f
    obj = tag_object_points(size_mm)
    img = np.ascontiguousarray(xy_mean.reshape(-1, 1, 2))
    eye = np.eye(3)
    try:
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
            obj, img, eye, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
    except cv2.error as exc:
        raise InputError(f"reference tag pose: solvePnP failed ({exc.err})") from None
    if not n:
        raise InputError("reference tag pose: solvePnP found no solution")
    sols = []
    for rv, tv in zip(rvecs, tvecs, strict=True):
        rv, tv = cv2.solvePnPRefineLM(obj, img, eye, None, rv.copy(), tv.copy())
        proj = camera.project_world(obj, rv, tv)
        err = float(np.sqrt(np.mean(np.sum((proj - c[keep].mean(axis=0)) ** 2, axis=1))))
        sols.append((err, rv.ravel(), tv.ravel()))
    sols.sort(key=lambda s: s[0])
    err, rv, tv = sols[0]
    alt = sols[1][0] / max(err, 1e-12) if len(sols) > 1 else float("inf")
    R_tag = cv2.Rodrigues(rv)[0]
    if tv[2] <= 0:
        raise InputError("reference tag pose: the tag is behind the camera")
    A = choose_axes(R_tag, tv)
    R = R_tag @ A
    return PlanePose(R, tv.copy(), err, int(np.count_nonzero(keep)), scatter, float(alt))


def check_resolution(camera: CameraModel | None, size: tuple[int, int], what: str) -> None:
    """Raise :class:`InputError` when the camera file's image size differs from the video's."""
    if camera is None:
        return
    if tuple(size) != (camera.width, camera.height):
        raise InputError(
            f"camera file is for {camera.width}x{camera.height} images but {what} is "
            f"{size[0]}x{size[1]} (wrong camera file, or a resized video)"
        )


@dataclass
class PlaneMapper:
    """Map pixel observations to plane coordinates in mm (absolute, world frame).

    Build it with :meth:`from_reference` or :meth:`from_scale`.
    """

    camera: CameraModel | None
    pose: PlanePose | None = None
    scale_mm_per_px: float | None = None
    meta: dict[str, str] = field(default_factory=dict)
    _ginv: tuple | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def mode(self) -> str:
        return "reference" if self.pose is not None else "scale"

    @classmethod
    def from_reference(
        cls,
        camera: CameraModel,
        corners_px: np.ndarray,
        size_mm: float,
        *,
        reference_name: str = "reference",
        tag_id: int | None = None,
    ) -> PlaneMapper:
        """Reference-plane mode from the reference tag's corners over several frames."""
        pose = estimate_plane_pose(camera, corners_px, size_mm)
        if pose.alt_ratio < 1.5:
            log.warning(
                "reference tag pose is ambiguous (tilt %.1f deg, the other solution fits "
                "%.2fx worse): the plane's tilt may be wrong; use a larger reference tag",
                pose.tilt_deg,
                pose.alt_ratio,
            )
        meta = {
            "geometry_mode": "reference",
            "reference": reference_name,
            "reference_tag_id": "" if tag_id is None else str(tag_id),
            "reference_size_mm": f"{size_mm:g}",
            "plane_rvec": " ".join(f"{v:.9g}" for v in pose.rvec()),
            "plane_tvec_mm": " ".join(f"{v:.9g}" for v in pose.t),
            "plane_tilt_deg": f"{pose.tilt_deg:.4f}",
            "pose_frames": str(pose.n_frames),
            "pose_reproj_rms_px": f"{pose.reproj_rms_px:.5f}",
            "pose_corner_std_px": f"{pose.corner_std_px:.5f}",
            "pose_ambiguity_ratio": f"{pose.alt_ratio:.3g}",
            "axes": "x along the reference tag edge nearest image-horizontal, +right; "
            "y in-plane, +image-up; origin at the reference tag centre",
        }
        return cls(camera, pose, None, meta)

    @classmethod
    def from_scale(cls, camera: CameraModel | None, scale_mm_per_px: float) -> PlaneMapper:
        """Scale mode (no reference tag): ``x = s u``, ``y = -s v`` in undistorted pixels."""
        if camera is None:
            log.warning(
                "no camera file: using scale_mm_per_px on raw pixels (lens distortion ignored)"
            )
        meta = {
            "geometry_mode": "scale",
            "scale_mm_per_px": f"{scale_mm_per_px:g}",
            "distortion": "ignored (no camera file)" if camera is None else "corrected",
            "axes": "x image-right, y image-up (undistorted pixels times scale_mm_per_px); "
            "no reference tag",
        }
        return cls(camera, None, float(scale_mm_per_px), meta)

    def map_px(self, uv_px: np.ndarray, hc: np.ndarray | None = None) -> np.ndarray:
        """Map ``(N, 2)`` distorted pixels to ``(N, 2)`` plane coordinates (mm).

        ``hc`` (``(N, 3, 3)`` or ``(3, 3)``, optional): per-row map of normalised
        coordinates to the camera's rest pose (:mod:`stvision.camera_motion`).
        Non-finite input rows give NaN rows.
        """
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        if hc is not None:
            return self._map_moved(uv, np.asarray(hc, dtype=np.float64))
        ok = np.isfinite(uv).all(axis=1)
        if ok.all():  # the usual case: no row selection
            ok = slice(None)
        elif not ok.any():
            return np.full(uv.shape, np.nan)
        out = np.full(uv.shape, np.nan)
        if self.pose is None:
            p = self.camera.undistort_px(uv[ok]) if self.camera is not None else uv[ok]
            s = float(self.scale_mm_per_px)  # type: ignore[arg-type]
            out[ok, 0] = s * p[:, 0]
            out[ok, 1] = -s * p[:, 1]
            return out
        assert self.camera is not None
        xy = self.camera.undistort(uv[ok])
        # the ray through (x, y, 1) meets the plane X_cam = R[:, :2] (X, Y) + t where
        # (X, Y, 1) / s = G^-1 (x, y, 1), G = [r1 r2 t], s the ray's depth: exact ray-plane
        # intersection as one projective map
        Gi = self._plane_inverse()
        q = xy @ Gi[:, :2].T + Gi[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pw = q[:, :2] / q[:, 2:3]
        pw[~(q[:, 2] > 0)] = np.nan  # ray parallel to or away from the plane
        if isinstance(ok, slice):
            return pw
        out[ok] = pw
        return out

    def _map_moved(self, uv: np.ndarray, hc: np.ndarray) -> np.ndarray:
        """:meth:`map_px` through per-row rest homographies ``hc``."""
        xy = ImageModel(self.camera).normalise(uv)
        if hc.ndim == 2:  # one homography for every row (a live frame)
            M1 = hc if self.pose is None else self._plane_inverse() @ hc
            q = xy @ M1[:, :2].T + M1[:, 2]
            return self._finish_moved(q)
        M = (
            hc
            if self.pose is None
            else np.einsum("ij,njk->nik", self._plane_inverse(), hc.reshape(-1, 3, 3))
        )
        M = np.broadcast_to(M.reshape(-1, 3, 3), (len(uv), 3, 3))
        q = np.einsum("nij,nj->ni", M[:, :, :2], xy) + M[:, :, 2]
        return self._finish_moved(q)

    def _finish_moved(self, q: np.ndarray) -> np.ndarray:
        """Homogeneous rest coordinates ``q`` (plane or normalised) to mm."""
        with np.errstate(divide="ignore", invalid="ignore"):
            pw = q[:, :2] / q[:, 2:3]
        if self.pose is not None:
            pw[~(q[:, 2] > 0)] = np.nan
            return pw
        s = float(self.scale_mm_per_px)  # type: ignore[arg-type]
        px = self._scale_px(pw)
        return np.column_stack([s * px[:, 0], -s * px[:, 1]])

    def _scale_px(self, xy: np.ndarray) -> np.ndarray:
        """Scale mode: normalised coordinates to undistorted pixels (raw without a camera)."""
        if self.camera is None:
            return xy * ImageModel(None).f_px
        return np.column_stack(
            [self.camera.fx * xy[:, 0] + self.camera.cx, self.camera.fy * xy[:, 1] + self.camera.cy]
        )

    def rest_jacobian(self, xy0: np.ndarray) -> np.ndarray:
        """``(T, 2, 2)`` d(x_mm, y_mm) / d(rest normalised coordinates) at ``xy0`` (T, 2)."""
        xy0 = np.asarray(xy0, dtype=np.float64).reshape(-1, 2)
        if self.pose is None:
            s = float(self.scale_mm_per_px)  # type: ignore[arg-type]
            f = (
                (ImageModel(None).f_px,) * 2
                if self.camera is None
                else (self.camera.fx, self.camera.fy)
            )
            return np.broadcast_to(np.diag([s * f[0], -s * f[1]]), (len(xy0), 2, 2)).copy()
        Gi = self._plane_inverse()
        q = xy0 @ Gi[:, :2].T + Gi[:, 2]
        P = q[:, :2] / q[:, 2:3]
        J = Gi[None, :2, :2] - P[:, :, None] * Gi[None, 2:3, :2]
        return J / q[:, 2, None, None]

    def rest_normalised(self, uv_px: np.ndarray) -> np.ndarray:
        """Normalised coordinates of distorted pixels (the camera motion's image model)."""
        return ImageModel(self.camera).normalise(uv_px)

    def plane_matrix(self) -> np.ndarray:
        """``G0``: the plane at rest, ``[r1 r2 t]`` (identity in scale mode)."""
        if self.pose is None:
            return np.eye(3)
        return np.column_stack([self.pose.R[:, 0], self.pose.R[:, 1], self.pose.t])

    def _plane_inverse(self) -> np.ndarray:
        """``G^-1`` for ``G = [r1 r2 t]`` of the plane pose (cached per pose)."""
        pose = self.pose
        assert pose is not None
        cached = self._ginv
        if cached is None or cached[0] is not pose:
            G = np.column_stack([pose.R[:, 0], pose.R[:, 1], pose.t])
            cached = self._ginv = (pose, np.linalg.inv(G))
        return cached[1]

    def jacobian(self, uv_px: np.ndarray, step_px: float = _JAC_STEP_PX) -> np.ndarray:
        """``(N, 2, 2)`` Jacobians d(x_mm, y_mm)/d(u_px, v_px) at ``(N, 2)`` pixels."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        h = float(step_px)
        offs = np.array([[h, 0], [-h, 0], [0, h], [0, -h]])
        pts = (uv[:, None, :] + offs[None]).reshape(-1, 2)
        m = self.map_px(pts).reshape(-1, 4, 2)
        J = np.empty((len(uv), 2, 2))
        J[:, :, 0] = (m[:, 0] - m[:, 1]) / (2 * h)
        J[:, :, 1] = (m[:, 2] - m[:, 3]) / (2 * h)
        return J

    def map_arrays(
        self,
        uv_px: np.ndarray,
        corners_px: np.ndarray | None = None,
        cov_px2: np.ndarray | None = None,
        hc: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised mapping of many observations.

        Parameters
        ----------
        uv_px : ndarray, (N, 2)
            Observed centres (distorted pixels); NaN = invalid.
        corners_px : ndarray, (N, 4, 2), optional
            Tag corners; rows with four finite corners use the corner-average (exact
            centre of the square, reference mode); others fall back to ``uv_px``.
        cov_px2 : ndarray, (N, 2, 2), optional
            Covariance of ``uv_px``; NaN gives NaN.
        hc : ndarray, (N, 3, 3), optional
            Per-row rest homographies of a moving camera (see :meth:`map_px`).

        Returns
        -------
        xy_mm : ndarray, (N, 2)
        cov_mm2 : ndarray, (N, 2, 2)
        """
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        N = len(uv)
        centre = uv.copy()
        uv_ok = np.isfinite(uv).all(axis=1)
        has = np.zeros(N, dtype=bool)
        c = None
        if corners_px is not None:
            c = np.asarray(corners_px, dtype=np.float64).reshape(N, 4, 2)
            has = np.isfinite(c).all(axis=(1, 2))
            miss = has & ~uv_ok
            if miss.any():
                centre[miss] = c[miss].mean(axis=1)
        jac = np.zeros(N, dtype=bool)
        C = None
        if cov_px2 is not None:
            C = np.asarray(cov_px2, dtype=np.float64).reshape(N, 2, 2)
            jac = np.isfinite(centre).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
        # one mapping call for centres, corners and the Jacobian's stencil (the per-call
        # cost of the iterated undistortion dominates at a few targets per frame)
        h = _JAC_STEP_PX
        nc, nj = 4 * int(has.sum()), 4 * int(jac.sum())
        parts = [centre]
        if nc:
            parts.append(c[has].reshape(-1, 2))
        if nj:
            parts.append((centre[jac][:, None, :] + _JAC_OFFSETS).reshape(-1, 2))
        hrows = None
        if hc is not None and np.ndim(hc) == 2:
            hrows = np.asarray(hc, dtype=np.float64)  # one for all rows
        elif hc is not None:
            H = np.broadcast_to(np.asarray(hc, dtype=np.float64).reshape(-1, 3, 3), (N, 3, 3))
            hp = [H]
            if nc:
                hp.append(np.repeat(H[has], 4, axis=0))
            if nj:
                hp.append(np.repeat(H[jac], 4, axis=0))
            hrows = np.concatenate(hp) if len(hp) > 1 else H
        m = self.map_px(np.concatenate(parts) if len(parts) > 1 else centre, hrows)
        xy = m[:N].copy()
        if nc and self.pose is not None:  # the corner average: the square's exact centre
            xy[has] = m[N : N + nc].reshape(-1, 4, 2).sum(axis=1) * 0.25
        cov = np.full((N, 2, 2), np.nan)
        if nj:
            mj = m[N + nc :].reshape(-1, 4, 2)
            J = np.empty((len(mj), 2, 2))
            J[:, :, 0] = (mj[:, 0] - mj[:, 1]) * (0.5 / h)
            J[:, :, 1] = (mj[:, 2] - mj[:, 3]) * (0.5 / h)
            cov[jac] = J @ C[jac] @ J.transpose(0, 2, 1)
        return xy, cov

    def map_observations(
        self, observations: Sequence[Observation], hc: np.ndarray | None = None
    ) -> list[PlanePoint]:
        """Map observations to absolute plane points (mm; not yet relative to rest).

        ``hc`` (3, 3): the frame's rest homography of a moving camera (optional).
        """
        obs = list(observations)
        if not obs:
            return []
        n = len(obs)
        uv = np.full((n, 2), np.nan)
        corners = np.full((n, 4, 2), np.nan)
        cov = np.empty((n, 2, 2))
        for i, o in enumerate(obs):
            if o.valid:
                uv[i] = o.u_px, o.v_px
                if o.corners_px is not None:
                    corners[i] = o.corners_px
            cov[i] = o.cov_px2 if o.cov_px2 is not None else np.nan
        xy, cmm = self.map_arrays(uv, corners, cov, hc)
        fin = np.isfinite(xy).all(axis=1).tolist()
        xs = xy.tolist()
        return [
            PlanePoint(
                o.frame, o.t_s, o.target, xs[i][0], xs[i][1], cmm[i], bool(o.valid) and fin[i]
            )
            for i, o in enumerate(obs)
        ]

    def metadata(self) -> Mapping[str, str]:
        return dict(self.meta)


def rest_positions(
    t_s: np.ndarray,
    xy_mm: np.ndarray,
    valid: np.ndarray,
    rest: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Each target's rest position: its first valid position, or its mean over a window.

    Parameters
    ----------
    t_s : ndarray, (N,)
        Frame times.
    xy_mm : ndarray, (N, T, 2)
        Absolute plane positions of T targets.
    valid : ndarray of bool, (N, T)
    rest : (t0_s, t1_s), optional
        Rest window (inclusive); None: the first valid frame of each target.

    Returns
    -------
    rest_mm : ndarray, (T, 2)
        NaN for a target never valid (in the window).
    n_used : ndarray of int, (T,)
        Frames averaged per target.
    """
    t = np.asarray(t_s, dtype=np.float64)
    xy = np.asarray(xy_mm, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(xy), axis=2)
    T = xy.shape[1]
    out = np.full((T, 2), np.nan)
    n = np.zeros(T, dtype=int)
    for j in range(T):
        if rest is None:
            idx = np.flatnonzero(ok[:, j])[:1]
        else:
            idx = np.flatnonzero(ok[:, j] & (t >= rest[0]) & (t <= rest[1]))
        if len(idx):
            out[j] = xy[idx, j].mean(axis=0)
            n[j] = len(idx)
    return out, n
