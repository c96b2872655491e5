"""Image formation for planar scenes: exact lens distortion and pixel-area integration.

The renderer traces, for every pixel, ``S x S`` rays through the *distorted* camera model
(each sample point is undistorted exactly, so distortion is not approximated by warping)
and intersects them with a plane. Textures that lie in the plane are sampled at those
intersections with bilinear interpolation and the samples are box-averaged back to pixels:
each pixel integrates its area, so a sub-pixel shift of a target changes the image
continuously (no staircase from point sampling).

Conventions
-----------
- Pixels: OpenCV, pixel centres at integer coordinates. Pixel ``(u, v)`` covers
  ``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]``; its samples sit at
  ``u - 0.5 + (i + 0.5) / S``, ``i = 0 .. S-1``.
- Plane coordinates ``(X, Y)`` in mm; the plane's pose is given world-to-camera,
  ``X_cam = R(rvec) @ [X, Y, 0] + tvec`` (tvec in mm).
- A :class:`Texture` is an image lying in the plane: texel ``(i, j)`` (row, column) has its
  centre at ``X = x0_mm + j * mm_per_texel``, ``Y = y0_mm - i * mm_per_texel`` (rows run
  toward -Y so that an upright image appears upright when the camera's image-up is +Y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stvision.camera import CameraModel

__all__ = [
    "Texture",
    "PlaneRays",
    "plane_rays",
    "normalised_grid",
    "plane_points",
    "sample_texture",
    "box_reduce",
]


@dataclass(frozen=True)
class Texture:
    """A greyscale image with optional alpha, placed in the plane.

    Attributes
    ----------
    value : ndarray
        ``(h, w)`` float32 grey levels (0..255).
    alpha : ndarray or None
        ``(h, w)`` float32 coverage in [0, 1]; None means fully opaque.
    x0_mm, y0_mm : float
        Plane coordinates of the centre of texel (0, 0) (top-left).
    mm_per_texel : float
        Texel pitch in mm.
    """

    value: np.ndarray
    alpha: np.ndarray | None
    x0_mm: float
    y0_mm: float
    mm_per_texel: float

    @property
    def extent_mm(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the texel-centre grid in mm."""
        h, w = self.value.shape
        p = self.mm_per_texel
        return (self.x0_mm, self.x0_mm + (w - 1) * p, self.y0_mm - (h - 1) * p, self.y0_mm)


@dataclass(frozen=True)
class PlaneRays:
    """Plane intersections of every sub-pixel sample ray.

    Attributes
    ----------
    X_mm, Y_mm : ndarray
        ``(H * S, W * S)`` float64 plane coordinates of the sample rays (NaN where a ray
        misses the plane, i.e. points away from it).
    S : int
        Samples per pixel along each axis.
    """

    X_mm: np.ndarray
    Y_mm: np.ndarray
    S: int

    @property
    def shape_px(self) -> tuple[int, int]:
        """Image shape ``(H, W)`` in pixels."""
        return (self.X_mm.shape[0] // self.S, self.X_mm.shape[1] // self.S)


def sample_offsets(S: int) -> np.ndarray:
    """Offsets (px) of the ``S`` sample positions inside a pixel, relative to its centre."""
    return (np.arange(S) + 0.5) / S - 0.5


def plane_homography(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """Homography from plane ``(X, Y, 1)`` (mm) to normalised image coordinates ``(x, y, 1)``."""
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, dtype=np.float64).ravel()])


def normalised_grid(
    camera: CameraModel, S: int = 4, roi: tuple[int, int, int, int] | None = None
) -> np.ndarray:
    """Undistorted normalised coordinates of ``S x S`` samples per pixel.

    Returns a ``(h * S, w * S, 2)`` float64 array (``x``, ``y``; see :func:`plane_rays` for
    ``roi``). The exact undistortion is the costly part of ray tracing; a camera that moves
    keeps these and re-intersects them with the plane per pose (:func:`plane_points`).
    """
    x, y, w, h = roi if roi is not None else (0, 0, camera.width, camera.height)
    off = sample_offsets(S)
    us = (np.arange(x, x + w)[:, None] + off[None, :]).ravel()
    vs = (np.arange(y, y + h)[:, None] + off[None, :]).ravel()
    uu, vv = np.meshgrid(us, vs)
    xy = camera.undistort(np.stack([uu.ravel(), vv.ravel()], axis=1))
    return np.ascontiguousarray(xy.reshape(h * S, w * S, 2))


def plane_points(
    xy: np.ndarray, rvec: np.ndarray, tvec: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Plane coordinates (mm) where rays of normalised coordinates ``xy`` meet the plane.

    ``xy`` is ``(h, w, 2)`` (:func:`normalised_grid`); returns ``X, Y``, each ``(h, w)``,
    NaN everywhere when a ray on the grid's border points away from the plane (the
    denominator of the projective map is linear, so its sign on the grid is decided on the
    border).
    """
    import cv2

    Hinv = np.linalg.inv(plane_homography(rvec, tvec))
    h, w = xy.shape[:2]
    edge = np.concatenate([xy[0], xy[-1], xy[:, 0], xy[:, -1]])
    if not np.all(edge @ Hinv[2, :2] + Hinv[2, 2] > 0):
        nan = np.full((h, w), np.nan)
        return nan, nan.copy()
    p = cv2.perspectiveTransform(xy.reshape(1, -1, 2), Hinv).reshape(h, w, 2)
    return p[..., 0], p[..., 1]


def plane_rays(
    camera: CameraModel,
    rvec: np.ndarray,
    tvec: np.ndarray,
    S: int = 4,
    roi: tuple[int, int, int, int] | None = None,
) -> PlaneRays:
    """Intersect ``S x S`` rays per pixel with the plane ``Z = 0`` of a pose.

    Parameters
    ----------
    camera : CameraModel
        The camera (its distortion is applied exactly: each sample is undistorted).
    rvec, tvec : ndarray
        World(plane)-to-camera pose; ``tvec`` in mm.
    S : int
        Samples per pixel along each axis (``S * S`` per pixel).
    roi : (x, y, w, h), optional
        Only these pixels (columns ``x .. x+w-1``, rows ``y .. y+h-1``).

    Returns
    -------
    PlaneRays
    """
    x, y, w, h = roi if roi is not None else (0, 0, camera.width, camera.height)
    off = sample_offsets(S)
    us = (np.arange(x, x + w)[:, None] + off[None, :]).ravel()
    vs = (np.arange(y, y + h)[:, None] + off[None, :]).ravel()
    uu, vv = np.meshgrid(us, vs)
    xy = camera.undistort(np.stack([uu.ravel(), vv.ravel()], axis=1))
    Hinv = np.linalg.inv(plane_homography(rvec, tvec))
    q = Hinv @ np.vstack([xy.T, np.ones(xy.shape[0])])
    # rays hit the plane in front of the camera where the plane-to-ray scale is positive
    with np.errstate(divide="ignore", invalid="ignore"):
        X = q[0] / q[2]
        Y = q[1] / q[2]
    lam_ok = q[2] > 0
    X[~lam_ok] = np.nan
    Y[~lam_ok] = np.nan
    return PlaneRays(X.reshape(h * S, w * S), Y.reshape(h * S, w * S), S)


def sample_texture(
    tex: Texture,
    X_mm: np.ndarray,
    Y_mm: np.ndarray,
    dx_mm: float = 0.0,
    dy_mm: float = 0.0,
    background: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample a texture (bilinear) at plane points, the texture translated by ``(dx, dy)``.

    Parameters
    ----------
    tex : Texture
    X_mm, Y_mm : ndarray
        Plane coordinates of the samples (2-D arrays of the same shape).
    dx_mm, dy_mm : float
        Translation of the texture in the plane.
    background : float
        Value returned outside the texture (alpha 0 there).

    Returns
    -------
    value, alpha : ndarray
        float32 arrays shaped like ``X_mm``.
    """
    import cv2

    p = tex.mm_per_texel
    map_x = ((X_mm - dx_mm - tex.x0_mm) / p).astype(np.float32)
    map_y = ((tex.y0_mm - (Y_mm - dy_mm)) / p).astype(np.float32)
    np.nan_to_num(map_x, copy=False, nan=-1e6)
    np.nan_to_num(map_y, copy=False, nan=-1e6)
    value = cv2.remap(
        tex.value,
        map_x,
        map_y,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=background,
    )
    if tex.alpha is None:
        a_src = np.ones_like(tex.value)
    else:
        a_src = tex.alpha
    alpha = cv2.remap(
        a_src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
    )
    return value, alpha


def box_reduce(samples: np.ndarray, S: int) -> np.ndarray:
    """Average ``S x S`` blocks: sub-pixel samples to pixel values (pixel-area integration)."""
    if S == 1:
        return samples
    h, w = samples.shape[0] // S, samples.shape[1] // S
    return samples[: h * S, : w * S].reshape(h, S, w, S).mean(axis=(1, 3), dtype=np.float32)
