"""Sub-pixel location of a dark dot on a light background.

The dot is segmented at half its contrast (connected component nearest the guess), and its
centre is the darkness-weighted centroid ``sum(w x) / sum(w)``, ``w = max(I_bg - I, 0)``,
over the component dilated by a few pixels. Darkness is conserved by any blur, so the
centroid of a dot blurred symmetrically (optics) or by linear motion (mid-exposure) stays
at its centre; the dilated mask follows the blurred shape so the ring of light pixels adds
no bias. The covariance follows from the pixel noise (estimated from the background ring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DotFit", "fit_dot"]


@dataclass(frozen=True)
class DotFit:
    """Result of :func:`fit_dot` (full-image coordinates, OpenCV convention).

    Attributes
    ----------
    center_px : ndarray
        ``(2,)`` centre.
    cov_px2 : ndarray
        ``(2, 2)`` covariance.
    area_px : float
        Equivalent area (darkness integral / contrast), px^2.
    contrast : float
        Background minus dot grey level.
    elongation : float
        Ratio of the principal second moments (>= 1; motion blur elongates).
    background : float
        Background grey level.
    """

    center_px: np.ndarray
    cov_px2: np.ndarray
    area_px: float
    contrast: float
    elongation: float
    background: float


def fit_dot(
    gray: np.ndarray, guess_xy: np.ndarray, half: int, *, dilate_px: int = 3
) -> DotFit | None:
    """Fit a dark dot near ``guess_xy`` in a ``(2 half + 1)`` square window.

    Returns None when no dark component is found, it touches the window's border, or the
    window leaves the image.
    """
    import cv2

    h, w = gray.shape
    gx, gy = int(round(float(guess_xy[0]))), int(round(float(guess_xy[1])))
    x0, y0, x1, y1 = gx - half, gy - half, gx + half + 1, gy + half + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    win = gray[y0:y1, x0:x1].astype(np.float32)
    sm = cv2.blur(win, (3, 3))
    dark = float(sm.min())
    bg = float(np.percentile(win, 80))
    contrast = bg - dark
    if contrast < 15:
        return None
    mask = (sm < 0.5 * (bg + dark)).astype(np.uint8)
    n, lab, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return None
    c = np.array([half, half], dtype=np.float64)
    sx, sy = stats[1:, cv2.CC_STAT_LEFT], stats[1:, cv2.CC_STAT_TOP]
    sw_, sh_ = stats[1:, cv2.CC_STAT_WIDTH], stats[1:, cv2.CC_STAT_HEIGHT]
    inner = (sx > 0) & (sy > 0) & (sx + sw_ < win.shape[1]) & (sy + sh_ < win.shape[0])
    inner &= stats[1:, cv2.CC_STAT_AREA] >= 4
    if not inner.any():
        return None
    dist = np.where(inner, np.linalg.norm(cents[1:] - c, axis=1), np.inf)
    k = 1 + int(np.argmin(dist))
    comp = (lab == k).astype(np.uint8)
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
    region = cv2.dilate(comp, ker).astype(bool)
    ring = cv2.dilate(comp, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 5,) * 2))
    ring = ring.astype(bool) & ~region
    if ring.sum() >= 8:
        bg = float(np.median(win[ring]))
        noise = float(np.std(win[ring]))
    else:
        noise = 2.0
    contrast = bg - dark
    if contrast < 15:
        return None
    ys, xs = np.nonzero(region)
    wgt = np.maximum(bg - win[ys, xs], 0.0).astype(np.float64)
    sw = wgt.sum()
    if sw <= 0:
        return None
    cx = float((wgt * xs).sum() / sw)
    cy = float((wgt * ys).sum() / sw)
    dx, dy = xs - cx, ys - cy
    var_x = noise**2 * float((dx * dx).sum()) / sw**2
    var_y = noise**2 * float((dy * dy).sum()) / sw**2
    mxx = float((wgt * dx * dx).sum() / sw)
    myy = float((wgt * dy * dy).sum() / sw)
    mxy = float((wgt * dx * dy).sum() / sw)
    ev = np.linalg.eigvalsh(np.array([[mxx, mxy], [mxy, myy]]))
    elong = float(np.sqrt(max(ev[1], 1e-9) / max(ev[0], 1e-9)))
    cov = np.array([[var_x, 0.0], [0.0, var_y]])
    return DotFit(
        np.array([x0 + cx, y0 + cy]), cov, float(sw / contrast), float(contrast), elong, bg
    )
