"""The fixed points of the references: rest image positions, 3-D positions, Jacobians.

A reference (``role: reference`` in the targets file: a tag, template or dot on fixed
structure) gives one fixed point, its centre, or four when it is a tag whose corners the
tracker measures independently in each frame (an affine or homography warp, or detection);
a tag tracked by a translation warp reports its template's corners shifted rigidly, which
carry no more than the centre does (detected here: :func:`corners_are_rigid`).

Each fixed point has a rest position ``x0`` (undistorted normalised image coordinates,
averaged over the rest frames) and a 3-D position ``X0`` in the rest camera's frame: where
its ray meets the reference plane (reference mode), corrected by the tag's apparent size when
a reference tag is visibly off the plane; in scale mode (no plane pose) a virtual
fronto-parallel plane at depth 1.

Camera motion (:data:`PARAMS`): a point at ``X0`` is seen at ``X1 = R(theta) X0 + z_c tau``
in the moved camera, ``theta`` a rotation vector (rad) and ``tau`` a translation in units of
the references' typical depth ``z_c`` (so all six parameters are angles of similar size).
The camera's own motion is the inverse: rotation ``-theta``, centre ``-R^T z_c tau``.

References
----------
.. [1] Chaumette, F. and Hutchinson, S. (2006) "Visual servo control, Part I: basic
   approaches", IEEE Robotics & Automation Magazine 13(4), 82-90 (the interaction matrix
   of an image point, eq. 11, used here as the Jacobian).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from stvision.camera import CameraModel

__all__ = [
    "PARAMS",
    "ImageModel",
    "FixedPoints",
    "rotation_matrices",
    "interaction_matrix",
    "corners_are_rigid",
    "fixed_points",
]

log = logging.getLogger(__name__)

#: The six motion parameters: rotation (rad) and translation / z_c of the scene points.
PARAMS = ("rx", "ry", "rz", "tx", "ty", "tz")

#: Pseudo focal length (px) of the normalisation without a camera file: image motion is then
#: an in-plane similarity in pixels (rotation about x, y is a shift; about z, a rotation).
_F_NO_CAMERA = 1.0e4

#: A tag whose apparent size differs from its size in the plane by more than this share is
#: taken to be off the reference plane (its depth is then scaled by the ratio).
_OFF_PLANE_SHARE = 0.05


@dataclass(frozen=True)
class ImageModel:
    """Pixels to undistorted normalised coordinates (with the camera model, when given)."""

    camera: CameraModel | None

    @property
    def f_px(self) -> float:
        """Pixels per normalised unit (mean focal length)."""
        if self.camera is None:
            return _F_NO_CAMERA
        return 0.5 * (float(self.camera.fx) + float(self.camera.fy))

    def normalise(self, uv_px: np.ndarray) -> np.ndarray:
        """``(M, 2)`` distorted pixels to normalised coordinates (NaN rows stay NaN)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        if self.camera is None:
            return uv / _F_NO_CAMERA
        out = np.full(uv.shape, np.nan)
        ok = np.isfinite(uv).all(axis=1)
        if ok.any():
            out[ok] = self.camera.undistort(uv[ok])
        return out


def rotation_matrices(theta: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotation matrices of ``(N, 3)`` rotation vectors (Rodrigues' formula)."""
    th = np.asarray(theta, dtype=np.float64).reshape(-1, 3)
    a2 = np.sum(th * th, axis=1)
    a = np.sqrt(a2)
    small = a < 1e-6
    # sin(a)/a and (1 - cos a)/a^2 with their series near 0
    s = np.where(small, 1.0 - a2 / 6.0, np.sin(a) / np.where(small, 1.0, a))
    c = np.where(small, 0.5 - a2 / 24.0, (1.0 - np.cos(a)) / np.where(small, 1.0, a2))
    K = np.zeros((len(th), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -th[:, 2], th[:, 1]
    K[:, 1, 0], K[:, 1, 2] = th[:, 2], -th[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -th[:, 1], th[:, 0]
    return np.eye(3) + s[:, None, None] * K + c[:, None, None] * (K @ K)


def interaction_matrix(X_cam: np.ndarray, z_c: float) -> np.ndarray:
    """``(M, 2, 6)`` d(x, y)/d(theta, tau) of points ``(M, 3)`` in the camera frame.

    ``(x, y) = (X/Z, Y/Z)``; the translation is in units of ``z_c`` ([1]_).
    """
    X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
    x, y, Z = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2], X[:, 2]
    k = z_c / Z
    J = np.zeros((len(X), 2, 6))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = -x * y, 1.0 + x * x, -y
    J[:, 0, 3], J[:, 0, 5] = k, -x * k
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = -(1.0 + y * y), x * y, x
    J[:, 1, 4], J[:, 1, 5] = k, -y * k
    return J


@dataclass(frozen=True)
class FixedPoints:
    """The fixed points of the references (see module docstring).

    Attributes
    ----------
    names : tuple of str
        The references used, in order.
    point_ref : ndarray of int, (P,)
        Reference of each point (index into ``names``).
    point_corner : ndarray of int, (P,)
        The tag corner (0..3) a point is, or -1 for a centre.
    xy0 : ndarray, (P, 2)
        Rest positions, normalised coordinates.
    X0 : ndarray, (P, 3)
        Rest 3-D positions in the rest camera's frame (mm in reference mode).
    z_c : float
        Typical depth of the points (the unit of the translation parameters).
    image : ImageModel
    plane : bool
        True in reference mode (depths from the plane pose, translations in mm).
    """

    names: tuple[str, ...]
    point_ref: np.ndarray
    point_corner: np.ndarray
    xy0: np.ndarray
    X0: np.ndarray
    z_c: float
    image: ImageModel
    plane: bool = True
    _J: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def n_points(self) -> int:
        return len(self.point_ref)

    def jacobian(self) -> np.ndarray:
        """``(P, 2, 6)`` Jacobian of the points' normalised positions at rest."""
        if self._J is None:
            object.__setattr__(self, "_J", interaction_matrix(self.X0, self.z_c))
        return self._J  # type: ignore[return-value]

    def on_plane(self, xy0: np.ndarray) -> np.ndarray:
        """``(T, 3)`` rest 3-D positions of normalised points ``xy0`` on the references' plane.

        The inverse depth of a plane is affine in normalised coordinates: fitted to the
        fixed points (at least three), else their typical depth.
        """
        xy0 = np.asarray(xy0, dtype=np.float64).reshape(-1, 2)
        h = np.column_stack([xy0, np.ones(len(xy0))])
        if not self.plane:
            return h
        if self.n_points >= 3:
            A = np.column_stack([self.xy0, np.ones(self.n_points)])
            coef, *_ = np.linalg.lstsq(A, 1.0 / self.X0[:, 2], rcond=None)
            inv_z = h @ coef
        else:
            inv_z = np.full(len(xy0), 1.0 / self.z_c)
        return h / inv_z[:, None]

    def project(self, p: np.ndarray) -> np.ndarray:
        """``(N, P, 2)`` normalised positions of the points under motions ``p`` (N, 6)."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 6)
        R = rotation_matrices(p[:, :3])
        X1 = np.einsum("nij,pj->npi", R, self.X0) + (self.z_c * p[:, None, 3:])
        return X1[..., :2] / X1[..., 2:3]

    def observe(
        self,
        uv_px: np.ndarray,
        corners_px: np.ndarray | None,
        cov_px2: np.ndarray,
        valid: np.ndarray,
        names: Sequence[str],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Normalised observations ``(N, P, 2)`` and weights ``(N, P)`` of the points.

        Parameters
        ----------
        uv_px : (N, R', 2), corners_px : (N, R', 4, 2) or None, cov_px2 : (N, R', 2, 2),
        valid : (N, R')
            The references' observations, columns named by ``names`` (a superset of
            :attr:`names`).

        Weights are ``1 / sigma^2`` in normalised units, ``sigma^2`` the mean variance of
        the reference's centre (the tracker's relative uncertainty; its scale is learned
        later), 0 where a point is not observed.
        """
        col = {n: j for j, n in enumerate(names)}
        N, P = len(valid), self.n_points
        f = self.image.f_px
        pts = np.full((N, P, 2), np.nan)
        var = np.full((N, P), np.nan)
        for r, name in enumerate(self.names):
            j = col[name]
            sel = np.flatnonzero(self.point_ref == r)
            ok = np.asarray(valid[:, j], bool)
            for q in sel:
                k = int(self.point_corner[q])
                src = uv_px[:, j] if k < 0 or corners_px is None else corners_px[:, j, k]
                pts[:, q] = np.where(ok[:, None], src, np.nan)
            c = np.asarray(cov_px2[:, j], dtype=np.float64)
            v = 0.5 * (c[:, 0, 0] + c[:, 1, 1])
            typ = np.nanmedian(v[ok & np.isfinite(v) & (v > 0)]) if np.any(ok) else np.nan
            typ = typ if np.isfinite(typ) and typ > 0 else 0.01**2
            v = np.where(np.isfinite(v) & (v > 0), v, typ)
            var[:, sel] = v[:, None]
        xy = self.image.normalise(pts.reshape(-1, 2)).reshape(N, P, 2)
        w = np.where(np.isfinite(xy).all(axis=2), f * f / var, 0.0)
        return np.nan_to_num(xy), w


def corners_are_rigid(uv_px: np.ndarray, corners_px: np.ndarray | None, valid: np.ndarray) -> bool:
    """True when a tag's corners move only as a rigid shift of its centre (or are absent).

    A template aligned by a translation warp reports the same corner offsets in every
    frame: they add nothing to the centre, and treating them as four independent
    measurements would claim a rotation measured exactly zero.
    """
    if corners_px is None:
        return True
    ok = np.asarray(valid, bool) & np.isfinite(corners_px).all(axis=(1, 2))
    ok &= np.isfinite(uv_px).all(axis=1)
    if np.count_nonzero(ok) < 3:
        return True
    d = corners_px[ok] - uv_px[ok][:, None, :]
    step = np.abs(np.diff(d, axis=0)).max(axis=(1, 2))
    return bool(np.mean(step > 1e-6) < 0.5)


def _rest_mean(xy: np.ndarray, ok: np.ndarray, rest: np.ndarray, common: np.ndarray) -> np.ndarray:
    """Mean of ``xy`` (N, k, 2) over the common rest frames, else its own rest frames."""
    use = rest & ok & common
    if np.count_nonzero(use) < 3:
        use = rest & ok
    return xy[use].mean(axis=0)


def _rest_points(
    uv: np.ndarray,
    corners: np.ndarray | None,
    valid: np.ndarray,
    rest: np.ndarray,
    common: np.ndarray,
    image: ImageModel,
) -> tuple[np.ndarray, list[int]]:
    """One reference's rest points (normalised) and their corner numbers (-1: centre)."""
    if corners is not None and not corners_are_rigid(uv, corners, valid):
        ok = valid & np.isfinite(corners).all(axis=(1, 2))
        xy = image.normalise(corners.reshape(-1, 2)).reshape(-1, 4, 2)
        return _rest_mean(xy, ok, rest, common), [0, 1, 2, 3]
    xy = image.normalise(uv).reshape(-1, 1, 2)
    return _rest_mean(xy, valid, rest, common), [-1]


def fixed_points(
    names: Sequence[str],
    uv_px: np.ndarray,
    corners_px: np.ndarray | None,
    valid: np.ndarray,
    rest: np.ndarray,
    image: ImageModel,
    *,
    plane_G: np.ndarray | None = None,
    sizes_mm: Sequence[float | None] | None = None,
    problems: list[str] | None = None,
) -> FixedPoints | None:
    """The references' fixed points from their observations over N frames.

    Parameters
    ----------
    names : sequence of str
        The R references.
    uv_px : (N, R, 2), corners_px : (N, R, 4, 2) or None, valid : (N, R)
        Their observations (distorted pixels).
    rest : (N,) bool
        The rest frames (those of the plane pose): the camera's mean pose over them is the
        zero of its motion.
    image : ImageModel
    plane_G : (3, 3), optional
        ``[r1 r2 t]`` of the reference plane (normalised coordinates): reference mode.
    sizes_mm : sequence, optional
        Tag sizes (None for templates and dots), for the off-plane check.
    problems : list of str, optional
        Warnings are appended (a reference not seen at rest, one off the plane).

    Returns
    -------
    FixedPoints or None
        None when no reference is seen in the rest frames.
    """
    rest = np.asarray(rest, bool)
    valid = np.asarray(valid, bool) & np.isfinite(uv_px).all(axis=2)
    notes = problems if problems is not None else []
    seen = [r for r in range(len(names)) if np.any(valid[:, r] & rest)]
    for r in range(len(names)):
        if r not in seen and np.any(valid[:, r]):
            msg = (
                f"reference {names[r]!r} is not seen in the rest frames: not used for the "
                "camera motion"
            )
            notes.append(msg)
            log.warning("%s", msg)
    if not seen:
        return None
    common = np.all(valid[:, seen], axis=1)
    refs, pref, pcorner, xy0 = [], [], [], []
    for r in seen:
        m, corner = _rest_points(
            uv_px[:, r],
            None if corners_px is None else corners_px[:, r],
            valid[:, r],
            rest,
            common,
            image,
        )
        pcorner += corner
        pref += [len(refs)] * len(m)
        xy0.append(m)
        refs.append(names[r])
    x0 = np.concatenate(xy0)
    pref_a = np.asarray(pref, int)
    if plane_G is None:
        X0 = np.column_stack([x0, np.ones(len(x0))])
        return FixedPoints(tuple(refs), pref_a, np.asarray(pcorner, int), x0, X0, 1.0, image, False)
    Gi = np.linalg.inv(plane_G)
    q = np.column_stack([x0, np.ones(len(x0))]) @ Gi.T
    depth = 1.0 / q[:, 2]
    if np.any(~(depth > 0)):
        return None
    X0 = np.column_stack([x0, np.ones(len(x0))]) * depth[:, None]
    if sizes_mm is not None and corners_px is not None:
        X0 = _off_plane(
            refs, names, sizes_mm, corners_px, valid, rest, image, Gi, X0, pref_a, notes
        )
    z_c = float(np.median(X0[:, 2]))
    return FixedPoints(tuple(refs), pref_a, np.asarray(pcorner, int), x0, X0, z_c, image, True)


def _off_plane(
    refs: list[str],
    names: Sequence[str],
    sizes_mm: Sequence[float | None],
    corners_px: np.ndarray,
    valid: np.ndarray,
    rest: np.ndarray,
    image: ImageModel,
    Gi: np.ndarray,
    X0: np.ndarray,
    pref: np.ndarray,
    notes: list[str],
) -> np.ndarray:
    """Scale the depth of reference tags whose apparent size says they are off the plane."""
    X0 = X0.copy()
    for r, name in enumerate(refs):
        j = list(names).index(name)
        size = sizes_mm[j]
        if size is None or not size > 0:
            continue
        ok = valid[:, j] & rest & np.isfinite(corners_px[:, j]).all(axis=(1, 2))
        if not np.any(ok):
            continue
        c = image.normalise(corners_px[ok, j].reshape(-1, 2)).reshape(-1, 4, 2).mean(axis=0)
        q = np.column_stack([c, np.ones(4)]) @ Gi.T
        pl = q[:, :2] / q[:, 2:3]
        edge = float(np.mean(np.linalg.norm(np.roll(pl, -1, axis=0) - pl, axis=1)))
        ratio = edge / float(size)
        if abs(ratio - 1.0) > _OFF_PLANE_SHARE:
            msg = (
                f"reference {name!r} looks {100 * (ratio - 1):+.0f} % larger than a "
                f"{size:g} mm tag in the reference plane: taken to be off the plane, its "
                f"depth scaled by {1 / ratio:.3f}"
            )
            notes.append(msg)
            log.warning("%s", msg)
            X0[pref == r] /= ratio
    return X0
