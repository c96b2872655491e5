"""Which directions a template or dot target constrains (the aperture problem), and how to
track a target along one image axis only.

A patch whose intensity varies in one direction only (an edge, a band) fixes its position
across that direction and not along it: a correlation tracker slides along the edge and
reports a point that is not the one it started on. Two measurements tell:

- at set-up, the *structure tensor* of the (pre-filtered) patch,
  ``T = sum [gx^2, gx gy; gx gy, gy^2]``: the ratio of its eigenvalues ``l_min / l_max``
  is the squared ratio of the position information along the weak and the strong direction
  (the Cramer-Rao bound of a translation is ``sigma_n^2 T^-1``). :func:`aperture` measures
  it; :func:`check_axes` refuses a target below :data:`MIN_RATIO` unless the targets file
  says which axis alone to track (``axes: [y]`` or ``[x]``);
- during tracking, the *correlation surface* around its peak: the principal curvatures of
  the ZNCC surface (:func:`peak_flatness`), which for small shifts are the template's
  structure tensor again; a match whose surface is flat in one direction has slid along an
  edge (flagged by the tracker).

:func:`track_axis` tracks a one-axis target: ZNCC along that axis only (the other
coordinate fixed at its set-up value), then a one-dimensional Gauss-Newton refinement
(Lucas-Kanade in one parameter, on Gaussian pre-filtered images, with a gain and offset).

References
----------
Lucas, B. D. and Kanade, T. (1981). An iterative image registration technique with an
application to stereo vision. IJCAI.
Shi, J. and Tomasi, C. (1994). Good features to track. CVPR.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stvision.errors import ConfigError

__all__ = [
    "MIN_RATIO",
    "AXIS_TOLERANCE_DEG",
    "Aperture",
    "aperture",
    "check_axes",
    "peak_flatness",
    "track_axis",
    "MIN_INSIDE",
]

#: a target whose structure-tensor eigenvalue ratio is below this constrains one direction
#: only (the weak direction's position error > 4.5x the strong one's). Measured: bands of a
#: real beam recording 0.0001-0.004; the dots of a real building recording >= 0.5
MIN_RATIO = 0.05
#: a one-axis target's constrained direction must be within this of its declared axis
AXIS_TOLERANCE_DEG = 30.0
_PREFILTER = 5  # Gaussian pre-filter (px), as the template ECC's
#: a template is used down to this fraction of it inside the image (rows or area)
MIN_INSIDE = 0.5


@dataclass(frozen=True)
class Aperture:
    """What a patch constrains.

    Attributes
    ----------
    ratio : float
        ``l_min / l_max`` of the structure tensor (1: a corner or dot, 0: a straight edge).
    strong : ndarray
        ``(2,)`` unit vector (x, y) of the best-constrained direction.
    """

    ratio: float
    strong: np.ndarray

    @property
    def one_direction(self) -> bool:
        return not self.ratio >= MIN_RATIO

    def axis(self) -> str | None:
        """``"x"`` or ``"y"`` if the constrained direction is within
        :data:`AXIS_TOLERANCE_DEG` of that image axis, else None."""
        c = np.cos(np.deg2rad(AXIS_TOLERANCE_DEG))
        if abs(self.strong[1]) >= c:
            return "y"
        if abs(self.strong[0]) >= c:
            return "x"
        return None


def aperture(patch: np.ndarray) -> Aperture:
    """Structure tensor of ``patch`` (grey, pre-filtered like the trackers) and its verdict."""
    import cv2

    p = cv2.GaussianBlur(np.asarray(patch, dtype=np.float32), (_PREFILTER, _PREFILTER), 0)
    gx = cv2.Sobel(p, cv2.CV_32F, 1, 0, ksize=1)[1:-1, 1:-1] * 0.5
    gy = cv2.Sobel(p, cv2.CV_32F, 0, 1, ksize=1)[1:-1, 1:-1] * 0.5
    T = np.array(
        [[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]], np.float64
    )
    ev, vec = np.linalg.eigh(T)
    if not ev[1] > 0:
        return Aperture(0.0, np.array([0.0, 1.0]))
    return Aperture(float(max(ev[0], 0.0) / ev[1]), vec[:, 1])


def check_axes(name: str, axes: tuple[str, ...], ap: Aperture, source: str = "") -> None:
    """Refuse a target whose declared ``axes`` its patch cannot deliver.

    Raises
    ------
    ConfigError
        Both axes declared (the default) but the patch constrains one direction; or one axis
        declared that the patch does not constrain.
    """
    src = f"{source}: " if source else ""
    strong = f"({ap.strong[0]:.2f}, {ap.strong[1]:.2f})"
    if len(axes) == 2:
        if ap.one_direction:
            ax = ap.axis()
            hint = (
                f"add axes: [{ax}] to the target to track {ax} alone (the other left empty)"
                if ax
                else "choose a point with texture in both directions"
            )
            raise ConfigError(
                f"{src}target {name!r} constrains only one direction, {strong} (structure "
                f"tensor ratio {ap.ratio:.4f} < {MIN_RATIO}: an edge or band, along which a "
                f"tracker slides); {hint}"
            )
        return
    (want,) = axes
    if ap.one_direction and ap.axis() != want:
        raise ConfigError(
            f"{src}target {name!r} has axes: [{want}] but its patch constrains direction "
            f"{strong}, not {want}"
        )


def peak_flatness(m: np.ndarray, x: int, y: int) -> float:
    """``k_min / k_max`` of the principal curvatures of a correlation surface at its peak.

    From the 3x3 finite-difference Hessian at ``(x, y)``; NaN where the peak touches the
    surface's border (no neighbourhood) or the surface is not curved down there.
    """
    if not (0 < x < m.shape[1] - 1 and 0 < y < m.shape[0] - 1):
        return float("nan")
    dxx = m[y, x + 1] - 2 * m[y, x] + m[y, x - 1]
    dyy = m[y + 1, x] - 2 * m[y, x] + m[y - 1, x]
    dxy = 0.25 * (m[y + 1, x + 1] - m[y + 1, x - 1] - m[y - 1, x + 1] + m[y - 1, x - 1])
    k = np.linalg.eigvalsh(-np.array([[dxx, dxy], [dxy, dyy]], np.float64))
    if not k[1] > 0:
        return float("nan")
    return float(max(k[0], 0.0) / k[1])


def track_axis(
    gray: np.ndarray,
    template_blur: np.ndarray,
    tl_xy: tuple[int, int],
    axis: str,
    radius: int,
    *,
    iterations: int = 20,
) -> tuple[float, float, float] | None:
    """Position of a template along one image axis only.

    Parameters
    ----------
    gray : ndarray
        The frame (grey).
    template_blur : ndarray
        ``(th, tw)`` float32 template, Gaussian pre-filtered (size 5).
    tl_xy : (int, int)
        Predicted top-left pixel of the template in the frame; the coordinate across
        ``axis`` stays there.
    axis : {"x", "y"}
    radius : int
        Search half-width along ``axis`` (px).

    Returns
    -------
    (shift, zncc, variance) or None
        Sub-pixel shift of the template from ``tl_xy`` along ``axis`` (px), the ZNCC at the
        integer peak, and the shift's variance (px^2, from the residual); None when the
        window leaves the image or the peak is at the end of the search.
    """
    import cv2

    g = gray if axis == "y" else gray.T
    t = template_blur if axis == "y" else template_blur.T
    x0, y0 = (tl_xy[0], tl_xy[1]) if axis == "y" else (tl_xy[1], tl_xy[0])
    H, W = g.shape
    pad = 3  # rows beyond the search for the refinement's interpolation and gradient
    # near the image's ends: the template's rows without room for the search are left out
    # (a partial template, down to MIN_INSIDE of its rows)
    th0 = t.shape[0]
    need = max(MIN_INSIDE * th0, 6)
    for r in range(int(radius), 1, -1):  # a shorter search before a smaller template
        cut_a = max(0, r + pad - y0)
        cut_b = max(0, y0 + th0 + r + pad - H)
        if th0 - cut_a - cut_b >= need:
            radius = r
            break
    else:
        return None
    t = t[cut_a : th0 - cut_b]
    y0 += cut_a
    th, tw = t.shape
    ya, yb = y0 - radius - pad, y0 + th + radius + pad
    if x0 < 0 or x0 + tw > W or ya < 0 or yb > H:
        return None
    win = cv2.GaussianBlur(
        np.ascontiguousarray(g[ya:yb, x0 : x0 + tw], dtype=np.float32), (_PREFILTER, 1), 0
    )
    win = cv2.GaussianBlur(win, (1, _PREFILTER), 0)
    inner = win[pad:-pad]
    m = cv2.matchTemplate(inner, np.ascontiguousarray(t), cv2.TM_CCOEFF_NORMED)[:, 0]
    k = int(np.argmax(m))
    if k == 0 or k == m.size - 1:
        return None
    den = m[k - 1] - 2 * m[k] + m[k + 1]
    d = float(k - radius) + (
        0.0 if abs(den) < 1e-12 else float(np.clip(0.5 * (m[k - 1] - m[k + 1]) / den, -0.5, 0.5))
    )
    r = _gauss_newton_1d(win, t, radius + pad, d, iterations)
    if r is None or not abs(r[0] - (k - radius)) < 1.5:
        return None
    return r[0], float(m[k]), r[1]


def _gauss_newton_1d(
    win: np.ndarray, t: np.ndarray, row0: int, d: float, iterations: int
) -> tuple[float, float] | None:
    """One-parameter Gauss-Newton on ``win(y + row0 + d) ~ a t(y) + b``: ``(d, variance)``."""
    import cv2

    th, tw = t.shape
    ys = np.arange(th, dtype=np.float32)[:, None] + np.zeros((1, tw), np.float32)
    xs = np.zeros((th, 1), np.float32) + np.arange(tw, dtype=np.float32)[None, :]
    tv = t.astype(np.float64).ravel()
    A = np.stack([tv, np.ones_like(tv)], axis=1)
    var = float("nan")
    for _ in range(iterations):
        yy = ys + np.float32(row0 + d)
        I = cv2.remap(win, xs, yy, cv2.INTER_LINEAR).astype(np.float64).ravel()
        Ip = cv2.remap(win, xs, yy + 0.5, cv2.INTER_LINEAR).astype(np.float64).ravel()
        Im = cv2.remap(win, xs, yy - 0.5, cv2.INTER_LINEAR).astype(np.float64).ravel()
        gy = Ip - Im
        ab = np.linalg.lstsq(A, I, rcond=None)[0]
        r = I - A @ ab
        gg = float(gy @ gy)
        if gg <= 0:
            return None
        step = -float(gy @ r) / gg
        d += step
        var = float(r @ r) / max(r.size - 3, 1) / gg
        if abs(step) < 1e-5:
            break
    return d, var
