"""Sub-pixel refinement of board corners with windows that keep other features out.

``cv2.cornerSubPix`` solves for the point where the image gradients in a square window are
orthogonal to the vectors from it. Every edge inside the window that does not pass through the
corner pulls the answer toward itself, so each corner's window must stay clear of

- the neighbouring corners (and a ChArUco marker's corners): :func:`keepout_windows`, from the
  board's geometry mapped to the image through the local Jacobian of the board homography;
- the board's outer edge: the outer squares of a printed chessboard are often cut short (on
  OpenCV's own sample images to ~0.45 of a square), so the window of an outer corner must not
  reach the far edge of its outer black square. :func:`outer_extent` measures that edge in the
  image (the grey-level profile outward through each outer black square) and
  :func:`edge_windows` bounds the outer corners' windows by it;
- the image border (a clipped window biases the corner).

:func:`refine` then refines every corner and checks how far it moved: a corner that moved more
than :data:`MAX_MOVE_FRACTION` of its window (it converged to another feature, or was pulled by
one) is re-done with half the window from its detected position, and dropped if it moves too far
again. The counts are reported (:class:`Refined`).

References
----------
Förstner, W. and Gülch, E. (1987). A fast operator for detection and precise location of
distinct points, corners and centres of circular features. ISPRS Intercommission Workshop.
OpenCV ``cornerSubPix`` documentation.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

__all__ = [
    "MAX_MOVE_FRACTION",
    "OK",
    "REDONE",
    "DROPPED",
    "Refined",
    "keepout_windows",
    "grid_keepouts",
    "outer_extent",
    "edge_windows",
    "refine",
    "neighbour_predictions",
]

log = logging.getLogger(__name__)

#: a refinement that moves a corner by more than this fraction of its half-window (and more
#: than :data:`MIN_MOVE_PX`) is re-done with half the window, then dropped
MAX_MOVE_FRACTION = 0.35
#: moves up to this are always accepted (the detectors' own guesses are ~1 px off)
MIN_MOVE_PX = 1.5
#: smallest and largest half-window (px)
MIN_WINDOW_PX, MAX_WINDOW_PX = 2, 20
#: clearance (px) between a window and the board's outer edge (the edge's blur spreads its
#: gradient over ~2 sigma, sigma ~ 1 px)
EDGE_CLEARANCE_PX = 2.0

#: a corner farther than this (px; or 0.1 of the corner spacing, or 5x the median
#: disagreement) from where its neighbours put it is re-done from there (local homographies
#: of real views with strong distortion disagree with the corners by up to ~1.5 px)
NEIGHBOUR_MIN_PX = 2.5

OK, REDONE, DROPPED = 0, 1, 2


@dataclass(frozen=True)
class Refined:
    """Corners after :func:`refine`.

    Attributes
    ----------
    image_px : ndarray
        ``(N, 2)`` refined positions (the detected position where ``status == DROPPED``).
    start_px : ndarray
        ``(N, 2)`` detected positions the refinement started from.
    window_px : ndarray
        ``(N,)`` half-window finally used (px).
    status : ndarray
        ``(N,)`` :data:`OK`, :data:`REDONE` (re-done with half the window) or :data:`DROPPED`.
    """

    image_px: np.ndarray
    start_px: np.ndarray
    window_px: np.ndarray
    status: np.ndarray

    @property
    def good(self) -> np.ndarray:
        """Mask of the corners kept."""
        return self.status != DROPPED

    @property
    def n_redone(self) -> int:
        return int(np.sum(self.status == REDONE))

    @property
    def n_dropped(self) -> int:
        return int(np.sum(self.status == DROPPED))


def _homography(obj_xy: np.ndarray, pts: np.ndarray) -> np.ndarray | None:
    import cv2

    if obj_xy.shape[0] < 4:
        return None
    H, _ = cv2.findHomography(obj_xy.astype(np.float64), pts.astype(np.float64), 0)
    return H


def _jacobians(H: np.ndarray, obj_xy: np.ndarray) -> np.ndarray:
    """``(N, 2, 2)`` Jacobian of the homography at each board point."""
    n = obj_xy.shape[0]
    q = np.column_stack([obj_xy, np.ones(n)]) @ H.T
    w = q[:, 2:3]
    uv = q[:, :2] / w
    return (H[None, :2, :2] - uv[:, :, None] * H[None, 2:3, :2]) / w[:, :, None]


def _nn_fallback(pts: np.ndarray) -> np.ndarray:
    n = pts.shape[0]
    if n < 2:
        return np.full(n, 3.0)
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    return np.full(n, 0.4 * float(np.min(d)))


def keepout_windows(
    obj_xy: np.ndarray, pts: np.ndarray, keepouts: list[tuple[float, float, float]]
) -> np.ndarray:
    """Largest half-window per point that keeps other features out.

    Parameters
    ----------
    obj_xy : ndarray
        ``(N, 2)`` board-frame positions (mm).
    pts : ndarray
        ``(N, 2)`` image positions (px).
    keepouts : list of (dx_mm, dy_mm, factor)
        Board-frame offsets of features near each corner (neighbour corners, marker corners);
        each is mapped to the image through the local Jacobian of the board-to-image homography
        and the (square) window must stay within ``factor`` of its Chebyshev distance.

    Returns
    -------
    ndarray
        ``(N,)`` half-windows (px); 0.4 of the nearest-neighbour distance where no homography
        can be fitted.
    """
    fallback = _nn_fallback(pts)
    H = _homography(obj_xy, pts)
    if H is None:
        return fallback
    J = _jacobians(H, obj_xy)
    win = np.full(pts.shape[0], np.inf)
    for dx, dy, factor in keepouts:
        off = J @ np.array([dx, dy])
        win = np.minimum(win, factor * np.max(np.abs(off), axis=1))
    return np.where(np.isfinite(win) & (win > 0), np.minimum(win, 4 * fallback), fallback)


def grid_keepouts(step_mm: float, factor: float = 0.45) -> list[tuple[float, float, float]]:
    """The eight neighbours of a grid corner as keep-outs."""
    return [
        (step_mm * i, step_mm * j, factor)
        for i in (-1, 0, 1)
        for j in (-1, 0, 1)
        if (i, j) != (0, 0)
    ]


def _sample(gray: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear grey levels at ``(M, 2)`` image points (NaN outside the image)."""
    import cv2

    h, w = gray.shape[:2]
    u = uv[:, 0].astype(np.float32).reshape(1, -1)
    v = uv[:, 1].astype(np.float32).reshape(1, -1)
    val = cv2.remap(
        np.ascontiguousarray(gray, dtype=np.float32),
        u,
        v,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=np.nan,
    ).ravel()
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] <= h - 1)
    return np.where(inside, val, np.nan)


def _project(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    q = np.column_stack([xy, np.ones(xy.shape[0])]) @ H.T
    return q[:, :2] / q[:, 2:3]


#: outward direction (in grid units) and the grid coordinates of each side's outer squares
_SIDES = ("top", "bottom", "left", "right")


def _side_squares(side: str, cols: int, rows: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each outer square of ``side``: (centre of the adjacent inner square's edge midpoint,
    outward unit direction), in grid units (corner ``(i, j)`` at ``(i, j)``)."""
    out = []
    if side in ("top", "bottom"):
        j, d = (0, -1.0) if side == "top" else (rows - 1, 1.0)
        for i in range(cols - 1):
            out.append((np.array([i + 0.5, float(j)]), np.array([0.0, d])))
    else:
        i, d = (0, -1.0) if side == "left" else (cols - 1, 1.0)
        for j in range(rows - 1):
            out.append((np.array([float(i), j + 0.5]), np.array([d, 0.0])))
    return out


def outer_extent(
    gray: np.ndarray, pts: np.ndarray, inner_corners: tuple[int, int], reach: float = 1.5
) -> dict[str, float]:
    """How far the outer black squares of a chessboard reach past the outer corners.

    For every outer square that is black (the opposite of its inner neighbour), the grey
    level is sampled outward from the outer corners' line, through the square's middle, until
    it turns bright (the square's far edge: the board's margin or its physical edge).

    Parameters
    ----------
    gray : ndarray
        The image (grey).
    pts : ndarray
        ``(cols * rows, 2)`` detected corners in OpenCV's order (``j * cols + i``).
    inner_corners : (cols, rows)
    reach : float
        Farthest distance searched, in squares.

    Returns
    -------
    dict
        Side (``top``, ``bottom``, ``left``, ``right``: of the grid as numbered) -> median
        extent in squares (``reach`` when no edge was found within it); sides whose outer
        squares could not be sampled (outside the image) are missing.
    """
    cols, rows = inner_corners
    grid = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2)
    H = _homography(grid.astype(np.float64), pts)
    if H is None:
        return {}
    centres = np.array([[i + 0.5, j + 0.5] for j in range(rows - 1) for i in range(cols - 1)])
    vals = _sample(gray, _project(H, centres))
    vals = vals[np.isfinite(vals)]
    if vals.size < 2:
        return {}
    lo, hi = np.percentile(vals, [25, 75])
    if hi - lo < 20:  # no contrast between the squares: nothing to measure
        return {}
    mid = 0.5 * (lo + hi)
    t = np.linspace(0.05, reach, int(round(reach / 0.02)))
    out: dict[str, float] = {}
    for side in _SIDES:
        found = []
        for base, outward in _side_squares(side, cols, rows):
            inner = _sample(gray, _project(H, (base - 0.5 * outward)[None, :]))[0]
            if not np.isfinite(inner) or inner < mid:
                continue  # the inner square is black: its outer neighbour is white
            prof = _sample(gray, _project(H, base[None, :] + t[:, None] * outward[None, :]))
            if not np.all(prof[:5] < mid):
                continue  # not a dark start (occluded, or not sampled)
            bright = np.flatnonzero(~(prof < mid))  # NaN (outside the image) counts as the end
            if bright.size == 0:
                found.append(reach)
                continue
            k = int(bright[0])
            if not np.isfinite(prof[k]):
                continue  # the image ends before the square does
            # linear interpolation of the crossing
            frac = (mid - prof[k - 1]) / max(prof[k] - prof[k - 1], 1e-6)
            found.append(float(t[k - 1] + frac * (t[k] - t[k - 1])))
        if found:
            out[side] = float(np.median(found))
    return out


def edge_windows(
    pts: np.ndarray,
    inner_corners: tuple[int, int],
    extent: dict[str, float],
    clearance_px: float = EDGE_CLEARANCE_PX,
) -> np.ndarray:
    """Largest half-window of each corner that stays ``clearance_px`` inside the board's edge.

    The far edge of an outer square lies ``extent[side]`` squares outward of the outer
    corners' line; a square window of half-size ``w`` reaches ``w (|n_x| + |n_y|)`` along the
    edge's unit normal ``n``.

    Returns
    -------
    ndarray
        ``(N,)`` half-windows (inf for corners not on a measured side).
    """
    cols, rows = inner_corners
    grid = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2)
    win = np.full(pts.shape[0], np.inf)
    H = _homography(grid.astype(np.float64), pts)
    if H is None or not extent:
        return win
    J = _jacobians(H, grid.astype(np.float64))
    on = {
        "top": grid[:, 1] == 0,
        "bottom": grid[:, 1] == rows - 1,
        "left": grid[:, 0] == 0,
        "right": grid[:, 0] == cols - 1,
    }
    outward = {"top": (0, -1.0), "bottom": (0, 1.0), "left": (-1.0, 0), "right": (1.0, 0)}
    for side, e in extent.items():
        sel = on[side]
        o = np.asarray(outward[side], dtype=np.float64)
        along = J[sel] @ o[::-1]  # the side's direction in the image
        normal = np.column_stack([-along[:, 1], along[:, 0]])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        d_perp = np.abs(np.sum(normal * (J[sel] @ (e * o)), axis=1))
        reach = np.sum(np.abs(normal), axis=1)
        win[sel] = np.minimum(win[sel], (d_perp - clearance_px) / reach)
    return win


def _subpix(gray: np.ndarray, pts: np.ndarray, win: np.ndarray) -> np.ndarray:
    import cv2

    out = np.empty_like(pts, dtype=np.float64)
    for w in np.unique(win):
        sel = win == w
        c = np.ascontiguousarray(pts[sel].reshape(-1, 1, 2), dtype=np.float32)
        c = cv2.cornerSubPix(gray, c, (int(w), int(w)), (-1, -1), (3, 100, 1e-4))
        out[sel] = c.reshape(-1, 2)
    return out


def _allowed_move(win: np.ndarray) -> np.ndarray:
    return np.maximum(MIN_MOVE_PX, MAX_MOVE_FRACTION * win.astype(np.float64))


def refine(
    gray: np.ndarray,
    pts: np.ndarray,
    win_px: np.ndarray,
    obj_xy: np.ndarray | None = None,
    step_mm: float | None = None,
) -> Refined:
    """cornerSubPix with a per-point half-window, re-done or dropped where it went wrong.

    Two checks flag a corner: its refinement moved it more than :data:`MAX_MOVE_FRACTION` of
    its window (it converged to, or was pulled by, another feature; or the detector's guess
    was far off), or (with ``obj_xy`` and ``step_mm``) it disagrees with the position its
    neighbours predict (:func:`neighbour_predictions`; the SB detector's guess was seen 15 px
    off on a board whose outer squares are cut short). A flagged corner is re-done from its
    neighbours' prediction (full and half window) and from its detected position (half
    window); the candidate that moved least from its start and agrees with the neighbours is
    kept (:data:`REDONE`), else the corner is :data:`DROPPED`. Without neighbours, only the
    half window from the detected position is tried.

    Parameters
    ----------
    gray : ndarray
        The image (uint8 grey).
    pts : ndarray
        ``(N, 2)`` detected corners.
    win_px : ndarray
        ``(N,)`` largest half-window of each corner (e.g. the minimum of
        :func:`keepout_windows` and :func:`edge_windows`); clipped to 2..20 px and to the image
        border (a corner closer than 3 px to the border is dropped: no window fits).
    obj_xy : ndarray, optional
        ``(N, 2)`` board-frame positions (mm) of the corners, for the neighbour check.
    step_mm : float, optional
        The board's grid step (mm).

    Returns
    -------
    Refined
    """
    pts = np.asarray(pts, dtype=np.float64)
    h, w_img = gray.shape[:2]
    border = (
        np.floor(np.min(np.column_stack([pts, w_img - 1 - pts[:, 0], h - 1 - pts[:, 1]]), axis=1))
        - 1
    )
    win = np.floor(np.clip(np.nan_to_num(win_px, posinf=MAX_WINDOW_PX), 0, MAX_WINDOW_PX))
    win = np.maximum(np.minimum(win, border), MIN_WINDOW_PX).astype(int)
    status = np.where(border >= MIN_WINDOW_PX, OK, DROPPED).astype(np.int8)
    out = pts.copy()
    live = status == OK
    if np.any(live):
        out[live] = _subpix(gray, pts[live], win[live])
    flagged = live & (np.linalg.norm(out - pts, axis=1) > _allowed_move(win))
    pred = None
    thr = np.full(pts.shape[0], np.inf)
    if obj_xy is not None and step_mm is not None and pts.shape[0] >= 7:
        obj_xy = np.asarray(obj_xy, np.float64)
        flagged, thr = _neighbour_outliers(out, obj_xy, step_mm, flagged, status == DROPPED)
        pred = neighbour_predictions(obj_xy, out, step_mm, exclude=flagged | (status == DROPPED))
    for i in np.flatnonzero(flagged):
        _redo(gray, i, pts, out, win, status, pred, thr)
    if np.any(flagged):
        log.debug(
            "corner refinement: %d re-done, %d dropped",
            np.sum(status[flagged] == REDONE),
            np.sum(status[flagged] == DROPPED),
        )
    return Refined(out, pts, win.astype(np.float64), status)


def _redo(
    gray: np.ndarray,
    i: int,
    pts: np.ndarray,
    out: np.ndarray,
    win: np.ndarray,
    status: np.ndarray,
    pred: np.ndarray | None,
    thr: np.ndarray,
) -> None:
    """Re-do corner ``i`` (see :func:`refine`); updates ``out``, ``win``, ``status``."""
    half = max(int(win[i]) // 2, MIN_WINDOW_PX)
    has_pred = pred is not None and np.all(np.isfinite(pred[i]))
    # (start, window, whether the move from the start must pass the move rule)
    starts = [(pts[i], half, True)]
    if has_pred:
        assert pred is not None
        starts = [(pred[i], int(win[i]), False), (pred[i], half, False)] + starts
    best, best_dev, best_w = None, np.inf, int(win[i])
    for start, w, move_rule in starts:
        c = _subpix(gray, start[None, :], np.array([w]))[0]
        if move_rule and np.linalg.norm(c - start) > _allowed_move(np.array([w]))[0]:
            continue
        dev = float(np.linalg.norm(c - (pred[i] if has_pred else start)))  # type: ignore[index]
        if dev < best_dev:
            best, best_dev, best_w = c, dev, w
    if best is not None and best_dev <= thr[i]:
        out[i], win[i], status[i] = best, best_w, REDONE
    else:
        out[i], status[i] = pts[i], DROPPED


def _neighbour_outliers(
    out: np.ndarray, obj_xy: np.ndarray, step_mm: float, flagged: np.ndarray, dropped: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Add to ``flagged`` the corners that disagree with their neighbours, worst first (each
    left out of the others' predictions); returns the flags and each corner's threshold."""
    flagged = flagged.copy()
    spacing = _nn_spacing(out)
    most = max(1, out.shape[0] // 4)
    thr = np.maximum(NEIGHBOUR_MIN_PX, 0.1 * spacing)
    while (flagged | dropped).sum() < most:
        pred = neighbour_predictions(obj_xy, out, step_mm, exclude=flagged | dropped)
        dev = np.linalg.norm(pred - out, axis=1)
        dev[~np.isfinite(dev) | flagged | dropped] = -1.0
        typical = float(np.median(dev[dev >= 0])) if np.any(dev >= 0) else 0.0
        thr = np.maximum(np.maximum(NEIGHBOUR_MIN_PX, 0.1 * spacing), 5 * typical)
        worst = int(np.argmax(dev - thr))
        if dev[worst] <= thr[worst]:
            break
        flagged[worst] = True
    return flagged, thr


def _nn_spacing(pts: np.ndarray) -> np.ndarray:
    """Distance of each point to its nearest neighbour (px)."""
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    return np.min(d, axis=1)


def neighbour_predictions(
    obj_xy: np.ndarray, pts: np.ndarray, step_mm: float, exclude: np.ndarray | None = None
) -> np.ndarray:
    """Each corner's position predicted from its neighbours alone.

    A homography is fitted to the corners within two grid steps (Chebyshev, board frame) of
    each corner, the corner itself and those in ``exclude`` left out, and evaluated at the
    corner (lens distortion is smooth over such a patch). NaN where fewer than 6 neighbours.
    """
    import cv2

    n = pts.shape[0]
    out = np.full((n, 2), np.nan)
    use = np.ones(n, dtype=bool) if exclude is None else ~exclude
    cheb = np.max(np.abs(obj_xy[:, None, :] - obj_xy[None, :, :]), axis=2) / step_mm
    for i in range(n):
        nb = (cheb[i] <= 2.01) & use
        nb[i] = False
        if nb.sum() < 6:
            continue
        H, _ = cv2.findHomography(obj_xy[nb].astype(np.float64), pts[nb].astype(np.float64), 0)
        if H is not None:
            out[i] = _project(H, obj_xy[i : i + 1])[0]
    return out
