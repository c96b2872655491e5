"""Synthetic views of calibration boards with known truth: the renderer of calibration views.

Public API: :func:`render_view` (one view of a board at a pose, with its truth),
:func:`random_poses` (varied poses covering the image), :func:`truth_points`,
:func:`board_texture` (optionally with a chessboard's outer squares cut short, as on many real
boards) and :class:`RenderedView`.

Uses the planar image-formation core :mod:`stvision.synth.optics`: every pixel integrates
``S x S`` rays traced through the *exact* distorted camera onto the board plane, then a Gaussian
optical blur and Gaussian sensor noise (default sigma 2 grey levels) are added.

The board frame (``y`` down, see :mod:`calib.boards`) maps to the optics plane (``Y`` up) by
``X = x, Y = -y``; :func:`render_view` takes the pose of the *board frame* (``X_cam = R x + t``),
the pose convention of ``cv2.calibrateCamera``, so the truth image points are simply
``camera.project_world(object_points, rvec, tvec)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.boards import Board, Checkerboard, Rect, rasterize
from stvision.camera import CameraModel
from stvision.synth.optics import (
    PlaneRays,
    Texture,
    box_reduce,
    plane_homography,
    plane_rays,
    sample_offsets,
    sample_texture,
)

__all__ = [
    "board_texture",
    "truncated_rects",
    "render_view",
    "truth_points",
    "random_poses",
    "RenderedView",
]

_FLIP = np.diag([1.0, -1.0, -1.0])  # board frame (y down, z into board) -> plane (Y up)


@dataclass(frozen=True)
class RenderedView:
    """A rendered view and its truth."""

    image: np.ndarray  # uint8 (H, W)
    rvec: np.ndarray
    tvec: np.ndarray
    ids: np.ndarray  # ids of the board points inside the image
    points_px: np.ndarray  # (N, 2) truth projections (OpenCV pixel convention)


def truncated_rects(board: Checkerboard, outer_fraction: float) -> list[Rect]:
    """A chessboard's print-frame rectangles with its outer squares cut short.

    The squares of the outer ring (between the outer inner corners and the pattern's edge)
    keep only ``outer_fraction`` of a square next to the inner corners; the rest is paper, as
    on OpenCV's sample board and many printed boards (the object points do not change).
    """
    c, r = board.inner_corners
    s = board.square_mm
    m = board.margin
    cut = (1.0 - float(outer_fraction)) * s
    lo_x, lo_y = m + cut, m + cut  # the pattern's edge moves inward by ``cut``
    hi_x, hi_y = m + (c + 1) * s - cut, m + (r + 1) * s - cut
    out: list[Rect] = []
    for x0, y0, x1, y1, v in board.rects():
        x0, x1 = max(x0, lo_x), min(x1, hi_x)
        y0, y1 = max(y0, lo_y), min(y1, hi_y)
        if x1 > x0 and y1 > y0:
            out.append((x0, y0, x1, y1, v))
    return out


def board_texture(
    board: Board, mm_per_texel: float, outer_fraction: float | None = None
) -> Texture:
    """The board's print (margin included) as a :class:`Texture` in board-frame coordinates.

    Texel ``(i, j)`` covers print-frame ``[j, j + 1] * p`` horizontally: its centre is at
    board ``x = (j + 0.5) p - ox``, ``y = (i + 0.5) p - oy``, i.e. plane ``Y = -y``.
    ``outer_fraction`` (chessboards only) cuts the outer squares short, see
    :func:`truncated_rects`.
    """
    w, h = board.size_mm
    rects = board.rects()
    if outer_fraction is not None:
        if not isinstance(board, Checkerboard):
            raise TypeError("outer_fraction applies to chessboards only")
        rects = truncated_rects(board, outer_fraction)
    value = rasterize(rects, w, h, 1.0 / mm_per_texel)
    ox, oy = board.origin_mm
    return Texture(
        value,
        None,
        x0_mm=0.5 * mm_per_texel - ox,
        y0_mm=-(0.5 * mm_per_texel - oy),
        mm_per_texel=mm_per_texel,
    )


def truth_points(
    board: Board, camera: CameraModel, rvec: np.ndarray, tvec: np.ndarray, margin_px: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Ids and exact projections of the board points that fall inside the image."""
    ids, pts = board.object_points()
    R = _rot(rvec)
    z = (pts @ R.T + np.asarray(tvec).reshape(1, 3))[:, 2]
    uv = camera.project_world(pts, rvec, tvec)
    ok = (
        (z > 0)
        & (uv[:, 0] >= margin_px)
        & (uv[:, 1] >= margin_px)
        & (uv[:, 0] <= camera.width - 1 - margin_px)
        & (uv[:, 1] <= camera.height - 1 - margin_px)
    )
    return ids[ok], uv[ok]


def _rot(rvec: np.ndarray) -> np.ndarray:
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return R


def render_view(
    board: Board,
    camera: CameraModel,
    rvec: np.ndarray,
    tvec: np.ndarray,
    S: int = 4,
    blur_px: float = 0.7,
    noise_sigma: float = 2.0,
    background: float = 110.0,
    rng: np.random.Generator | None = None,
    texture: Texture | None = None,
    roi: tuple[int, int, int, int] | None | str = "auto",
) -> RenderedView:
    """Render a board seen by ``camera`` at pose ``(rvec, tvec)`` (board frame to camera, mm).

    Parameters
    ----------
    board, camera : Board, CameraModel
    rvec, tvec : ndarray
        Pose of the board frame: ``X_cam = R(rvec) @ x_board + tvec``.
    S : int
        Sub-pixel samples per axis (pixel-area integration).
    blur_px : float
        Gaussian optical blur sigma in pixels (0: none).
    noise_sigma : float
        Gaussian noise sigma in grey levels.
    background : float
        Grey level around the board.
    rng : numpy Generator, optional
    texture : Texture, optional
        A :func:`board_texture`; default: one whose texels are about one sub-pixel sample wide
        at the board's nearest point (cached), see :func:`_auto_pitch`.
    roi : "auto", None or (x, y, w, h)
        Pixels to trace; "auto" traces only the board's bounding box (plus a border), the
        rest is background.

    Returns
    -------
    RenderedView
    """
    import cv2

    rng = np.random.default_rng() if rng is None else rng
    if texture is None:
        texture = _cached_texture(board, _auto_pitch(board, camera, rvec, tvec, S))
    R = _rot(rvec)
    R_plane = R @ _FLIP
    rvec_plane = cv2.Rodrigues(R_plane)[0]
    W, H = camera.width, camera.height
    if roi == "auto":
        roi = _board_roi(board, camera, rvec, tvec, pad=int(3 + 4 * blur_px))
    img = np.full((H, W), background, dtype=np.float32)
    if roi is not None and roi[2] > 0 and roi[3] > 0:
        x, y, w, h = roi
        rays = _rays(camera, rvec_plane, tvec, S, (x, y, w, h))
        value, alpha = sample_texture(texture, rays.X_mm, rays.Y_mm, background=background)
        mix = value * alpha + background * (1.0 - alpha)
        img[y : y + h, x : x + w] = box_reduce(mix, S)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px, borderType=cv2.BORDER_REPLICATE)
    if noise_sigma > 0:
        img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    ids, uv = truth_points(board, camera, rvec, tvec)
    return RenderedView(
        out, np.asarray(rvec, float).ravel(), np.asarray(tvec, float).ravel(), ids, uv
    )


#: Largest sample grid (samples) whose undistortion is cached per camera (~64 MB).
_GRID_CACHE_MAX = 4_200_000
_GRIDS: dict[tuple[bytes, int], np.ndarray] = {}


def _grid(camera: CameraModel, S: int) -> np.ndarray | None:
    """Undistorted normalised coordinates of every sample of the image, ``(H*S, W*S, 2)``
    (cached: calibration views of one camera share them), or None when too large."""
    n = camera.width * camera.height * S * S
    if n > _GRID_CACHE_MAX:
        return None
    key = (
        camera.K.tobytes()
        + camera.dist.tobytes()
        + camera.model.encode()
        + np.array([camera.width, camera.height]).tobytes(),
        S,
    )
    g = _GRIDS.get(key)
    if g is None:
        off = sample_offsets(S)
        us = (np.arange(camera.width)[:, None] + off[None, :]).ravel()
        vs = (np.arange(camera.height)[:, None] + off[None, :]).ravel()
        uu, vv = np.meshgrid(us, vs)
        xy = camera.undistort(np.stack([uu.ravel(), vv.ravel()], axis=1))
        g = xy.reshape(vs.size, us.size, 2)
        _GRIDS.clear()  # one camera at a time
        _GRIDS[key] = g
    return g


def _rays(
    camera: CameraModel, rvec: np.ndarray, tvec: np.ndarray, S: int, roi: tuple[int, int, int, int]
) -> PlaneRays:
    """:func:`stvision.synth.optics.plane_rays` on the cached undistorted grid (the same
    sample positions, undistorted once per camera instead of once per view)."""
    g = _grid(camera, S)
    if g is None:
        return plane_rays(camera, rvec, tvec, S=S, roi=roi)
    x, y, w, h = roi
    xy = g[y * S : (y + h) * S, x * S : (x + w) * S].reshape(-1, 2)
    Hinv = np.linalg.inv(plane_homography(rvec, tvec))
    q = Hinv[:, :2] @ xy.T + Hinv[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = q[0] / q[2]
        Y = q[1] / q[2]
    bad = ~(q[2] > 0)
    X[bad] = np.nan
    Y[bad] = np.nan
    return PlaneRays(X.reshape(h * S, w * S), Y.reshape(h * S, w * S), S)


def _auto_pitch(
    board: Board, camera: CameraModel, rvec: np.ndarray, tvec: np.ndarray, S: int
) -> float:
    """Texel pitch = the footprint of one sub-pixel sample at the board's nearest point.

    A texture much finer than the samples is point-sampled: edge positions would be quantised
    to the sample spacing (1/S px). With texels about one sample wide, bilinear interpolation
    ramps each edge over ~one sample, so the rendered edge moves continuously.
    """
    ids, pts = board.object_points()
    z = (pts @ _rot(rvec).T + np.asarray(tvec).reshape(1, 3))[:, 2]
    z_near = float(np.min(z[z > 0])) if np.any(z > 0) else float(np.ravel(tvec)[2])
    pitch = z_near / camera.fx / S
    # round to 2 significant digits so nearby views share a cached texture
    pitch = float(f"{pitch:.2g}")
    w, h = board.size_mm
    return max(pitch, max(w, h) / 8000.0)


_TEXTURES: dict[tuple[Board, float], Texture] = {}


def _cached_texture(board: Board, pitch: float) -> Texture:
    key = (board, pitch)
    if key not in _TEXTURES:
        if len(_TEXTURES) > 16:
            _TEXTURES.clear()
        _TEXTURES[key] = board_texture(board, pitch)
    return _TEXTURES[key]


def _board_roi(
    board: Board, camera: CameraModel, rvec: np.ndarray, tvec: np.ndarray, pad: int
) -> tuple[int, int, int, int] | None:
    ox, oy = board.origin_mm
    w, h = board.size_mm
    # dense outline of the print (projection of straight lines is curved under distortion)
    t = np.linspace(0.0, 1.0, 64)
    xs = np.concatenate([t * w, np.full_like(t, w), (1 - t) * w, np.zeros_like(t)]) - ox
    ys = np.concatenate([np.zeros_like(t), t * h, np.full_like(t, h), (1 - t) * h]) - oy
    pts = np.stack([xs, ys, np.zeros_like(xs)], axis=1)
    R = _rot(rvec)
    z = (pts @ R.T + np.asarray(tvec).reshape(1, 3))[:, 2]
    if np.any(z <= 0):
        return (0, 0, camera.width, camera.height)
    uv = camera.project_world(pts, rvec, tvec)
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - pad, 0, camera.width))
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + pad + 1, 0, camera.width))
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - pad, 0, camera.height))
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + pad + 1, 0, camera.height))
    if x1 <= x0 or y1 <= y0:
        return None
    return (x0, y0, x1 - x0, y1 - y0)


def random_poses(
    board: Board,
    camera: CameraModel,
    n: int,
    rng: np.random.Generator,
    fill: tuple[float, float] = (0.35, 0.7),
    max_tilt_deg: float = 40.0,
    full_view: bool = True,
    margin_px: float = 8.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Varied board poses covering the image (centres spread over a grid of image cells).

    Parameters
    ----------
    board, camera : Board, CameraModel
    n : int
        Number of poses.
    rng : numpy Generator
    fill : (min, max)
        Board width as a fraction of the image width.
    max_tilt_deg : float
        Largest tilt of the board about the image's x and y axes.
    full_view : bool
        Require every board point inside the image (else partial views are allowed).
    margin_px : float
        Distance of points from the image border when ``full_view``.

    Returns
    -------
    list of (rvec, tvec)
    """
    import cv2

    ids_all, pts = board.object_points()
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    span = float(np.ptp(pts[:, 0]))
    W, H = camera.width, camera.height
    gx = int(np.ceil(np.sqrt(n * W / H)))
    gy = int(np.ceil(n / gx))
    cells = [((i + 0.5) / gx, (j + 0.5) / gy) for j in range(gy) for i in range(gx)]
    rng.shuffle(cells)
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    k = 0
    tries = 0
    attempt = 0  # failed attempts on the current cell: pull its target toward the centre
    while len(poses) < n and tries < 200 * n:
        tries += 1
        attempt += 1
        pull = 0.7 * min(1.0, attempt / 40.0)
        fx_, fy_ = cells[k % len(cells)]
        f = rng.uniform(*fill)
        z = camera.fx * span / (f * W)
        ax, ay = np.deg2rad(rng.uniform(-max_tilt_deg, max_tilt_deg, 2))
        az = np.deg2rad(rng.uniform(-20, 20))
        R = (
            cv2.Rodrigues(np.array([ax, 0.0, 0.0]))[0]
            @ cv2.Rodrigues(np.array([0.0, ay, 0.0]))[0]
            @ cv2.Rodrigues(np.array([0.0, 0.0, az]))[0]
        )
        # aim the board centre at a point of the cell (jittered)
        u = ((1 - pull) * (fx_ + rng.uniform(-0.3, 0.3) / gx) + pull * 0.5) * W
        v = ((1 - pull) * (fy_ + rng.uniform(-0.3, 0.3) / gy) + pull * 0.5) * H
        ray = camera.undistort(np.array([[u, v]]))[0]
        c_cam = np.array([ray[0] * z, ray[1] * z, z])
        tvec = c_cam - R @ centre
        rvec = cv2.Rodrigues(R)[0].ravel()
        ids, _ = truth_points(board, camera, rvec, tvec, margin_px=margin_px)
        if full_view and ids.size < ids_all.size:
            continue
        if not full_view and ids.size < max(board.min_corners, ids_all.size // 3):
            continue
        poses.append((rvec, tvec))
        k += 1
        attempt = 0
    if len(poses) < n:
        raise RuntimeError(f"could only place {len(poses)} of {n} board poses")
    return poses
