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

The pattern's rotation is chosen from the image (the 4 rotations of the code are correlated
with the image sampled at the cell centres), so the corner order of the caller is kept
whatever the generator's convention (OpenCV's tags are the canonical ones rotated 180 deg).

Public API: :func:`tag_code_cells`, :func:`fit_tag_model` (returns a
:class:`~stvision.track.refine.RefineResult`, or None when the fit is not trustworthy).
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

from stvision.camera import CameraModel
from stvision.track.refine import RefineResult, undistorted_to_image

__all__ = ["ModelFitInfo", "tag_code_cells", "fit_tag_model", "SUPPORTED_FAMILIES"]

log = logging.getLogger(__name__)

#: apriltag family -> OpenCV aruco dictionary name (same codes; OpenCV draws them rotated).
_ARUCO = {
    "tag16h5": "DICT_APRILTAG_16h5",
    "tag25h9": "DICT_APRILTAG_25h9",
    "tag36h10": "DICT_APRILTAG_36h10",
    "tag36h11": "DICT_APRILTAG_36h11",
}
SUPPORTED_FAMILIES = tuple(_ARUCO)

_SQRT2 = np.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


@lru_cache(maxsize=256)
def _cells_cached(family: str, tag_id: int) -> np.ndarray | None:
    import cv2

    name = _ARUCO.get(family)
    if name is None:
        return None
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    if not 0 <= tag_id < d.bytesList.shape[0]:
        return None
    n = int(d.markerSize) + 2
    img = cv2.aruco.generateImageMarker(d, int(tag_id), n, borderBits=1)
    out = (img > 127).astype(np.float64)
    out.setflags(write=False)
    return out


def tag_code_cells(family: str, tag_id: int) -> np.ndarray | None:
    """The ``(n, n)`` cells (1 = white) of a tag including its black border.

    As OpenCV's ``generateImageMarker`` draws it (rows top to bottom); None for an unknown
    family or ID. Families: ``tag16h5``, ``tag25h9``, ``tag36h10``, ``tag36h11``.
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


def _tables(B: np.ndarray, sigma: float, lo: float, h: float, K: int) -> np.ndarray:
    """``(4, K, K)`` float32 grids of M, dM/du, dM/dv, dM/dsigma (rows v, columns u)."""
    n = B.shape[0]
    g = lo + h * np.arange(K)
    t = (g[:, None] - np.arange(n + 1)[None, :]) / sigma  # (K, n + 1)
    P = _ndtr(t)
    D = np.exp(-0.5 * t * t) * _INV_SQRT_2PI
    phi = P[:, :-1] - P[:, 1:]  # (K, n)
    dphi = (D[:, :-1] - D[:, 1:]) / sigma
    tD = -t * D / sigma
    sphi = tD[:, :-1] - tD[:, 1:]  # d phi / d sigma
    phi32, dphi32, sphi32 = (a.astype(np.float32) for a in (phi, dphi, sphi))
    B32 = B.astype(np.float32)
    BphiT = B32 @ phi32.T  # (n, K): columns u
    out = np.empty((4, K, K), np.float32)
    np.matmul(phi32, BphiT, out=out[0])
    np.subtract(1.0, out[0], out=out[0])
    np.matmul(phi32, B32 @ dphi32.T, out=out[1])
    np.matmul(dphi32, BphiT, out=out[2])
    np.matmul(sphi32, BphiT, out=out[3])
    out[3] += phi32 @ (B32 @ sphi32.T)
    out[1:] *= -1.0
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
    tol_px: float = 2e-4,
    min_contrast: float = 20.0,
    min_correlation: float = 0.9,
    sigma0_px: float = 1.0,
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
        AprilTag family (``tag36h11``, ``tag25h9``, ``tag16h5``, ``tag36h10``).
    camera : CameraModel, optional
        With a camera, the fit runs in undistorted pixels (the tag's image is then exactly a
        homography); the corners returned are distorted image coordinates.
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
        from the fit's residual), RMS residual (grey levels) in ``residual_px``... see notes.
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

    cu0 = to_u(c0)
    ctr = cu0.mean(axis=0)
    s = 0.5 * L
    xh0 = (cu0 - ctr) / s
    tag_c = np.float32([[0, 0], [n, 0], [n, n], [0, n]])
    G = np.asarray(cv2.getPerspectiveTransform(xh0.astype(np.float32), tag_c), np.float64)
    if not np.all(np.isfinite(G)) or abs(G[2, 2]) < 1e-12:
        return done(None)
    G /= G[2, 2]

    # pixels of the fit: tag + margin under the initial homography (fixed set)
    m = float(margin_cells)
    ext = np.array([[-m, -m], [n + m, -m], [n + m, n + m], [-m, n + m]])
    Hi = np.linalg.inv(G)
    q = np.c_[ext, np.ones(4)] @ Hi.T
    ext_img = to_img(q[:, :2] / q[:, 2:3] * s + ctr)
    x0 = int(np.floor(ext_img[:, 0].min())) - 1
    y0 = int(np.floor(ext_img[:, 1].min())) - 1
    x1 = int(np.ceil(ext_img[:, 0].max())) + 2
    y1 = int(np.ceil(ext_img[:, 1].max())) + 2
    if x0 < 0 or y0 < 0 or x1 > img_w or y1 > img_h:
        return done(None)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    pix = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
    I_all = np.asarray(gray[y0:y1, x0:x1], dtype=np.float64).ravel()
    pu = to_u(pix)
    xh = (pu[:, 0] - ctr[0]) / s
    yh = (pu[:, 1] - ctr[1]) / s
    u, v, _ = _apply_h(G, xh, yh)
    sel = (u >= -m) & (u <= n + m) & (v >= -m) & (v <= n + m)
    xh, yh, I = xh[sel], yh[sel], I_all[sel]
    N = I.size
    if N < 4 * n * n:
        return done(None)

    # pattern rotation matching the caller's corner order
    def tag_to_img(uu: np.ndarray, vv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = Hi[2, 0] * uu + Hi[2, 1] * vv + Hi[2, 2]
        px_ = (Hi[0, 0] * uu + Hi[0, 1] * vv + Hi[0, 2]) / w * s + ctr[0]
        py_ = (Hi[1, 0] * uu + Hi[1, 1] * vv + Hi[1, 2]) / w * s + ctr[1]
        p = to_img(np.stack([px_, py_], axis=1))
        return p[:, 0], p[:, 1]

    rot, best, second = _choose_rotation(gray, cells0, tag_to_img)
    if best < 0.5 or best - second < 0.2:
        return done(None)
    B = 1.0 - np.rot90(cells0, rot)  # black indicator, rows v, columns u

    # parameters: g (8 homography entries), sigma (cells), a, b, c1, c2
    g = G.ravel()[:8].copy()
    sigma = max(float(sigma0_px) / cell_px, 0.03)
    lo_lim = -m - 0.05
    hi_lim = n + m + 0.05
    xi = np.stack([xh, yh], axis=1)

    def evaluate(g, sigma):
        h = min(sigma / 2.5, 1.0 / 6.0)
        K = int(np.ceil((hi_lim - lo_lim) / h)) + 4
        if K > 700:
            return None
        lo = lo_lim - 1.5 * h
        T = _tables(B, sigma, lo, h, K)
        Gm = _g_to_mat(g)
        uu, vv, ww = _apply_h(Gm, xh, yh)
        mx = ((uu - lo) / h).astype(np.float32).reshape(1, -1)
        my = ((vv - lo) / h).astype(np.float32).reshape(1, -1)
        S = np.empty((4, N))
        for c in range(4):
            S[c] = cv2.remap(T[c], mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)[0]
        return S, uu, vv, ww

    ev = evaluate(g, sigma)
    if ev is None:
        return done(None)
    S, uu, vv, ww = ev
    # initial photometric parameters by linear least squares
    A0 = np.stack([np.ones(N), S[0]], axis=1)
    a, b = np.linalg.lstsq(A0, I, rcond=None)[0]
    if not b > min_contrast:
        return done(None)
    c1 = c2 = 0.0

    def residual(S, a, b, c1, c2):
        gain = 1.0 + c1 * xh + c2 * yh
        return I - gain * (a + b * S[0]), gain

    r, gain = residual(S, a, b, c1, c2)
    cost = float(r @ r)
    lam = 1e-4
    move = np.inf
    corners_n = _corners_from_g(g, n)
    it = 0
    converged = False
    JTJ = None
    for it in range(1, max_iterations + 1):  # noqa: B007
        # Jacobian (N, 13): g0..g7, sigma, a, b, c1, c2
        k = gain * b
        du = k * S[1]
        dv = k * S[2]
        J = np.empty((N, 13))
        inv_w = 1.0 / ww
        J[:, 0] = du * xh * inv_w
        J[:, 1] = du * yh * inv_w
        J[:, 2] = du * inv_w
        J[:, 3] = dv * xh * inv_w
        J[:, 4] = dv * yh * inv_w
        J[:, 5] = dv * inv_w
        t6 = -(du * uu + dv * vv) * inv_w
        J[:, 6] = t6 * xh
        J[:, 7] = t6 * yh
        J[:, 8] = k * S[3]
        J[:, 9] = gain
        J[:, 10] = gain * S[0]
        base = a + b * S[0]
        J[:, 11] = xh * base
        J[:, 12] = yh * base
        JTJ = J.T @ J
        JTr = J.T @ r
        dg = np.sqrt(np.maximum(np.diag(JTJ), 1e-30))
        accepted = False
        for _try in range(6):
            A = JTJ + lam * np.diag(dg * dg)
            try:
                delta = np.linalg.solve(A, JTr)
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
            move = float(np.max(np.abs(new_corners - corners_n))) * s
            if move < tol_px and abs(delta[8]) < 1e-3 * sigma:
                converged = True  # the (undamped) step is negligible: at the optimum
                break
            if not (0.02 < sig_new < 2.0):
                lam *= 10.0
                continue
            ev = evaluate(g_new, sig_new)
            if ev is None:
                lam *= 10.0
                continue
            S_new, uu_n, vv_n, ww_n = ev
            a_n, b_n = a + delta[9], b + delta[10]
            c1_n, c2_n = c1 + delta[11], c2 + delta[12]
            r_new, gain_new = residual(S_new, a_n, b_n, c1_n, c2_n)
            cost_new = float(r_new @ r_new)
            log.debug("it %d try %d cost %.6g -> %.6g move %.2e sig %.4f", it, _try, cost, cost_new, move, sig_new)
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
    cu = corners_n * s + ctr
    corners = to_img(cu)
    if not np.all(np.isfinite(corners)) or np.max(np.abs(corners - c0)) > max(
        0.35 * cell_px, 1.5
    ):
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
    dof = max(N - 13, 1)
    sig2 = cost / dof
    try:
        cov_p = sig2 * np.linalg.inv(JTJ)
    except np.linalg.LinAlgError:
        return done(None, info)
    cov_g = cov_p[:8, :8]
    cen_u = _centre_from_g(g, n) * s + ctr
    # Jacobian of the centre (image px) w.r.t. g, numerically
    Jc = np.empty((2, 8))
    cen_img = to_img(cen_u[None])[0]
    for j in range(8):
        e = np.zeros(8)
        step = 1e-6 * max(1.0, abs(g[j]))
        e[j] = step
        cj = to_img((_centre_from_g(g + e, n) * s + ctr)[None])[0]
        Jc[:, j] = (cj - cen_img) / step
    cov = Jc @ cov_g @ Jc.T
    res = RefineResult(corners, cen_img, cov, float(np.sqrt(sig2)), int(N))
    return done(res, info)
