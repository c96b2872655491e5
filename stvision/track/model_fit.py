"""Model-based sub-pixel tag corners: fit the tag's own blurred bit pattern to the image.

Why
---
Edge-profile fits of the outer border alone are biased on small tags: with cells of ~3-5 px
and a blurred image, a profile across the outer edge also sees the border's *inner* edge
wherever the neighbouring data cell is white, which pulls every edge outward (the tag looks
too large, so every distance in mm comes out too small). Since the tag's family and ID are
known, the whole tag can instead be modelled exactly.

Model
-----
Tag coordinates ``(u, v)`` are in cells, the outer black border spanning ``[0, n]^2``
(``n`` = 8 for tag36h11), ``u`` along the first (TL -> TR) edge, ``v`` along TL -> BL; the
quiet zone around the border is white. With the binary black-cell indicator ``B`` (n x n,
rows = v) and an isotropic Gaussian blur ``sigma`` (cells, in tag space), the blurred pattern
is separable and exact::

    M(u, v) = 1 - phi(v)^T B phi(u),   phi_i(u) = Phi((u - i) / sigma) - Phi((u - i - 1) / sigma)

(``Phi`` the normal CDF). The image model of a pixel ``x`` (undistorted pixel coordinates, so
that the tag's image is a homography even with lens distortion) is::

    I(x) = (1 + c . x_hat) (a + b M(G(x)))

with ``G`` the homography image -> tag (8 parameters), ``a, b`` the black level and contrast,
``c`` a linear lighting gradient across the tag (``x_hat``: pixel offset from the tag centre
in half-edge units). All 12 parameters are fitted by damped Gauss-Newton (Levenberg-Marquardt)
over the pixels of the tag and ``margin_cells`` of its quiet zone, using every edge of the tag
(border and data bits). The pixel's area integration is absorbed in the fitted blur (a 1 px
box has the variance of a Gaussian of sigma 0.29 px).

Speed: ``M`` and its derivatives (``dM/du``, ``dM/dv``, ``dM/dsigma``) are tabulated on a fine
grid in tag space with four small matrix products (separability) and sampled at the pixels by
``cv2.remap`` (bicubic), so an iteration costs O(pixels) with a small constant.

The pattern is :func:`stvision.tags.tag_cells`, the one the tag sheets print. Its rotation
is chosen from the image (the 4 rotations of the code are correlated with the image sampled
at the cell centres), so the corner order of the caller is kept however the tag is mounted.
Families whose black border is not the tag's outer edge (``tagCircle21h7``,
``tagStandard41h12``) are not modelled: :func:`fit_tag_model` returns None for them.

Public API: :func:`tag_code_cells`, :func:`blurred_pattern`, :func:`fit_tag_model` (returns a
:class:`~stvision.track.refine.RefineResult`, or None when the fit is not trustworthy).

The module is longer than most (~630 lines) on purpose: the pattern model, its fit and the
covariance of the result are one algorithm sharing one parametrisation (homography entries,
blur, levels, lighting gradient).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from stvision import tags
from stvision.camera import CameraModel
from stvision.track.refine import RefineResult, undistorted_to_image

__all__ = [
    "ModelFitInfo",
    "tag_code_cells",
    "fit_tag_model",
    "blurred_pattern",
    "SUPPORTED_FAMILIES",
]

log = logging.getLogger(__name__)

#: Families the model fit handles (black border = the tag's outer edge).
SUPPORTED_FAMILIES = tuple(f for f in tags.FAMILIES if tags.family(f).outer_border)

#: Smallest cell (px) fitted: 14 px across the border of a tag36h11 (8 cells)
MIN_CELL_PX = 1.75

_SQRT2 = np.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


@lru_cache(maxsize=256)
def _cells_cached(family: str, tag_id: int) -> np.ndarray | None:
    if family not in SUPPORTED_FAMILIES:
        return None
    fam = tags.family(family)
    if not 0 <= tag_id < fam.n_ids:
        return None
    out = fam.cells(tag_id).astype(np.float64)
    out.setflags(write=False)
    return out


def tag_code_cells(family: str, tag_id: int) -> np.ndarray | None:
    """The ``(n, n)`` cells (1 = white) of a tag including its black border, as fitted.

    :func:`stvision.tags.tag_cells` (rows top to bottom) as float; None for an ID out of
    range or a family not in :data:`SUPPORTED_FAMILIES`.
    """
    c = _cells_cached(str(family), int(tag_id))
    return None if c is None else c.copy()


class ModelFitInfo:
    """Diagnostics of the last fit (attached to the result as ``info`` by callers that care)."""

    __slots__ = ("sigma_px", "contrast", "correlation", "iterations", "rotation", "n_pixels")

    def __init__(self, sigma_px, contrast, correlation, iterations, rotation, n_pixels):
        self.sigma_px = float(sigma_px)
        self.contrast = float(contrast)
        self.correlation = float(correlation)
        self.iterations = int(iterations)
        self.rotation = int(rotation)
        self.n_pixels = int(n_pixels)

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return (
            f"ModelFitInfo(sigma_px={self.sigma_px:.3f}, contrast={self.contrast:.1f}, "
            f"correlation={self.correlation:.4f}, iterations={self.iterations}, "
            f"rotation={self.rotation}, n_pixels={self.n_pixels})"
        )


def _ndtr(x: np.ndarray) -> np.ndarray:
    from scipy.special import ndtr

    return ndtr(x)


def _window_funcs(x: np.ndarray, sigma: float, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Blurred cell profiles of the ``2w + 1`` cells around each coordinate.

    For ``x`` in cell ``k = floor(x)``, the cells ``k - w .. k + w``: ``(3, 2w + 1, N)`` array
    of ``phi_i(x) = Phi((x - i) / sigma) - Phi((x - i - 1) / sigma)``, its derivative in
    ``x`` and in ``sigma``; and ``k``. Edges farther than ``w >= 4.5 sigma`` count as 0/1
    (error < 4e-6 of the contrast).
    """
    kf = np.floor(x)
    inv = 1.0 / sigma
    t = ((x - kf)[None, :] - np.arange(1 - w, w + 1, dtype=np.float64)[:, None]) * inv
    e = 2 * w + 2
    P = np.empty((e, x.size))
    P[0] = 1.0
    P[-1] = 0.0
    P[1:-1] = _ndtr(t)
    D = np.zeros((e, x.size))
    D[1:-1] = np.exp(-0.5 * t * t) * (_INV_SQRT_2PI * inv)  # includes 1 / sigma
    tD = np.zeros((e, x.size))
    np.multiply(t, D[1:-1], out=tD[1:-1])
    out = np.empty((3, e - 1, x.size))
    np.subtract(P[:-1], P[1:], out=out[0])
    np.subtract(D[:-1], D[1:], out=out[1])
    np.subtract(tD[1:], tD[:-1], out=out[2])
    return out, kf.astype(np.intp)


def blurred_pattern(B: np.ndarray, u: np.ndarray, v: np.ndarray, sigma: float) -> np.ndarray:
    """The blurred tag pattern and its derivatives at tag coordinates ``(u, v)`` (cells).

    ``(4, N)``: M, dM/du, dM/dv, dM/dsigma, where
    ``M = 1 - sum_rc B[r, c] phi_r(v) phi_c(u)`` (see the module docstring) for the black-cell
    indicator ``B`` (rows v) and the blur ``sigma`` (cells), evaluated on the few cells near
    each point.
    """
    n = B.shape[0]
    N = u.size
    w = max(1, int(np.ceil(4.5 * sigma)))
    F, k = _window_funcs(np.concatenate([u, v]), sigma, w)
    Fu, Fv = F[:, :, :N], F[:, :, N:]
    pad = w + 3
    Wd = n + 2 * pad
    Bp = np.zeros((Wd, Wd))
    Bp[pad : pad + n, pad : pad + n] = B
    # flat index of the window's first cell (row kv - w, column ku - w), clipped far outside
    ku = np.clip(k[:N], w - pad, n + pad - w - 1)
    kv = np.clip(k[N:], w - pad, n + pad - w - 1)
    base = (kv + (pad - w)) * Wd + (ku + (pad - w))
    nw = 2 * w + 1
    off = (np.arange(nw)[:, None] * Wd + np.arange(nw)[None, :]).ravel()
    Bw = np.take(Bp.ravel(), off[:, None] + base[None, :]).reshape(nw, nw, N)  # (r, c, N)
    # Pv[ch, c] = sum_r Fv[ch, r] Bw[r, c]
    Pv = np.einsum("krn,rcn->kcn", Fv, Bw, optimize=False)
    out = np.empty((4, N))
    out[0] = 1.0 - np.einsum("cn,cn->n", Pv[0], Fu[0])
    out[1] = -np.einsum("cn,cn->n", Pv[0], Fu[1])
    out[2] = -np.einsum("cn,cn->n", Pv[1], Fu[0])
    out[3] = -(np.einsum("cn,cn->n", Pv[2], Fu[0]) + np.einsum("cn,cn->n", Pv[0], Fu[2]))
    return out


def _apply_h(G: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
    w = G[2, 0] * x + G[2, 1] * y + G[2, 2]
    u = (G[0, 0] * x + G[0, 1] * y + G[0, 2]) / w
    v = (G[1, 0] * x + G[1, 1] * y + G[1, 2]) / w
    return u, v, w


def _g_to_mat(g: np.ndarray) -> np.ndarray:
    return np.append(g, 1.0).reshape(3, 3)


def _corners_from_g(g: np.ndarray, n: int) -> np.ndarray:
    """Normalised image coordinates of the tag corners (0,0), (n,0), (n,n), (0,n)."""
    Hi = np.linalg.inv(_g_to_mat(g))
    q = np.array([[0.0, 0.0, 1.0], [n, 0.0, 1.0], [n, n, 1.0], [0.0, n, 1.0]]) @ Hi.T
    return q[:, :2] / q[:, 2:3]


def _centre_from_g(g: np.ndarray, n: int) -> np.ndarray:
    Hi = np.linalg.inv(_g_to_mat(g))
    q = Hi @ np.array([n / 2.0, n / 2.0, 1.0])
    return q[:2] / q[2]


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.remap(
        img,
        x.astype(np.float32).reshape(1, -1),
        y.astype(np.float32).reshape(1, -1),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    ).ravel()


def _choose_rotation(
    gray: np.ndarray,
    cells: np.ndarray,
    Ginv_img,  # callable (u, v) -> image x, y
) -> tuple[int, float, float]:
    """Rotation k (np.rot90) of ``cells`` best matching the image; (k, best, second) ZNCC."""
    n = cells.shape[0]
    c = np.arange(1, n - 1) + 0.5
    uu, vv = np.meshgrid(c, c)  # rows v, columns u
    x, y = Ginv_img(uu.ravel(), vv.ravel())
    s = _bilinear(gray, x, y).astype(np.float64)
    s = s - s.mean()
    ns = np.linalg.norm(s)
    scores = []
    for k in range(4):
        p = np.rot90(cells, k)[1:-1, 1:-1].ravel()
        p = p - p.mean()
        den = ns * np.linalg.norm(p)
        scores.append(float(s @ p / den) if den > 0 else 0.0)
    order = np.argsort(scores)[::-1]
    return int(order[0]), scores[order[0]], scores[order[1]]


def fit_tag_model(
    gray: np.ndarray,
    corners_px: np.ndarray,
    tag_id: int,
    family: str = "tag36h11",
    camera: CameraModel | None = None,
    *,
    margin_cells: float = 0.75,
    max_iterations: int = 12,
    tol_px: float = 1e-3,
    max_pixels: int = 6000,
    min_contrast: float = 20.0,
    min_correlation: float = 0.9,
    sigma0_px: float = 0.8,
    return_info: bool = False,
) -> RefineResult | None | tuple[RefineResult | None, ModelFitInfo | None]:
    """Refine a tag's four corners by fitting its blurred bit pattern (see module docstring).

    Parameters
    ----------
    gray : ndarray
        Full ``uint8`` (or float) grey image.
    corners_px : ndarray
        ``(4, 2)`` initial corners TL, TR, BR, BL (image order, clockwise on screen), within
        a fraction of a cell of the truth (a detector's corners).
    tag_id : int
        The tag's ID in ``family``.
    family : str
        AprilTag family, one of :data:`SUPPORTED_FAMILIES`.
    camera : CameraModel, optional
        With a camera, the fit runs in undistorted pixels (the tag's image is then exactly a
        homography); the corners returned are distorted image coordinates.
    max_pixels : int
        Pixels fitted at most (a regular subset of larger tags).
    margin_cells : float
        Quiet-zone band (cells) around the black border included in the fit. The tag must
        have at least this much white around it.
    max_iterations, tol_px : int, float
        Gauss-Newton iterations; stop when no corner moves more than ``tol_px``.
    min_contrast : float
        Minimum fitted white-black contrast (grey levels).
    min_correlation : float
        Minimum correlation between the fitted model and the image (occlusion, wrong ID).
    sigma0_px : float
        Initial blur (px).
    return_info : bool
        Also return a :class:`ModelFitInfo` (``(result, info)``).

    Returns
    -------
    RefineResult or None
        Corners, centre (the image of the tag centre) and its covariance (Cramer-Rao bound
        from the fit's residual); see the notes for ``residual_px`` and ``n_points``.
        None when the family/ID is unknown, the tag leaves the image, the pattern does not
        match, or the fit does not converge to a consistent result.

    Notes
    -----
    ``RefineResult.residual_px`` holds the RMS *intensity* residual of the fit (grey levels)
    and ``n_points`` the number of pixels fitted.
    """

    def done(res, info=None):
        return (res, info) if return_info else res

    cells0 = _cells_cached(str(family), int(tag_id))
    c0 = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    if cells0 is None or not np.all(np.isfinite(c0)):
        return done(None)
    n = cells0.shape[0]
    L = float(np.linalg.norm(np.roll(c0, -1, axis=0) - c0, axis=1).mean())
    if L < MIN_CELL_PX * n:
        return done(None)
    cell_px = L / n
    dist = camera is not None and camera.dist.size > 0 and bool(np.any(camera.dist))

    def to_u(p: np.ndarray) -> np.ndarray:
        return camera.undistort_px(p) if dist else p  # type: ignore[union-attr]

    def to_img(p: np.ndarray) -> np.ndarray:
        return undistorted_to_image(camera, p) if dist else p

    px = _tag_pixels(gray, c0, n, L, float(margin_cells), max_pixels, to_u)
    if px is None:
        return done(None)
    xh, yh, I, ctr, sc, G = px
    B, rot = _pattern_in_image(gray, cells0, G, sc, ctr, to_img)
    if B is None:
        return done(None)
    fit = _PatternFit(B, xh, yh, I, n, sc)
    st = fit.initial_state(G.ravel()[:8].copy(), max(float(sigma0_px) / cell_px, 0.03))
    if not st.b > min_contrast:
        return done(None)
    solved = fit.solve(st, max_iterations, tol_px)
    if solved is None:
        return done(None)
    st, JTJ, it = solved
    corners = to_img(st.corners_n * sc + ctr)
    if not np.all(np.isfinite(corners)) or np.max(np.abs(corners - c0)) > max(0.35 * cell_px, 1.5):
        return done(None)
    model = st.gain * (st.a + st.b * st.S[0])
    mc = model - model.mean()
    ic = I - I.mean()
    corr = float(mc @ ic / max(np.linalg.norm(mc) * np.linalg.norm(ic), 1e-12))
    info = ModelFitInfo(st.sigma * cell_px, st.b, corr, it, rot, fit.N)
    if st.b < min_contrast or corr < min_correlation:
        log.debug("tag %s: model fit rejected (%r)", tag_id, info)
        return done(None, info)
    # covariance of the geometry from the final normal equations (Cramer-Rao bound)
    sig2 = st.cost / max(fit.N - 13, 1)
    try:
        cov_g = sig2 * np.linalg.inv(JTJ)[:8, :8]
    except np.linalg.LinAlgError:
        return done(None, info)
    cen_img, cov = _centre_and_covariance(st.g, n, sc, ctr, cov_g, to_img, dist)
    res = RefineResult(corners, cen_img, cov, float(np.sqrt(sig2)), int(fit.N))
    return done(res, info)


def _tag_pixels(
    gray: np.ndarray,
    c0: np.ndarray,
    n: int,
    L: float,
    m: float,
    max_pixels: int,
    to_u: Callable[[np.ndarray], np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, np.ndarray] | None:
    """Pixels fitted: the tag and ``m`` cells of quiet zone around it (None: too few, or
    the tag leaves the image).

    Returns ``(xh, yh, I, ctr, sc, G)``: undistorted pixel offsets from the corners' centre
    ``ctr`` in half-edge units ``sc``, their grey levels, and the initial homography ``G``
    from those coordinates to tag cells.
    """
    import cv2

    cell_px = L / n
    img_h, img_w = gray.shape[:2]
    tag_c = np.float32([[0, 0], [n, 0], [n, n], [0, n]])
    # candidate pixels from the homography of the distorted corners (slightly wider band),
    # then the exact selection in undistorted coordinates
    Gd = np.asarray(cv2.getPerspectiveTransform(c0.astype(np.float32), tag_c), np.float64)
    ext = np.array([[-m, -m], [n + m, -m], [n + m, n + m], [-m, n + m]])
    q = np.c_[ext, np.ones(4)] @ np.linalg.inv(Gd).T
    ext_img = q[:, :2] / q[:, 2:3]
    pad = 2 + int(np.ceil(0.3 * cell_px))
    x0 = int(np.floor(ext_img[:, 0].min())) - pad
    y0 = int(np.floor(ext_img[:, 1].min())) - pad
    x1 = int(np.ceil(ext_img[:, 0].max())) + pad + 1
    y1 = int(np.ceil(ext_img[:, 1].max())) + pad + 1
    if x0 < 0 or y0 < 0 or x1 > img_w or y1 > img_h:
        return None
    yy, xx = np.mgrid[y0:y1, x0:x1]
    xx = xx.ravel().astype(np.float64)
    yy = yy.ravel().astype(np.float64)
    ud, vd, _ = _apply_h(Gd, xx, yy)
    mm = m + 0.3
    cand = (ud >= -mm) & (ud <= n + mm) & (vd >= -mm) & (vd <= n + mm)
    I = np.asarray(gray[y0:y1, x0:x1], dtype=np.float64).ravel()[cand]
    pu = to_u(np.stack([xx[cand], yy[cand]], axis=1))
    cu0 = to_u(c0)
    ctr = cu0.mean(axis=0)
    sc = 0.5 * L
    G = np.asarray(
        cv2.getPerspectiveTransform(((cu0 - ctr) / sc).astype(np.float32), tag_c), np.float64
    )
    if not np.all(np.isfinite(G)) or abs(G[2, 2]) < 1e-12:
        return None
    G /= G[2, 2]
    xh = (pu[:, 0] - ctr[0]) / sc
    yh = (pu[:, 1] - ctr[1]) / sc
    u, v, _ = _apply_h(G, xh, yh)
    sel = (u >= -m) & (u <= n + m) & (v >= -m) & (v <= n + m)
    if sel.sum() > max_pixels:  # large tags: a regular subset is plenty
        idx = np.flatnonzero(sel)
        sel = np.zeros_like(sel)
        sel[idx[:: int(np.ceil(idx.size / max_pixels))]] = True
    xh, yh, I = xh[sel], yh[sel], I[sel]
    if I.size < 4 * n * n:
        return None
    return xh, yh, I, ctr, sc, G


def _pattern_in_image(
    gray: np.ndarray,
    cells0: np.ndarray,
    G: np.ndarray,
    sc: float,
    ctr: np.ndarray,
    to_img: Callable[[np.ndarray], np.ndarray],
) -> tuple[np.ndarray | None, int]:
    """Black-cell indicator ``B`` (rows v, columns u) in the rotation the image shows, and
    that rotation (``(None, rotation)`` when no rotation clearly matches)."""
    Hi = np.linalg.inv(G)

    def tag_to_img(uu: np.ndarray, vv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = Hi[2, 0] * uu + Hi[2, 1] * vv + Hi[2, 2]
        px_ = (Hi[0, 0] * uu + Hi[0, 1] * vv + Hi[0, 2]) / w * sc + ctr[0]
        py_ = (Hi[1, 0] * uu + Hi[1, 1] * vv + Hi[1, 2]) / w * sc + ctr[1]
        p = to_img(np.stack([px_, py_], axis=1))
        return p[:, 0], p[:, 1]

    rot, best, second = _choose_rotation(gray, cells0, tag_to_img)
    if best < 0.5 or best - second < 0.2:
        return None, rot
    return np.ascontiguousarray(1.0 - np.rot90(cells0, rot)), rot


@dataclass(frozen=True)
class _State:
    """Parameters of the image model and what they predict.

    ``g``: 8 homography entries, ``sigma``: blur (cells), ``a, b``: black level and
    contrast, ``c1, c2``: lighting gradient; ``S``: :func:`blurred_pattern` at the pixels,
    ``ww``: the homography's denominator, ``r``: residual, ``corners_n``: the tag corners.
    """

    g: np.ndarray
    sigma: float
    a: float
    b: float
    c1: float
    c2: float
    S: np.ndarray
    uu: np.ndarray
    vv: np.ndarray
    ww: np.ndarray
    r: np.ndarray
    gain: np.ndarray
    cost: float
    corners_n: np.ndarray


class _PatternFit:
    """Damped Gauss-Newton (Levenberg-Marquardt) fit of the image model to the pixels."""

    def __init__(self, B, xh, yh, I, n: int, sc: float) -> None:
        self.B, self.xh, self.yh, self.I, self.n, self.sc = B, xh, yh, I, n, sc
        self.N = I.size

    def evaluate(self, g: np.ndarray, sigma: float) -> tuple[np.ndarray, ...]:
        uu, vv, ww = _apply_h(_g_to_mat(g), self.xh, self.yh)
        return blurred_pattern(self.B, uu, vv, sigma), uu, vv, ww

    def residual(self, S, a, b, c1, c2) -> tuple[np.ndarray, np.ndarray]:
        gain = 1.0 + c1 * self.xh + c2 * self.yh
        return self.I - gain * (a + b * S[0]), gain

    def state(self, g, sigma, a, b, c1, c2, S, uu, vv, ww, corners_n) -> _State:
        r, gain = self.residual(S, a, b, c1, c2)
        return _State(g, sigma, a, b, c1, c2, S, uu, vv, ww, r, gain, float(r @ r), corners_n)

    def initial_state(self, g: np.ndarray, sigma: float) -> _State:
        """Geometry ``g`` and blur ``sigma``; levels by linear least squares, no gradient."""
        S, uu, vv, ww = self.evaluate(g, sigma)
        A = np.stack([np.ones(self.N), S[0]], axis=1)
        a, b = np.linalg.lstsq(A, self.I, rcond=None)[0]
        return self.state(g, sigma, a, b, 0.0, 0.0, S, uu, vv, ww, _corners_from_g(g, self.n))

    def jacobian(self, J: np.ndarray, st: _State) -> None:
        """Fill ``J`` (13, N): d model / d (g, sigma, a, b, c1, c2)."""
        k = st.gain * st.b
        du = k * st.S[1]
        dv = k * st.S[2]
        iw = 1.0 / st.ww
        xw = self.xh * iw
        yw = self.yh * iw
        np.multiply(du, xw, out=J[0])
        np.multiply(du, yw, out=J[1])
        np.multiply(du, iw, out=J[2])
        np.multiply(dv, xw, out=J[3])
        np.multiply(dv, yw, out=J[4])
        np.multiply(dv, iw, out=J[5])
        t6 = -(du * st.uu + dv * st.vv)
        np.multiply(t6, xw, out=J[6])
        np.multiply(t6, yw, out=J[7])
        np.multiply(k, st.S[3], out=J[8])
        J[9] = st.gain
        np.multiply(st.gain, st.S[0], out=J[10])
        base = st.a + st.b * st.S[0]
        np.multiply(self.xh, base, out=J[11])
        np.multiply(self.yh, base, out=J[12])

    def damped_step(self, st: _State, JTJ, JTr, lam: float, move: float, tol_px: float):
        """Up to 6 damped steps from ``st``, raising the damping after each rejection.

        Returns ``(outcome, new_state, move, lam)``: outcome ``"fail"`` (singular or
        non-finite step), ``"converged"`` (the step is negligible: at the optimum),
        ``"accepted"`` (``new_state`` lowers the cost) or ``"rejected"``; ``move`` is the
        largest corner motion of the last step tried (px), kept from the caller if no step
        got that far.
        """
        dg2 = np.maximum(np.diag(JTJ), 1e-30)
        for _try in range(6):
            try:
                delta = np.linalg.solve(JTJ + np.diag(lam * dg2), JTr)
            except np.linalg.LinAlgError:
                return "fail", None, move, lam
            if not np.all(np.isfinite(delta)):
                return "fail", None, move, lam
            g_new = st.g + delta[:8]
            sig_new = st.sigma + delta[8]
            try:
                new_corners = _corners_from_g(g_new, self.n)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            move = float(np.max(np.abs(new_corners - st.corners_n))) * self.sc
            if move < tol_px and abs(delta[8]) < 1e-2 * st.sigma:
                return "converged", None, move, lam
            if not (0.02 < sig_new < 2.0):
                lam *= 10.0
                continue
            S_new, uu_n, vv_n, ww_n = self.evaluate(g_new, sig_new)
            a_n, b_n = st.a + delta[9], st.b + delta[10]
            c1_n, c2_n = st.c1 + delta[11], st.c2 + delta[12]
            new = self.state(
                g_new, sig_new, a_n, b_n, c1_n, c2_n, S_new, uu_n, vv_n, ww_n, new_corners
            )
            if new.cost <= st.cost:
                return "accepted", new, move, lam
            lam *= 10.0
        return "rejected", None, move, lam

    def solve(
        self, st: _State, max_iterations: int, tol_px: float
    ) -> tuple[_State, np.ndarray, int] | None:
        """Iterate from ``st`` until no corner moves more than ``tol_px``.

        Returns ``(state, JTJ, iterations)`` (``JTJ``: the last normal matrix), or None
        when the fit fails or does not converge.
        """
        lam = 1e-4
        it = 0
        converged = False
        JTJ = None
        J = np.empty((13, self.N))
        move = np.inf
        for it in range(1, max_iterations + 1):  # noqa: B007
            self.jacobian(J, st)
            JTJ = J @ J.T
            JTr = J @ st.r
            outcome, new, move, lam = self.damped_step(st, JTJ, JTr, lam, move, tol_px)
            if outcome == "fail":
                return None
            if outcome != "accepted":
                converged = outcome == "converged" or move < 10 * tol_px
                break
            st = new
            lam = max(lam * 0.1, 1e-7)
            if move < tol_px:
                converged = True
                break
        if not converged or JTJ is None:
            return None
        return st, JTJ, it


def _centre_and_covariance(
    g: np.ndarray,
    n: int,
    sc: float,
    ctr: np.ndarray,
    cov_g: np.ndarray,
    to_img: Callable[[np.ndarray], np.ndarray],
    dist: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Image of the tag centre and its covariance, propagated from the geometry's ``cov_g``
    (finite-difference Jacobians of the centre and, with distortion, of the lens)."""
    cen_n = _centre_from_g(g, n)
    Jc = np.empty((2, 8))
    for j in range(8):
        e = np.zeros(8)
        step = 1e-7 * max(1.0, abs(g[j]))
        e[j] = step
        Jc[:, j] = (_centre_from_g(g + e, n) - cen_n) / step * sc
    cen_u = cen_n * sc + ctr
    cen_img = to_img(cen_u[None])[0]
    if dist:  # Jacobian of the distortion at the centre
        Dd = np.empty((2, 2))
        for j in range(2):
            e = np.zeros(2)
            e[j] = 1e-3
            Dd[:, j] = (to_img((cen_u + e)[None])[0] - cen_img) / 1e-3
        Jc = Dd @ Jc
    return cen_img, Jc @ cov_g @ Jc.T
