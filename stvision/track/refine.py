"""Sub-pixel refinement of a square tag's outer border by edge fits.

Method
------
For each of the four edges of the tag's outer black border (white outside, black inside):

1. Sample ``n_rows`` intensity profiles across the edge (bilinear, step 0.5 px, half-width
   ``W`` below one border cell, away from the corners so the neighbouring edge does not
   enter), along the edge's normal in the (distorted) image.
2. Locate the edge on each profile by the *area* method: with the dark and light levels
   ``I_d, I_l`` of the edge (medians of the profile ends), the normalised profile
   ``f = (I - I_d) / (I_l - I_d)`` integrates to ``W - r0`` over ``[-W, W]`` for a step at
   ``r0``, for *any* blur kernel symmetric about its centre (blur preserves area). The
   window is re-centred on the estimate and the estimate repeated, which removes the
   truncation bias of a window that clips the blurred edge.
3. Map the edge points to undistorted pixels (camera model, exact iterated undistortion)
   so that edges are straight lines, fit a line per edge (least squares of the normal
   offset with one 3-sigma rejection pass), and intersect adjacent lines: the corners.
   Without a camera the lines are fitted in image coordinates.
4. The centre is the intersection of the diagonals (the projective image of the square's
   centre), distorted back to image coordinates. Its covariance is propagated from the
   line fits (each line's offset and slope variances from its residual scatter).

Only families whose one-cell black border is the tag's outer edge, with white paper around
(:attr:`stvision.tags.TagFamily.outer_border`), have such edges; callers keep the detector's
corners for the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stvision.camera import CameraModel

__all__ = ["RefineResult", "refine_tag", "undistorted_to_image"]

_STEP_PX = 0.5


@dataclass(frozen=True)
class RefineResult:
    """Refined tag geometry (image coordinates, OpenCV convention).

    Attributes
    ----------
    corners_px : ndarray
        ``(4, 2)`` corners TL, TR, BR, BL (distorted image coordinates).
    center_px : ndarray
        ``(2,)`` image of the tag centre.
    cov_px2 : ndarray
        ``(2, 2)`` covariance of the centre (px^2).
    residual_px : float
        RMS residual of the edge points about their lines (px).
    n_points : int
        Edge points used (over the four edges).
    """

    corners_px: np.ndarray
    center_px: np.ndarray
    cov_px2: np.ndarray
    residual_px: float
    n_points: int


def _to_undist(camera: CameraModel | None, uv: np.ndarray) -> np.ndarray:
    if camera is None or camera.dist.size == 0 or not np.any(camera.dist):
        return uv
    return camera.undistort_px(uv)


def undistorted_to_image(camera: CameraModel | None, uv_u: np.ndarray) -> np.ndarray:
    """Undistorted pixels (same camera matrix) back to distorted image pixels."""
    if camera is None or camera.dist.size == 0 or not np.any(camera.dist):
        return uv_u
    K = camera.K
    yn = (uv_u[:, 1] - K[1, 2]) / K[1, 1]
    xn = (uv_u[:, 0] - K[0, 2] - K[0, 1] * yn) / K[0, 0]
    return camera.distort(np.stack([xn, yn], axis=1))


def refine_tag(
    gray: np.ndarray,
    corners_px: np.ndarray,
    cells: int = 8,
    camera: CameraModel | None = None,
    *,
    iterations: int = 2,
    min_contrast: float = 20.0,
    row_density: float = 1.0,
    rows_max: int = 64,
) -> RefineResult | None:
    """Refine a tag's four outer corners by edge fits (see module docstring).

    Parameters
    ----------
    gray : ndarray
        Full ``uint8`` grey image.
    corners_px : ndarray
        ``(4, 2)`` initial corners TL, TR, BR, BL (image order, clockwise on screen).
    cells : int
        Cells across the black border (8 for tag36h11).
    camera : CameraModel, optional
        Used to straighten edges (fit in undistorted pixels).
    iterations : int
        Profile passes (each re-centres the profiles on the previous lines).
    min_contrast : float
        Minimum light-dark contrast (grey levels) of a profile to be used.

    Returns
    -------
    RefineResult or None
        None when an edge has too few usable profiles (occlusion, out of image, low
        contrast) or the result is inconsistent with the initial corners.
    """
    c0 = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    if not np.all(np.isfinite(c0)):
        return None
    lengths = np.linalg.norm(np.roll(c0, -1, axis=0) - c0, axis=1)
    L = float(lengths.mean())
    if L < 12:
        return None
    cell = L / cells
    W = float(np.clip(0.45 * cell, 1.5, 4.0))
    r = np.arange(-W, W + 1e-9, _STEP_PX)
    margin = W + 2.0
    n_rows = int(max(6, min(rows_max, row_density * (L - 2 * margin))))
    t = np.linspace(margin / L, 1 - margin / L, n_rows)
    corners = c0
    cu = _to_undist(camera, corners)
    for _ in range(max(1, iterations)):
        found = _edge_points(gray, corners, cu, camera, t, r, W, min_contrast)
        if found is None:
            return None
        lines = _fit_lines(*found, cu)
        if lines is None:
            return None
        new_u = lines.corners()
        new = undistorted_to_image(camera, new_u)
        if not np.all(np.isfinite(new)) or np.max(np.abs(new - c0)) > max(0.3 * cell, 1.5):
            return None
        corners, cu = new, new_u
    cen, cov = lines.centre_and_covariance(cu, camera)
    nw = lines.weights.sum(axis=1)
    resid = float(np.sqrt(np.sum(lines.sig2 * nw) / nw.sum()))
    return RefineResult(corners, cen, cov, resid, int(nw.sum()))


_NXT = [1, 2, 3, 0]  # corner k's edge runs from corner k to corner k + 1
_PRV = [3, 0, 1, 2]


def _edge_points(
    gray: np.ndarray,
    corners: np.ndarray,
    cu: np.ndarray,
    camera: CameraModel | None,
    t: np.ndarray,
    r: np.ndarray,
    W: float,
    min_contrast: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Edge points of the four edges, in undistorted pixels, by the area method.

    Profiles of offsets ``r`` (half-width ``W``) across each edge at fractions ``t`` along
    it; returns ``(points (4, n_rows, 2), usable (4, n_rows) bool)`` or None when a profile
    leaves the image, an edge's contrast is below ``min_contrast`` or too few are usable.
    """
    import cv2

    h, w = gray.shape
    n_rows, nr = t.size, r.size
    # profile rows along the current edges; with a camera the row base points follow
    # the curved (distorted) image of the straight undistorted edge
    a_u, b_u = cu, cu[_NXT]
    base_u = a_u[:, None, :] + (b_u - a_u)[:, None, :] * t[None, :, None]
    if camera is not None:
        base = undistorted_to_image(camera, base_u.reshape(-1, 2)).reshape(4, n_rows, 2)
    else:
        base = base_u
    d = corners[_NXT] - corners
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n_out = np.stack([d[:, 1], -d[:, 0]], axis=1)  # outward normal (clockwise order)
    px = base[:, :, 0:1] + n_out[:, None, 0:1] * r
    py = base[:, :, 1:2] + n_out[:, None, 1:2] * r
    if px.min() < 0 or py.min() < 0 or px.max() > w - 1 or py.max() > h - 1:
        return None
    prof = cv2.remap(
        gray,
        px.reshape(4 * n_rows, nr).astype(np.float32),
        py.reshape(4 * n_rows, nr).astype(np.float32),
        cv2.INTER_LINEAR,
    ).astype(np.float64)
    prof = prof.reshape(4, n_rows, nr)
    lo_row = 0.5 * (prof[:, :, 0] + prof[:, :, 1])
    hi_row = 0.5 * (prof[:, :, -1] + prof[:, :, -2])
    lo = np.median(lo_row, axis=1)  # dark level per edge
    hi = np.median(hi_row, axis=1)  # light level per edge
    contrast = hi - lo
    if contrast.min() < min_contrast:
        return None
    area = _STEP_PX * (prof.sum(axis=2) - 0.5 * (prof[:, :, 0] + prof[:, :, -1]))
    area = (area - lo[:, None] * (2 * W)) / contrast[:, None]
    r0 = W - area  # (4, n_rows) edge offset along the outward normal
    ok = (np.abs(r0) < W - 0.25) & (hi_row - lo_row > 0.5 * contrast[:, None])
    if ok.sum(axis=1).min() < max(4, n_rows // 3):
        return None
    edge = base + n_out[:, None, :] * r0[:, :, None]
    return _to_undist(camera, edge.reshape(-1, 2)).reshape(4, n_rows, 2), ok


@dataclass(frozen=True)
class _EdgeLines:
    """Least-squares lines of the four edges, ``nrm . p = c_line`` (undistorted pixels).

    Per edge ``k``: unit tangent ``tk`` of the edge's local frame, mean position ``sbar``
    along it, ``ss`` the spread of the points about it, ``sig2`` the residual variance and
    ``weights`` (4, n_rows) the points kept.
    """

    nrm: np.ndarray
    c_line: np.ndarray
    tk: np.ndarray
    sbar: np.ndarray
    ss: np.ndarray
    sig2: np.ndarray
    weights: np.ndarray

    def corner_system(self) -> np.ndarray:
        """``(4, 2, 2)``: corner ``k`` solves lines ``k - 1`` and ``k``."""
        return np.stack([self.nrm[_PRV], self.nrm], axis=1)

    def corners(self) -> np.ndarray:
        """The four corners (undistorted pixels): adjacent lines intersected."""
        M = self.corner_system()
        rhs = np.stack([self.c_line[_PRV], self.c_line], axis=1)[..., None]
        return np.linalg.solve(M, rhs)[..., 0]

    def centre_and_covariance(
        self, cu: np.ndarray, camera: CameraModel | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Image of the centre (the diagonals of the corners ``cu`` intersected) and its
        covariance from the lines' offset and slope variances."""
        p0, p1, p2, p3 = cu
        d1, d2 = p2 - p0, p3 - p1
        A = np.array([[d1[0], -d2[0]], [d1[1], -d2[1]]])
        lam = np.linalg.solve(A, p1 - p0)
        cen_u = p0 + lam[0] * d1
        cen = undistorted_to_image(camera, cen_u[None, :])[0]
        # corner k moves with the normal offsets of lines k-1 and k at the corner;
        # line j's offset there has variance sig2/n + (s_c - sbar)^2 sig2/ss
        nw = self.weights.sum(axis=1)
        var_a = self.sig2 / nw
        var_b = self.sig2 / self.ss
        Minv = np.linalg.inv(self.corner_system())  # columns: (delta line k-1, delta line k)
        J = np.zeros((2, 8))
        for k in range(4):
            for col, j in enumerate((_PRV[k], k)):
                s_c = float(cu[k] @ self.tk[j]) - self.sbar[j]
                J[:, 2 * j] += 0.25 * Minv[k][:, col]
                J[:, 2 * j + 1] += 0.25 * Minv[k][:, col] * s_c
        var = np.empty(8)
        var[0::2] = var_a
        var[1::2] = var_b
        return cen, (J * var) @ J.T


def _fit_lines(q: np.ndarray, ok: np.ndarray, cu: np.ndarray) -> _EdgeLines | None:
    """Fit a line to each edge's points ``q`` (usable: ``ok``) in the frame of the current
    edges ``cu``, with one 3-sigma rejection pass (None: fewer than 4 points left)."""
    tk = cu[_NXT] - cu
    tk /= np.linalg.norm(tk, axis=1, keepdims=True)
    nk = np.stack([tk[:, 1], -tk[:, 0]], axis=1)
    s = np.einsum("krc,kc->kr", q, tk)
    off = np.einsum("krc,kc->kr", q, nk)
    wgt = ok.astype(np.float64)
    for _rej in range(2):
        nw = wgt.sum(axis=1)
        sbar = (wgt * s).sum(axis=1) / nw
        ds = s - sbar[:, None]
        obar = (wgt * off).sum(axis=1) / nw
        ss = (wgt * ds * ds).sum(axis=1)
        slope = (wgt * ds * (off - obar[:, None])).sum(axis=1) / ss
        e = off - obar[:, None] - slope[:, None] * ds
        sig2 = (wgt * e * e).sum(axis=1) / np.maximum(nw - 2, 1)
        if _rej == 0:
            keep = np.abs(e) <= 3.0 * np.sqrt(sig2)[:, None] + 1e-9
            wgt = wgt * keep
            if wgt.sum(axis=1).min() < 4:
                return None
    # line k: off = obar + slope (s - sbar)  ->  n . p = c
    nrm = nk - slope[:, None] * tk
    scale = np.linalg.norm(nrm, axis=1)
    nrm /= scale[:, None]
    c_line = (obar - slope * sbar) / scale
    return _EdgeLines(nrm, c_line, tk, sbar, ss, sig2, wgt)
