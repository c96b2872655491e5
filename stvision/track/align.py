"""Direct image alignment of a tag against its own reference image (ECC, frame-0 template).

After a tag is acquired (detected and, optionally, edge-refined), the image patch covering
the tag and one cell of its white quiet zone becomes its *reference template*, kept for the
whole video: every later frame is aligned to that same reference (never frame to frame, so
there is no drift). The alignment is OpenCV's ECC (``cv2.findTransformECCWithMask``): it
maximises the zero-mean normalised correlation, so it is invariant to lighting gain and
offset drift, and it uses every edge of the tag (border *and* interior bits), which carries
many times the information of the outer border alone.

The warp ``W`` (3x3) maps template-crop pixels to full-image pixels; the tag's current
corners and centre are ``W`` applied to the reference corners and centre, so geometry still
receives four corners. Warp models: ``translation`` (2 parameters; the fastest, and as
accurate as the others for in-plane motions of a few tag sizes), ``affine`` (6) and
``homography`` (8; perspective change of large motions).

Accuracy notes (measured on this project's renders):

- ECC warps the input by *bilinear* interpolation, whose phase error biases the shift
  periodically with its sub-pixel part (``~ A sin(2 pi frac)``; ``A`` ~ 0.01 px on sharp
  renders without pre-filter). A Gaussian pre-filter (``gaussFiltSize``, applied to both
  images) band-limits them and shrinks ``A`` roughly with the square of the total blur:
  ~0.0045 px at size 5, ~0.002 px at 9 (default), for a few percent more noise.
- Float32 input and an integer-aligned template crop (the template is *not* resampled at a
  sub-pixel origin: resampling smooths it unlike the frames) matter for the same reason.

Covariance: the Cramer-Rao bound of a translation from the template's gradients,
``2 sigma_n^2 (sum g g^T)^-1`` (noise in both the frame and the template; ``sigma_n``
estimated once from the template), inflated when the correlation is worse than the tag's
usual one, plus a floor for the interpolation bias above.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

__all__ = ["TagTemplate", "make_template", "align", "align_affine", "noise_sigma"]

WARPS = ("translation", "affine", "homography")

#: Floor of the position standard deviation (px): the residual interpolation bias.
ALIGN_FLOOR_PX = 0.003


def noise_sigma(img: np.ndarray) -> float:
    """Gaussian noise sigma of an image (Immerkaer's Laplacian-difference estimator)."""
    import cv2

    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    f = cv2.filter2D(np.asarray(img, np.float32), -1, k, borderType=cv2.BORDER_REFLECT)
    f = f[1:-1, 1:-1]
    # robust: median absolute value (edges of the tag inflate the mean)
    return float(np.median(np.abs(f)) * 1.4826 / 6.0)


@dataclass
class TagTemplate:
    """A tag's reference image and geometry (template-crop coordinates).

    Attributes
    ----------
    image : ndarray
        ``float32`` template (integer crop of the reference frame).
    mask : ndarray
        ``uint8`` mask of the tag plus ``margin`` cells of its quiet zone.
    origin : ndarray
        ``(2,)`` full-image position (x, y) of the crop's pixel (0, 0).
    corners, center : ndarray
        Reference corners ``(4, 2)`` (TL, TR, BR, BL) and centre ``(2,)`` in crop coordinates.
    hessian_inv : ndarray
        ``(2, 2)`` inverse of ``sum g g^T`` over the mask (unblurred template gradients).
    sigma_n : float
        Noise sigma of the reference frame around the tag.
    edge_px : float
        Mean edge length of the tag (px).
    """

    image: np.ndarray
    mask: np.ndarray
    origin: np.ndarray
    corners: np.ndarray
    center: np.ndarray
    hessian_inv: np.ndarray
    sigma_n: float
    edge_px: float
    fast: dict | None = None  # precomputed translation solver (see align_translation)
    ref_cov: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # reference centre

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape  # type: ignore[return-value]


def make_template(
    gray: np.ndarray,
    corners_px: np.ndarray,
    center_px: np.ndarray,
    *,
    cells: int = 8,
    margin_cells: float = 1.0,
    gauss_size: int = 9,
) -> TagTemplate | None:
    """Cut a tag's reference template from ``gray`` (None when it leaves the image).

    Parameters
    ----------
    gray : ndarray
        ``uint8`` full image.
    corners_px : ndarray
        ``(4, 2)`` tag corners TL, TR, BR, BL (OpenCV convention).
    center_px : ndarray
        ``(2,)`` image of the tag centre.
    cells : int
        Cells across the black border (8 for tag36h11).
    margin_cells : float
        Quiet-zone cells around the border included in the mask.
    gauss_size : int
        Pre-filter size of the translation solver (:func:`align_translation`).
    """
    import cv2

    c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    n = float(cells)
    unit = np.float32([[0, 0], [n, 0], [n, n], [0, n]])
    H = cv2.getPerspectiveTransform(unit, c.astype(np.float32))
    m = margin_cells
    ext = np.float32([[[-m, -m], [n + m, -m], [n + m, n + m], [-m, n + m]]])
    ext = cv2.perspectiveTransform(ext, H)[0].astype(np.float64)
    x0, y0 = np.floor(ext.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(ext.max(axis=0)).astype(int) + 2
    h, w = gray.shape
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    crop = gray[y0:y1, x0:x1]
    tpl = crop.astype(np.float32)
    mask = np.zeros(tpl.shape, np.uint8)
    pts = np.round((ext - [x0, y0]) * 16).astype(np.int32)
    cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_8, 4)
    gx = cv2.Sobel(tpl, cv2.CV_32F, 1, 0, ksize=1) * 0.5
    gy = cv2.Sobel(tpl, cv2.CV_32F, 0, 1, ksize=1) * 0.5
    sel = mask > 0
    G = np.stack([gx[sel], gy[sel]], axis=1).astype(np.float64)
    Hs = G.T @ G
    try:
        Hinv = np.linalg.inv(Hs)
    except np.linalg.LinAlgError:
        return None
    edge = float(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).mean())
    origin = np.array([x0, y0], dtype=np.float64)
    # translation solver: blurred template (from a padded crop: no border effects)
    b = gauss_size // 2 + 1
    xa, ya, xb, yb = max(0, x0 - b), max(0, y0 - b), min(w, x1 + b), min(h, y1 + b)
    big = gray[ya:yb, xa:xb].astype(np.float32)
    if gauss_size > 1:
        big = cv2.GaussianBlur(big, (gauss_size, gauss_size), 0)
    tb = np.ascontiguousarray(big[y0 - ya : y1 - ya, x0 - xa : x1 - xa])
    gbx = cv2.Sobel(tb, cv2.CV_32F, 1, 0, ksize=1) * 0.5
    gby = cv2.Sobel(tb, cv2.CV_32F, 0, 1, ksize=1) * 0.5
    m = (mask > 0).astype(np.float64).ravel()
    D = np.stack([tb.ravel(), gbx.ravel(), gby.ravel(), np.ones(tb.size)], axis=1).astype(
        np.float64
    )
    Dm = D * m[:, None]
    cxy = np.asarray(center_px, dtype=np.float64) - origin
    try:
        pinv = np.linalg.solve(Dm.T @ D, Dm.T)  # (4, N): masked least squares
        Hb_inv = np.linalg.inv(Dm[:, 1:3].T @ D[:, 1:3])
        pinv_a = _affine_solver(D, m, cxy, tb.shape)
    except np.linalg.LinAlgError:
        return None
    fast = {
        "pinv": np.ascontiguousarray(pinv.astype(np.float32)),
        "m": np.ascontiguousarray(m.astype(np.float32)),
        "n": float(m.sum()),
        "Hb_inv": Hb_inv,
        "gauss": int(gauss_size),
        "var_t": float(np.var(tb.ravel()[m > 0])),
        "tb": tb,
        "pinv_a": np.ascontiguousarray(pinv_a.astype(np.float32)),
        "c": cxy,
    }
    return TagTemplate(
        tpl,
        mask,
        origin,
        c - origin,
        np.asarray(center_px, dtype=np.float64) - origin,
        Hinv,
        max(noise_sigma(crop), 0.3),
        edge,
        fast,
    )


def _affine_solver(
    D: np.ndarray, m: np.ndarray, cxy: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """``(8, N)`` masked least squares of :func:`align_affine`: template, the six affine
    steepest-descent images (about the template centre ``cxy``), offset.

    ``D`` holds the blurred template and its gradients as columns (``T, gx, gy, 1``).
    """
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    X, Y = xx.ravel() - cxy[0], yy.ravel() - cxy[1]
    gx, gy = D[:, 1], D[:, 2]
    Da = np.column_stack([D[:, :3], X * gx, Y * gx, X * gy, Y * gy, D[:, 3]])
    Dam = Da * m[:, None]
    return np.linalg.solve(Dam.T @ Da, Dam.T)


_MOTION = {"translation": 0, "affine": 2, "homography": 3}  # cv2.MOTION_* values


def align(
    gray: np.ndarray,
    tpl: TagTemplate,
    warp: np.ndarray,
    *,
    model: str = "translation",
    pad_px: int = 6,
    gauss_size: int = 9,
    iterations: int = 40,
    eps: float = 1e-6,
) -> tuple[np.ndarray, float] | None:
    """Align ``tpl`` to ``gray`` starting from ``warp`` (3x3, template crop -> image).

    Returns ``(warp, correlation)`` or None when the window leaves the image or ECC does
    not converge.
    """
    import cv2

    th, tw = tpl.shape
    W = np.asarray(warp, dtype=np.float64)
    # window: the template's box under the warp, plus padding
    box = np.array([[0, 0], [tw - 1, 0], [tw - 1, th - 1], [0, th - 1]], np.float64)
    q = np.c_[box, np.ones(4)] @ W.T
    q = q[:, :2] / q[:, 2:3]
    h, w = gray.shape
    x0 = int(np.floor(q[:, 0].min())) - pad_px
    y0 = int(np.floor(q[:, 1].min())) - pad_px
    x1 = int(np.ceil(q[:, 0].max())) + pad_px + 1
    y1 = int(np.ceil(q[:, 1].max())) + pad_px + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    roi = gray[y0:y1, x0:x1].astype(np.float32)
    template = tpl.image
    fast = tpl.fast
    if gauss_size > 1 and fast is not None and fast["gauss"] == gauss_size:
        # pre-filter ourselves: the template was blurred from a padded crop, so its border
        # band is not distorted by the reflected border ECC's own pre-filter would use
        template = fast["tb"]
        roi = cv2.GaussianBlur(roi, (gauss_size, gauss_size), 0)
        gauss_size = 1
    T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    Wr = T @ W
    motion = _MOTION[model]
    init = (Wr if model == "homography" else Wr[:2]).astype(np.float32)
    in_mask = np.full(roi.shape, 255, np.uint8)
    try:
        rho, out = cv2.findTransformECCWithMask(
            template,
            roi,
            tpl.mask,
            in_mask,
            init,
            motion,
            (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, eps),
            gauss_size,
        )
    except cv2.error:
        return None
    out = np.asarray(out, dtype=np.float64)
    if out.shape == (2, 3):
        out = np.vstack([out, [0.0, 0.0, 1.0]])
    Tinv = np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    res = Tinv @ out
    if not np.all(np.isfinite(res)):
        return None
    return res, float(rho)


@lru_cache(maxsize=8)
def _gauss_kernel(size: int) -> np.ndarray:
    """The 1-D kernel ``cv2.GaussianBlur`` uses for ``(size, size)`` and sigma 0."""
    import cv2

    return cv2.getGaussianKernel(int(size), 0)


#: Noise-correlation factor of the translation covariance (blurred residuals are correlated;
#: calibrated on pure-noise renders so that the predicted scatter matches the measured one).
_KAPPA = 1.0


def align_translation(
    gray: np.ndarray,
    tpl: TagTemplate,
    warp: np.ndarray,
    *,
    pad_px: int = 6,
    iterations: int = 10,
    tol_px: float = 1e-3,
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Translation + gain/offset alignment (inverse-compositional Gauss-Newton).

    Same objective as ECC with a translation warp (least squares of ``I(x + t)`` against
    ``a T(x) + b`` on the pre-filtered images, i.e. maximal normalised correlation) but the
    template side (its gradients and the 4x4 normal equations) is precomputed, so an
    iteration costs one bilinear warp of the window and a 4xN product: several times faster
    than ``cv2.findTransformECC`` on small windows.

    The iteration stops once an update is below ``tol_px`` on both axes; that last update
    is applied without a further warp (Gauss-Newton shrinks the error by an order of
    magnitude per step here, so what remains is ~1e-4 px, far below the noise: 1e-3 instead
    of 1e-4 saved 0.6 warps per tag and frame and left the displacement errors of the
    tracking benchmark unchanged to 4 digits).

    Returns ``(warp, correlation, cov_px2)`` or None (window outside the image, no
    convergence, or a degenerate fit).
    """
    import cv2

    fast = tpl.fast
    assert fast is not None
    th, tw = tpl.shape
    t = np.asarray(warp, dtype=np.float64)[:2, 2].copy()
    h, w = gray.shape
    g = fast["gauss"]
    pad = max(int(pad_px), g // 2 + 2)
    x0 = int(np.floor(t[0])) - pad
    y0 = int(np.floor(t[1])) - pad
    x1 = int(np.ceil(t[0])) + tw + pad + 1
    y1 = int(np.ceil(t[1])) + th + pad + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    roi = gray[y0:y1, x0:x1]
    if g > 1:  # = GaussianBlur of the float window (bit-identical), without the copy
        roi = cv2.sepFilter2D(roi, cv2.CV_32F, _gauss_kernel(g), _gauss_kernel(g))
    else:
        roi = roi.astype(np.float32)
    pinv, m = fast["pinv"], fast["m"]
    M = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    p = None
    Iw = None
    for _ in range(iterations):
        M[0, 2], M[1, 2] = t[0] - x0, t[1] - y0
        if not (0 <= M[0, 2] <= x1 - x0 - tw and 0 <= M[1, 2] <= y1 - y0 - th):
            return None
        Iw = cv2.warpAffine(roi, M, (tw, th), flags=flags).ravel()
        p = pinv @ Iw
        if not p[0] > 1e-6:
            return None
        d = p[1:3] / p[0]
        t -= d
        if abs(d[0]) < tol_px and abs(d[1]) < tol_px:
            break
    else:
        if p is None or np.hypot(*(p[1:3] / p[0])) > 0.05:
            return None
    assert Iw is not None and p is not None
    n = fast["n"]
    s1 = float(m @ Iw)
    s2 = float(m @ (Iw * Iw))
    var_i = max(s2 / n - (s1 / n) ** 2, 1e-12)
    # fitted model a T + b over the mask: its variance is the explained part
    a = float(p[0])
    var_model = a * a * fast["var_t"]
    rho = float(np.sqrt(min(var_model / var_i, 1.0)))
    res_var = max(var_i - var_model, 1e-12)
    cov = _KAPPA * res_var / (a * a) * fast["Hb_inv"]
    out = np.eye(3)
    out[:2, 2] = t
    return out, rho, cov


def align_affine(
    gray: np.ndarray,
    tpl: TagTemplate,
    warp: np.ndarray,
    *,
    pad_px: int = 6,
    iterations: int = 10,
    tol_px: float = 1e-3,
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Affine + gain/offset alignment (inverse-compositional Gauss-Newton, [1]_).

    :func:`align_translation` with the six affine parameters (about the template centre):
    ``I(W(x)) = a T(x + D (x - c) + d) + b`` solved from precomputed steepest-descent images,
    the warp updated as ``W <- W o (x -> x + D (x - c) + d)^-1``. An iteration is one
    bilinear warp of the window and an 8xN product (several times faster than
    ``cv2.findTransformECC`` with an affine warp). Stops when the update moves no template
    corner by more than ``tol_px``. Returns ``(warp, correlation, cov_px2)`` (the
    covariance of the centre: the translation's bound) or None.

    References
    ----------
    .. [1] Baker, S. and Matthews, I. (2004) "Lucas-Kanade 20 years on: a unifying
       framework", International Journal of Computer Vision 56(3), 221-255.
    """
    import cv2

    fast = tpl.fast
    assert fast is not None and "pinv_a" in fast
    th, tw = tpl.shape
    W = np.asarray(warp, dtype=np.float64).copy()
    h, w = gray.shape
    g = fast["gauss"]
    pad = max(int(pad_px), g // 2 + 2)
    box = np.array([[0, 0], [tw - 1, 0], [tw - 1, th - 1], [0, th - 1]], np.float64)
    q = box @ W[:2, :2].T + W[:2, 2]
    x0 = int(np.floor(q[:, 0].min())) - pad
    y0 = int(np.floor(q[:, 1].min())) - pad
    x1 = int(np.ceil(q[:, 0].max())) + pad + 1
    y1 = int(np.ceil(q[:, 1].max())) + pad + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    roi = gray[y0:y1, x0:x1]
    if g > 1:
        roi = cv2.sepFilter2D(roi, cv2.CV_32F, _gauss_kernel(g), _gauss_kernel(g))
    else:
        roi = roi.astype(np.float32)
    pinv, c = fast["pinv_a"], fast["c"]
    reach = float(np.abs(box - c).max())
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    p = Iw = None
    for _ in range(iterations):
        M = W[:2].copy()
        M[:, 2] -= (x0, y0)
        Iw = cv2.warpAffine(roi, M, (tw, th), flags=flags).ravel()
        p = pinv @ Iw
        if not p[0] > 1e-6:
            return None
        d = p[1:7] / p[0]  # dx, dy, d11, d12, d21, d22
        Dm = np.array([[d[2], d[3]], [d[4], d[5]]])
        U = np.eye(3)
        U[:2, :2] += Dm
        U[:2, 2] = d[:2] - Dm @ c
        W = W @ np.linalg.inv(U)
        if max(abs(d[0]), abs(d[1])) + reach * float(np.abs(Dm).max()) < tol_px:
            break
    else:
        if p is None or np.hypot(*(p[1:3] / p[0])) > 0.05:
            return None
    assert Iw is not None and p is not None
    q = box @ W[:2, :2].T + W[:2, 2]
    if q[:, 0].min() < x0 or q[:, 1].min() < y0 or q[:, 0].max() > x1 or q[:, 1].max() > y1:
        return None
    return (W, *_fit_quality(fast, Iw, float(p[0])))


def _fit_quality(fast: dict, Iw: np.ndarray, a: float) -> tuple[float, np.ndarray]:
    """Correlation and centre covariance of a fit ``a T + b`` of the warped window ``Iw``."""
    m, n = fast["m"], fast["n"]
    s1 = float(m @ Iw)
    s2 = float(m @ (Iw * Iw))
    var_i = max(s2 / n - (s1 / n) ** 2, 1e-12)
    var_model = a * a * fast["var_t"]
    rho = float(np.sqrt(min(var_model / var_i, 1.0)))
    res_var = max(var_i - var_model, 1e-12)
    return rho, _KAPPA * res_var / (a * a) * fast["Hb_inv"]


def apply_warp(warp: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3x3 warp to ``(N, 2)`` points."""
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    W = np.asarray(warp, dtype=np.float64)
    q = p @ W[:2, :2].T + W[:2, 2]
    if W[2, 0] == 0.0 and W[2, 1] == 0.0 and W[2, 2] == 1.0:  # affine: no division
        return q
    return q / (p @ W[2, :2] + W[2, 2])[:, None]


def warp_from_corners(tpl: TagTemplate, corners_px: np.ndarray, model: str) -> np.ndarray:
    """Initial warp (template crop -> image) that maps the reference corners to ``corners_px``."""
    import cv2

    src = (tpl.corners + tpl.origin).astype(np.float64)
    dst = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    O = np.array([[1.0, 0.0, tpl.origin[0]], [0.0, 1.0, tpl.origin[1]], [0.0, 0.0, 1.0]])
    if model == "translation":
        M = np.eye(3)
        M[:2, 2] = (dst - src).mean(axis=0)
    elif model == "affine":
        X = np.c_[src, np.ones(4)]
        M = np.eye(3)
        M[:2] = np.linalg.lstsq(X, dst, rcond=None)[0].T
    else:
        M = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
        M = np.asarray(M, dtype=np.float64)
    return M @ O
