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

Public API: :func:`tag_code_cells`, :func:`fit_tag_model` (returns a
:class:`~stvision.track.refine.RefineResult`, or None when the fit is not trustworthy).
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

from stvision import tags
from stvision.camera import CameraModel
from stvision.track.refine import RefineResult, undistorted_to_image

__all__ = ["ModelFitInfo", "tag_code_cells", "fit_tag_model", "SUPPORTED_FAMILIES"]

log = logging.getLogger(__name__)

#: Families the model fit handles (black border = the tag's outer edge).
SUPPORTED_FAMILIES = tuple(f for f in tags.FAMILIES if tags.family(f).outer_border)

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


def _model(B: np.ndarray, u: np.ndarray, v: np.ndarray, sigma: float) -> np.ndarray:
    """``(4, N)``: M, dM/du, dM/dv, dM/dsigma at tag coordinates ``(u, v)``.

    ``M = 1 - sum_rc B[r, c] phi_r(v) phi_c(u)``, evaluated on the few cells near each point.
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


def _model_dense(B: np.ndarray, u: np.ndarray, v: np.ndarray, sigma: float) -> np.ndarray:
    """Reference implementation of :func:`_model` over all cells (tests)."""
    n = B.shape[0]

    def funcs(x):
        t = (x[:, None] - np.arange(n + 1)[None, :]) / sigma
        P = _ndtr(t)
        D = np.exp(-0.5 * t * t) * _INV_SQRT_2PI
        tD = t * D
        return (
            P[:, :-1] - P[:, 1:],
            (D[:, :-1] - D[:, 1:]) / sigma,
            (tD[:, 1:] - tD[:, :-1]) / sigma,
        )

    fu, du, su = funcs(u)
    fv, dv, sv = funcs(v)
    return np.stack(
        [
            1.0 - np.sum((fv @ B) * fu, axis=1),
            -np.sum((fv @ B) * du, axis=1),
            -np.sum((dv @ B) * fu, axis=1),
            -np.sum((sv @ B) * fu + (fv @ B) * su, axis=1),
        ]
    )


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
    import cv2

    def done(res, info=None):
        return (res, info) if return_info else res

    cells0 = _cells_cached(str(family), int(tag_id))
    c0 = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    if cells0 is None or not np.all(np.isfinite(c0)):
        return done(None)
    n = cells0.shape[0]
    L = float(np.linalg.norm(np.roll(c0, -1, axis=0) - c0, axis=1).mean())
    if L < 2.0 * n:
        return done(None)
    cell_px = L / n
    img_h, img_w = gray.shape[:2]
    dist = camera is not None and camera.dist.size > 0 and bool(np.any(camera.dist))

    def to_u(p: np.ndarray) -> np.ndarray:
        return camera.undistort_px(p) if dist else p  # type: ignore[union-attr]

    def to_img(p: np.ndarray) -> np.ndarray:
        return undistorted_to_image(camera, p) if dist else p

    tag_c = np.float32([[0, 0], [n, 0], [n, n], [0, n]])
    m = float(margin_cells)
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
        return done(None)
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
        return done(None)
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
    N = I.size
    if N < 4 * n * n:
        return done(None)
    Hi = np.linalg.inv(G)

    # pattern rotation matching the caller's corner order
    def tag_to_img(uu: np.ndarray, vv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = Hi[2, 0] * uu + Hi[2, 1] * vv + Hi[2, 2]
        px_ = (Hi[0, 0] * uu + Hi[0, 1] * vv + Hi[0, 2]) / w * sc + ctr[0]
        py_ = (Hi[1, 0] * uu + Hi[1, 1] * vv + Hi[1, 2]) / w * sc + ctr[1]
        p = to_img(np.stack([px_, py_], axis=1))
        return p[:, 0], p[:, 1]

    rot, best, second = _choose_rotation(gray, cells0, tag_to_img)
    if best < 0.5 or best - second < 0.2:
        return done(None)
    B = np.ascontiguousarray(1.0 - np.rot90(cells0, rot))  # black cells, rows v, columns u

    # parameters: g (8 homography entries), sigma (cells), a, b (levels), c1, c2 (gradient)
    g = G.ravel()[:8].copy()
    sigma = max(float(sigma0_px) / cell_px, 0.03)

    def evaluate(g, sigma):
        uu, vv, ww = _apply_h(_g_to_mat(g), xh, yh)
        return _model(B, uu, vv, sigma), uu, vv, ww

    S, uu, vv, ww = evaluate(g, sigma)
    a, b = np.linalg.lstsq(np.stack([np.ones(N), S[0]], axis=1), I, rcond=None)[0]
    if not b > min_contrast:
        return done(None)
    c1 = c2 = 0.0

    def residual(S, a, b, c1, c2):
        gain = 1.0 + c1 * xh + c2 * yh
        return I - gain * (a + b * S[0]), gain

    r, gain = residual(S, a, b, c1, c2)
    cost = float(r @ r)
    lam = 1e-4
    corners_n = _corners_from_g(g, n)
    it = 0
    converged = False
    JTJ = None
    J = np.empty((13, N))
    move = np.inf
    for it in range(1, max_iterations + 1):  # noqa: B007
        k = gain * b
        du = k * S[1]
        dv = k * S[2]
        iw = 1.0 / ww
        xw = xh * iw
        yw = yh * iw
        np.multiply(du, xw, out=J[0])
        np.multiply(du, yw, out=J[1])
        np.multiply(du, iw, out=J[2])
        np.multiply(dv, xw, out=J[3])
        np.multiply(dv, yw, out=J[4])
        np.multiply(dv, iw, out=J[5])
        t6 = -(du * uu + dv * vv)
        np.multiply(t6, xw, out=J[6])
        np.multiply(t6, yw, out=J[7])
        np.multiply(k, S[3], out=J[8])
        J[9] = gain
        np.multiply(gain, S[0], out=J[10])
        base = a + b * S[0]
        np.multiply(xh, base, out=J[11])
        np.multiply(yh, base, out=J[12])
        JTJ = J @ J.T
        JTr = J @ r
        dg2 = np.maximum(np.diag(JTJ), 1e-30)
        accepted = False
        for _try in range(6):
            try:
                delta = np.linalg.solve(JTJ + np.diag(lam * dg2), JTr)
            except np.linalg.LinAlgError:
                return done(None)
            if not np.all(np.isfinite(delta)):
                return done(None)
            g_new = g + delta[:8]
            sig_new = sigma + delta[8]
            try:
                new_corners = _corners_from_g(g_new, n)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            move = float(np.max(np.abs(new_corners - corners_n))) * sc
            if move < tol_px and abs(delta[8]) < 1e-2 * sigma:
                converged = True  # the step is negligible: at the optimum
                break
            if not (0.02 < sig_new < 2.0):
                lam *= 10.0
                continue
            S_new, uu_n, vv_n, ww_n = evaluate(g_new, sig_new)
            a_n, b_n = a + delta[9], b + delta[10]
            c1_n, c2_n = c1 + delta[11], c2 + delta[12]
            r_new, gain_new = residual(S_new, a_n, b_n, c1_n, c2_n)
            cost_new = float(r_new @ r_new)
            if cost_new <= cost:
                accepted = True
                break
            lam *= 10.0
        if converged or not accepted:
            converged = converged or move < 10 * tol_px
            break
        g, sigma, a, b, c1, c2 = g_new, sig_new, a_n, b_n, c1_n, c2_n
        S, uu, vv, ww, r, gain, cost = S_new, uu_n, vv_n, ww_n, r_new, gain_new, cost_new
        corners_n = new_corners
        lam = max(lam * 0.1, 1e-7)
        if move < tol_px:
            converged = True
            break
    if not converged or JTJ is None:
        return done(None)
    corners = to_img(corners_n * sc + ctr)
    if not np.all(np.isfinite(corners)) or np.max(np.abs(corners - c0)) > max(0.35 * cell_px, 1.5):
        return done(None)
    model = gain * (a + b * S[0])
    mc = model - model.mean()
    ic = I - I.mean()
    corr = float(mc @ ic / max(np.linalg.norm(mc) * np.linalg.norm(ic), 1e-12))
    info = ModelFitInfo(sigma * cell_px, b, corr, it, rot, N)
    if b < min_contrast or corr < min_correlation:
        log.debug("tag %s: model fit rejected (%r)", tag_id, info)
        return done(None, info)
    # covariance of the geometry from the final normal equations (Cramer-Rao bound)
    sig2 = cost / max(N - 13, 1)
    try:
        cov_g = sig2 * np.linalg.inv(JTJ)[:8, :8]
    except np.linalg.LinAlgError:
        return done(None, info)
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
    cov = Jc @ cov_g @ Jc.T
    res = RefineResult(corners, cen_img, cov, float(np.sqrt(sig2)), int(N))
    return done(res, info)
