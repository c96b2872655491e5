"""Textures of the synthetic scene: tags, patches, occluders and the background, in the plane.

Every texture is pre-filtered by the lens point-spread function (a Gaussian of ``psf_px``
pixels, expressed in texels) and stored premultiplied, ``(value * alpha, alpha)``, so that
the renderer (:class:`stvision.synth.scene.Scene`) composites it with one bilinear look-up
(:func:`remap2`) per sample. Texel ``(i, j)`` has its centre at plane ``X = x0 + j p``,
``Y = y0 - i p`` (mm) for the target at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stvision import tags
from stvision.errors import ConfigError, UserError
from stvision.synth.spec import Patch, SceneSpec

__all__ = [
    "PlaneTexture",
    "gauss_blur",
    "make_texture",
    "tag_texture",
    "patch_texture",
    "occluder_texture",
    "background_texture",
    "remap2",
]


@dataclass
class PlaneTexture:
    """A pre-filtered, premultiplied 2-channel texture (value*alpha, alpha) in the plane.

    Texel (i, j) centre at ``X = x0 + j p``, ``Y = y0 - i p`` for the target at rest.
    """

    data: np.ndarray  # (h, w, 2) float32
    x0_mm: float
    y0_mm: float
    pitch_mm: float
    half_mm: tuple[float, float]  # half extent of the opaque footprint (+ blur) about centre

    def maps(self, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texel coordinates (``cv2.remap`` maps) of plane points ``(X, Y)`` mm."""
        mx = ((X - self.x0_mm) / self.pitch_mm).astype(np.float32)
        my = ((self.y0_mm - Y) / self.pitch_mm).astype(np.float32)
        return mx, my


def gauss_blur(img: np.ndarray, sigma_tex: float) -> np.ndarray:
    """Gaussian blur of ``sigma_tex`` texels (zero outside; none below 0.05 texel)."""
    import cv2

    if sigma_tex <= 0.05:
        return img
    k = int(2 * math.ceil(4 * sigma_tex) + 1)
    return cv2.GaussianBlur(
        img, (k, k), sigma_tex, sigmaY=sigma_tex, borderType=cv2.BORDER_CONSTANT
    )


def make_texture(
    value: np.ndarray,
    alpha: np.ndarray,
    center_mm: tuple[float, float],
    pitch_mm: float,
    psf_mm: float,
) -> PlaneTexture:
    """Pad, blur by the PSF and premultiply a texture whose centre sits at ``center_mm``."""
    sig = psf_mm / pitch_mm
    pad = int(math.ceil(4 * sig)) + 2
    v = np.pad(value * alpha, pad).astype(np.float32)
    a = np.pad(alpha, pad).astype(np.float32)
    data = np.dstack([gauss_blur(v, sig), gauss_blur(a, sig)])
    h, w = a.shape
    x0 = center_mm[0] - (w - 1) / 2 * pitch_mm
    y0 = center_mm[1] + (h - 1) / 2 * pitch_mm
    half = ((w / 2) * pitch_mm, (h / 2) * pitch_mm)
    return PlaneTexture(np.ascontiguousarray(data), x0, y0, pitch_mm, half)


def tag_texture(
    spec: SceneSpec, tag_id: int, center_mm: tuple[float, float], mm_per_px: float
) -> PlaneTexture:
    """A tag's plate (:func:`stvision.tags.tag_cells` and ``spec.quiet_cells`` of white).

    Texels are square sub-cells, at least ``spec.texels_per_px`` per pixel footprint
    ``mm_per_px`` across.

    Raises
    ------
    ConfigError
        If the texture would exceed 8192 texels across.
    """
    fam = tags.family(spec.family)
    cell = spec.tag_mm / fam.border_cells
    per_cell = max(1, math.ceil(cell / (mm_per_px / spec.texels_per_px)))
    q = spec.quiet_cells
    if per_cell * (fam.pattern_cells + 2 * q) > 8192:
        raise ConfigError(f"tag {tag_id} would need a texture over 8192 texels wide")
    pitch = cell / per_cell
    cells = np.pad(fam.cells(tag_id).astype(np.float32), q, constant_values=1.0)
    white, black = spec.white, spec.black
    value = black + (white - black) * np.kron(cells, np.ones((per_cell, per_cell), np.float32))
    return make_texture(value, np.ones_like(value), center_mm, pitch, spec.psf_px * mm_per_px)


def patch_texture(
    spec: SceneSpec, patch: Patch, index: int, center_mm: tuple[float, float], mm_per_px: float
) -> PlaneTexture:
    """A patch: a random speckle (``kind="template"``) or a dark disc of half its edge.

    ``index`` is the patch's position in ``spec.patches`` (seeds its speckle).

    Raises
    ------
    UserError
        For an unknown patch kind.
    """
    n = max(8, math.ceil(patch.size_mm / (mm_per_px / spec.texels_per_px)))
    pitch = patch.size_mm / n
    rng = np.random.default_rng([spec.seed, 0xBA7C, index])
    if patch.kind == "dot":
        yy, xx = (np.mgrid[0:n, 0:n] + 0.5 - n / 2) * pitch
        # anti-aliased disc of diameter size/2 (coverage by 4x4 supersampling)
        sub = (np.arange(4) + 0.5) / 4 - 0.5
        cov = np.zeros((n, n), np.float32)
        for a in sub:
            for b in sub:
                r = np.hypot(xx + a * pitch, yy + b * pitch)
                cov += (r <= patch.size_mm / 4).astype(np.float32)
        cov /= 16
        value = spec.white + (spec.black - spec.white) * cov
    elif patch.kind == "template":
        import cv2

        coarse = rng.uniform(0, 1, (12, 12)).astype(np.float32)
        sm = cv2.resize(coarse, (n, n), interpolation=cv2.INTER_CUBIC)
        sm = (sm - sm.min()) / max(float(np.ptp(sm)), 1e-6)
        value = spec.black + (spec.white - spec.black) * sm
    else:
        raise UserError(f"patch {patch.name!r}: kind must be 'template' or 'dot'")
    value = value.astype(np.float32)
    return make_texture(value, np.ones_like(value), center_mm, pitch, spec.psf_px * mm_per_px)


def occluder_texture(
    spec: SceneSpec, name: str, center_mm: tuple[float, float], size_mm: float, mm_per_px: float
) -> PlaneTexture:
    """The dull, smoothly varying square that hides target ``name`` during an occlusion."""
    import cv2

    pitch = mm_per_px / 2
    n = max(8, math.ceil(size_mm / pitch))
    rng = np.random.default_rng([spec.seed, 0x0CC, sum(map(ord, name))])
    coarse = rng.uniform(50, 110, (6, 6)).astype(np.float32)
    value = cv2.resize(coarse, (n, n), interpolation=cv2.INTER_CUBIC)
    return make_texture(value, np.ones_like(value), center_mm, pitch, spec.psf_px * mm_per_px)


def background_texture(
    spec: SceneSpec, X: np.ndarray, Y: np.ndarray, pitch_mm: float
) -> tuple[np.ndarray, float, float, float]:
    """Random multi-scale background covering plane points ``(X, Y)``, one texel ~ one pixel.

    Returns ``(texture, x0_mm, y0_mm, pitch_mm)``: texel ``(i, j)`` at
    ``X = x0 + j p``, ``Y = y0 - i p``.
    """
    import cv2

    pitch = pitch_mm
    xmin, xmax = float(X.min()) - 20 * pitch, float(X.max()) + 20 * pitch
    ymin, ymax = float(Y.min()) - 20 * pitch, float(Y.max()) + 20 * pitch
    w = int(math.ceil((xmax - xmin) / pitch)) + 1
    h = int(math.ceil((ymax - ymin) / pitch)) + 1
    rng = np.random.default_rng([spec.seed, 0xB6])
    tex = np.zeros((h, w), np.float32)
    for scale, weight in ((64, 1.0), (16, 0.6), (5, 0.35)):
        ch, cw = max(2, h // scale + 2), max(2, w // scale + 2)
        coarse = rng.standard_normal((ch, cw)).astype(np.float32)
        tex += weight * cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    tex = gauss_blur(tex, max(0.6, spec.psf_px))  # smooth at the pixel scale: S=1 suffices
    tex = (tex - tex.mean()) / max(float(tex.std()), 1e-6)
    tex = spec.background_mean + spec.background_contrast * tex
    return np.ascontiguousarray(tex.astype(np.float32)), xmin, ymax, pitch


def remap2(data: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear look-up of a 2-channel texture (zero outside)."""
    import cv2

    return cv2.remap(
        data,
        mx,
        my,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0.0, 0.0, 0.0, 0.0),
    )
