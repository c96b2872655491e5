"""A small tag scene with known truth, for testing and benchmarking trackers.

A planar scene (tags and dark dots on a plane facing the camera, exact lens distortion and
pixel-area integration from :mod:`stvision.synth.optics`) whose targets translate in the
plane by known amounts. Rays are traced once per target window, so each frame costs only a
texture resampling per target. Degradations: Gaussian optical blur, motion blur (sub-frame
averaging), additive noise, lighting gain, an occluder; lossy compression is left to callers
(encode the frames).

Public API: :class:`TagScene` (``TagScene.with_tags(...)``, ``render``, ``truth_px``),
:class:`SceneTarget`, :func:`tag_texture`, :func:`dot_texture`, :func:`default_camera` and
:func:`roi_for` (the image window a target needs over its travel). For whole shake-table
videos see :mod:`stvision.synth.scene`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stvision.camera import CameraModel
from stvision.synth.optics import Texture, box_reduce, plane_rays, sample_texture
from stvision.tags import family as tag_family

__all__ = ["SceneTarget", "TagScene", "tag_texture", "dot_texture", "default_camera", "roi_for"]


def default_camera(width: int = 1280, height: int = 720, k1: float = -0.12) -> CameraModel:
    """A 720p camera with moderate barrel distortion."""
    f = 0.9 * width
    K = np.array([[f, 0, (width - 1) / 2 + 3.2], [0, f, (height - 1) / 2 - 2.1], [0, 0, 1]])
    return CameraModel(width, height, K, np.array([k1, 0.03, 0.0005, -0.0003, 0.0]))


def tag_texture(
    tag_id: int,
    size_mm: float,
    center_mm: tuple[float, float],
    *,
    texels_per_cell: int = 12,
    margin_cells: float = 1.5,
    black: float = 25.0,
    white: float = 225.0,
    family: str = "tag36h11",
) -> Texture:
    """A tag (border square of edge ``size_mm``) with a white margin around its pattern.

    The pattern is :func:`stvision.tags.tag_cells` of ``family``, ``texels_per_cell`` texels
    per cell; the margin is ``margin_cells`` cells wide.
    """
    fam = tag_family(family)
    n = fam.pattern_cells * texels_per_cell
    m = np.kron(fam.cells(tag_id), np.full((texels_per_cell, texels_per_cell), 255, np.uint8))
    pad = int(round(margin_cells * texels_per_cell))
    img = np.full((n + 2 * pad, n + 2 * pad), 255, np.uint8)
    img[pad : pad + n, pad : pad + n] = m
    val = (black + (white - black) * (img.astype(np.float32) / 255.0)).astype(np.float32)
    p = size_mm / (fam.border_cells * texels_per_cell)
    N = img.shape[0]
    return Texture(val, None, center_mm[0] - (N - 1) / 2 * p, center_mm[1] + (N - 1) / 2 * p, p)


def dot_texture(
    diameter_mm: float,
    square_mm: float,
    center_mm: tuple[float, float],
    *,
    texel_mm: float = 0.05,
    dark: float = 15.0,
    white: float = 160.0,
) -> Texture:
    """A dark disc on a white square (the recorded video's targets)."""
    N = int(np.ceil(square_mm / texel_mm)) | 1
    c = (N - 1) / 2
    yy, xx = np.mgrid[0:N, 0:N]
    r = np.hypot(xx - c, yy - c) * texel_mm
    # anti-aliased disc edge
    cover = np.clip(diameter_mm / 2 - r + 0.5 * texel_mm, 0, texel_mm) / texel_mm
    val = (white - (white - dark) * cover).astype(np.float32)
    return Texture(val, None, center_mm[0] - c * texel_mm, center_mm[1] + c * texel_mm, texel_mm)


@dataclass
class SceneTarget:
    """A target of the scene: a texture and its image window (x, y, w, h)."""

    name: str
    texture: Texture
    center_mm: tuple[float, float]
    roi: tuple[int, int, int, int]
    rays: object = None


@dataclass
class TagScene:
    """A planar scene of translating targets seen by a distorting camera.

    Parameters
    ----------
    camera : CameraModel
    rvec, tvec : ndarray
        Plane-to-camera pose (mm).
    targets : list of SceneTarget
    S : int
        Sub-samples per pixel axis.
    background : ndarray, optional
        ``(H, W)`` float32 background image (default: smooth random texture).
    """

    camera: CameraModel
    rvec: np.ndarray
    tvec: np.ndarray
    targets: list[SceneTarget]
    S: int = 4
    background: np.ndarray | None = None
    seed: int = 0
    _bg: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        import cv2

        rng = np.random.default_rng(self.seed)
        H, W = self.camera.height, self.camera.width
        if self.background is None:
            small = rng.uniform(60, 200, size=(H // 16 + 1, W // 16 + 1)).astype(np.float32)
            bg = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
            fine = rng.normal(0, 12, size=(H, W)).astype(np.float32)
            bg += cv2.GaussianBlur(fine, (0, 0), 1.5)
            self._bg = bg
        else:
            self._bg = self.background.astype(np.float32)
        for t in self.targets:
            t.rays = plane_rays(self.camera, self.rvec, self.tvec, self.S, t.roi)

    @classmethod
    def with_tags(
        cls,
        camera: CameraModel,
        tags: list[tuple[str, int, tuple[float, float]]],
        size_mm: float,
        distance_mm: float,
        *,
        travel_mm: float = 20.0,
        rvec: tuple[float, float, float] = (0.05, -0.08, 0.02),
        S: int = 4,
        seed: int = 0,
        family: str = "tag36h11",
    ) -> TagScene:
        """Tags ``(name, id, (X, Y) mm)`` of ``family`` on a plane at ``distance_mm``.

        The plane is slightly tilted (``rvec``); ``+Y`` of the plane appears toward
        image-up, ``+X`` toward image-right. ``size_mm`` is the edge of each tag's border
        square; each target's window covers ``travel_mm`` of motion.
        """
        import cv2

        # camera looks at the plane with image-up = +Y (flip about x), then a small tilt
        R_small, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
        flip = np.diag([1.0, -1.0, -1.0])
        rv = cv2.Rodrigues(R_small @ flip)[0].ravel()
        tv = np.array([0.0, 0.0, distance_mm])
        fam = tag_family(family)
        extent_mm = size_mm + 2 * fam.offset_cells * size_mm / fam.border_cells  # the pattern
        targets = []
        for name, tid, c in tags:
            tex = tag_texture(tid, size_mm, c, family=family)
            targets.append(
                SceneTarget(name, tex, c, roi_for(camera, rv, tv, c, extent_mm, travel_mm))
            )
        return cls(camera, rv, tv, targets, S, seed=seed)

    def truth_px(self, name: str, d_mm: tuple[float, float]) -> np.ndarray:
        """Image of target ``name``'s centre when displaced by ``d_mm`` in the plane."""
        t = next(t for t in self.targets if t.name == name)
        P = np.array([[t.center_mm[0] + d_mm[0], t.center_mm[1] + d_mm[1], 0.0]])
        return self.camera.project_world(P, self.rvec, self.tvec)[0]

    def render(
        self,
        disp_mm: dict[str, tuple[float, float]] | None = None,
        *,
        noise: float = 1.5,
        blur_px: float = 0.0,
        gain: float = 1.0,
        motion_mm: dict[str, tuple[float, float]] | None = None,
        occlude: dict[str, float] | None = None,
        rng: np.random.Generator | None = None,
        rot_deg: dict[str, float] | None = None,
    ) -> np.ndarray:
        """Render one ``uint8`` grey frame.

        Parameters
        ----------
        disp_mm : dict
            Per target displacement (mid-exposure) in the plane.
        noise : float
            Additive Gaussian noise sigma (grey levels).
        blur_px : float
            Gaussian optical blur sigma (px).
        gain : float
            Lighting gain (multiplies the whole image).
        motion_mm : dict
            Per target displacement during the exposure (motion blur, linear, centred).
        occlude : dict
            Per target fraction (0..1) of its window's width covered by a flat grey occluder
            from the left.
        rot_deg : dict
            Per target in-plane rotation (degrees, counter-clockwise in the plane) about its
            displaced centre (the window must still hold the rotated target).
        """
        import cv2

        rng = rng or np.random.default_rng()
        img = self._bg.copy()
        disp_mm = disp_mm or {}
        motion_mm = motion_mm or {}
        for t in self.targets:
            dx, dy = disp_mm.get(t.name, (0.0, 0.0))
            mx, my = motion_mm.get(t.name, (0.0, 0.0))
            x, y, w, h = t.roi
            nsub = 1 if (mx == 0 and my == 0) else 7
            acc = None
            for k in range(nsub):
                f = 0.0 if nsub == 1 else (k / (nsub - 1) - 0.5)
                X, Y = _rotated(
                    t,
                    t.rays.X_mm,
                    t.rays.Y_mm,
                    (rot_deg or {}).get(t.name, 0.0),
                    dx + f * mx,
                    dy + f * my,
                )
                v, a = sample_texture(t.texture, X, Y, dx + f * mx, dy + f * my)
                a_px = box_reduce(a, self.S)
                v_px = box_reduce(v * a, self.S)
                comp = v_px + (1 - a_px) * img[y : y + h, x : x + w]
                acc = comp if acc is None else acc + comp
            img[y : y + h, x : x + w] = acc / nsub
        if blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_px)
        for name, frac in (occlude or {}).items():
            t = next(t for t in self.targets if t.name == name)
            x, y, w, h = t.roi
            img[y : y + h, x : x + int(round(frac * w))] = 128.0
        img = img * gain
        if noise > 0:
            img = img + rng.normal(0, noise, size=img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _rotated(
    t: SceneTarget, X: np.ndarray, Y: np.ndarray, deg: float, dx: float, dy: float
) -> tuple[np.ndarray, np.ndarray]:
    """Plane sample points mapped so that the texture appears rotated by ``deg`` about the
    target's displaced centre (the inverse rotation applied to the samples)."""
    if deg == 0.0:
        return X, Y
    a = np.deg2rad(deg)
    cx, cy = t.center_mm[0] + dx, t.center_mm[1] + dy
    ca, sa = np.cos(a), np.sin(a)
    u, v = X - cx, Y - cy
    return cx + ca * u + sa * v, cy - sa * u + ca * v


def roi_for(
    camera: CameraModel,
    rvec: np.ndarray,
    tvec: np.ndarray,
    c: tuple[float, float],
    size_mm: float,
    travel_mm: float,
) -> tuple[int, int, int, int]:
    """Image window ``(x, y, w, h)`` of a target of ``size_mm`` centred at plane ``c`` (mm).

    The window covers 1.5 times the target and ``travel_mm`` of motion in every direction,
    plus a few pixels, clipped to the image.
    """
    half = 0.5 * size_mm * 1.5 + travel_mm
    P = np.array([[c[0] + sx * half, c[1] + sy * half, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    uv = camera.project_world(P, rvec, tvec)
    x0 = int(max(0, np.floor(uv[:, 0].min()) - 2))
    y0 = int(max(0, np.floor(uv[:, 1].min()) - 2))
    x1 = int(min(camera.width, np.ceil(uv[:, 0].max()) + 3))
    y1 = int(min(camera.height, np.ceil(uv[:, 1].max()) + 3))
    return (x0, y0, x1 - x0, y1 - y0)
