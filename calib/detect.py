"""Board corner detection with sub-pixel refinement, and view quality checks.

- checkerboard: ``cv2.findChessboardCorners`` (fallback ``findChessboardCornersSB``), then
  ``cv2.cornerSubPix`` with a window per corner scaled to the corner spacing in the image (a
  fixed small window leaves ~0.08 px of error on blurred renders; the scaled one ~0.03 px) and
  bounded by the board's outer edge as measured in the image (outer squares cut short), see
  :mod:`calib.corners`; a corner the refinement moved too far is re-done with half the window,
  or dropped, and counted;
- charuco: ``cv2.aruco.CharucoDetector`` (partial views), corners re-refined like the
  checkerboard's;
- aprilgrid: the ``apriltag`` binding (partial views; corners shifted by -0.5 px to OpenCV's
  pixel convention at this boundary, order bottom-left, bottom-right, top-right, top-left as
  printed).

Every view gets a verdict: used, or skipped with the reason (no board, blurred, too few
corners). Blur is measured as the Gaussian sigma of the board's edges (px), from the ratio of
the grey-level contrast to the steepest gradient, in x and y separately (motion blur).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib import corners
from calib.boards import AprilGrid, Board, CharucoBoard, Checkerboard
from stvision.imaging import to_grey

__all__ = ["Detection", "Detector", "estimate_blur_px"]

log = logging.getLogger(__name__)

# blur of a perfectly sharp, pixel-integrated edge as seen by the estimator (Sobel + sampling)
_BLUR_FLOOR_PX = 0.77
#: a view whose refinement dropped more than this fraction of its corners is not used
MAX_DROPPED_FRACTION = 0.2


@dataclass
class Detection:
    """Corners found in one view.

    Attributes
    ----------
    name : str
        Image file name (or ``video.mp4#frame``).
    ids : ndarray
        ``(N,)`` board point ids.
    image_px : ndarray
        ``(N, 2)`` float64 pixel coordinates (OpenCV convention).
    object_mm : ndarray
        ``(N, 3)`` float64 board-frame points.
    size : (width, height)
    blur_px : float or None
        Estimated edge blur sigma.
    reason : str or None
        Why the view is not usable (None = usable).
    dropped_ids : ndarray
        Ids of corners found by the detector but dropped by the refinement (it moved them too
        far twice: another feature in the window).
    dropped_px : ndarray
        ``(M, 2)`` their detected positions.
    n_redone : int
        Corners whose refinement was re-done with half the window (and then kept).
    window_px : ndarray or None
        ``(N,)`` refinement half-window of each kept corner (px).
    """

    name: str
    ids: np.ndarray
    image_px: np.ndarray
    object_mm: np.ndarray
    size: tuple[int, int]
    blur_px: float | None = None
    reason: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    dropped_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    dropped_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    n_redone: int = 0
    window_px: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.reason is None

    @property
    def n(self) -> int:
        return int(self.ids.size)


def estimate_blur_px(gray: np.ndarray, roi: tuple[int, int, int, int] | None = None) -> float:
    """Estimate the Gaussian blur sigma (px) of the strongest edges in an image region.

    For an edge of contrast ``C`` blurred by a Gaussian of sigma ``s`` the steepest gradient is
    ``C / (s sqrt(2 pi))``. The estimate is computed for x and y gradients separately and the
    larger (blurrier) is returned, so motion blur along one axis is caught; a constant for the
    estimator's own spread (``~0.77`` px on a perfectly sharp pixel-integrated edge) is removed in
    quadrature.

    Parameters
    ----------
    gray : ndarray
        uint8 or float image.
    roi : (x, y, w, h), optional

    Returns
    -------
    float
        Blur sigma in px (inf if the region has no contrast).
    """
    import cv2

    if roi is not None:
        x, y, w, h = roi
        gray = gray[max(y, 0) : y + h, max(x, 0) : x + w]
    r = np.asarray(gray, dtype=np.float32)
    if r.size < 64 or min(r.shape) < 8:
        return float("inf")
    lo, hi = np.percentile(r, [5, 95])
    contrast = float(hi - lo)
    if contrast < 10:
        return float("inf")
    sig = []
    for dx, dy in ((1, 0), (0, 1)):
        g = np.abs(cv2.Sobel(r, cv2.CV_32F, dx, dy, ksize=3)) / 8.0
        gmax = float(np.percentile(g, 99.5))
        if gmax <= 0:
            return float("inf")
        sig.append(contrast / (np.sqrt(2 * np.pi) * gmax))
    s = max(sig)
    return float(np.sqrt(max(s * s - _BLUR_FLOOR_PX**2, 0.0)))


class Detector:
    """Detects one board's corners in images.

    Parameters
    ----------
    board : Board
    max_blur_px : float
        Views whose edge blur sigma exceeds this are skipped as blurred.
    min_corners : int, optional
        Fewest corners for a usable view (default: the board's own minimum).
    """

    def __init__(
        self, board: Board, max_blur_px: float = 2.5, min_corners: int | None = None
    ) -> None:
        self.board = board
        self.max_blur_px = float(max_blur_px)
        self.min_corners = int(min_corners if min_corners is not None else board.min_corners)
        self._ids_all, self._obj_all = board.object_points()
        self._charuco: Any = None
        self._april: Any = None
        self._april_decimate: float | None = None

    def detect(self, image: np.ndarray, name: str = "image") -> Detection:
        """Detect the board in one image (grey or BGR) and judge the view."""

        gray = to_grey(image)
        size = (int(gray.shape[1]), int(gray.shape[0]))
        refined: corners.Refined | None = None
        if isinstance(self.board, Checkerboard):
            ids, pts, refined = self._checkerboard(gray)
        elif isinstance(self.board, CharucoBoard):
            ids, pts, refined = self._charuco_detect(gray)
        elif isinstance(self.board, AprilGrid):
            ids, pts = self._aprilgrid(gray)
        else:  # pragma: no cover - all kinds handled
            raise TypeError(f"unsupported board {type(self.board).__name__}")
        n_found = int(ids.size)
        det = Detection(name, ids, pts, np.zeros((0, 3)), size)
        if refined is not None:
            good = refined.good
            det.dropped_ids, det.dropped_px = ids[~good], refined.start_px[~good]
            det.n_redone = refined.n_redone
            det.ids, det.image_px, det.window_px = ids[good], pts[good], refined.window_px[good]
            ids, pts = det.ids, det.image_px
        det.object_mm = self._obj_all[ids] if ids.size else np.zeros((0, 3))
        if ids.size == 0:
            blur = estimate_blur_px(gray)
            det.blur_px = blur
            det.reason = (
                f"no board found (image blurred, sigma {blur:.1f} px)"
                if np.isfinite(blur) and blur > self.max_blur_px
                else "no board found"
            )
            return det
        x0, y0 = np.floor(pts.min(axis=0)).astype(int)
        x1, y1 = np.ceil(pts.max(axis=0)).astype(int)
        det.blur_px = estimate_blur_px(gray, (x0, y0, x1 - x0 + 1, y1 - y0 + 1))
        if det.blur_px > self.max_blur_px:
            det.reason = f"blurred (edge sigma {det.blur_px:.1f} px > {self.max_blur_px:g})"
        elif n_found < self.min_corners or ids.size < 4:
            det.reason = f"too few corners ({ids.size} < {self.min_corners})"
        elif det.dropped_ids.size > MAX_DROPPED_FRACTION * n_found:
            det.reason = (
                f"corner refinement dropped {det.dropped_ids.size} of {n_found} corners "
                "(another feature in their windows: a bad detection or a cluttered board)"
            )
        elif isinstance(
            self.board, CharucoBoard
        ) and self.board.cv_board().checkCharucoCornersCollinear(
            ids.reshape(-1, 1).astype(np.int32)
        ):
            det.reason = f"corners collinear ({ids.size} in a line)"
        return det

    def _checkerboard(
        self, gray: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, corners.Refined | None]:
        import cv2

        board = self.board
        assert isinstance(board, Checkerboard)
        pattern = tuple(board.inner_corners)
        # detection on a reduced copy of large images (it is slow), refinement at full size
        scale = 1.0
        small = gray
        if max(gray.shape) > 1600:
            scale = 1600.0 / max(gray.shape)
            small = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, found = cv2.findChessboardCorners(small, pattern, flags=flags)
        if not ok:
            ok, found = cv2.findChessboardCornersSB(
                small, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
            )
        if not ok or found is None:
            return np.zeros(0, dtype=int), np.zeros((0, 2)), None
        pts = found.reshape(-1, 2).astype(np.float64)
        if scale != 1.0:
            pts = (pts + 0.5) / scale - 0.5
        win = corners.keepout_windows(
            self._obj_all[:, :2], pts, corners.grid_keepouts(board.square_mm)
        )
        extent = corners.outer_extent(gray, pts, pattern)
        win = np.minimum(win, corners.edge_windows(pts, pattern, extent))
        if extent:
            log.debug("outer squares reach %s squares past the outer corners", extent)
        refined = corners.refine(gray, pts, win, self._obj_all[:, :2], board.square_mm)
        return self._ids_all.copy(), refined.image_px, refined

    def _charuco_detect(
        self, gray: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, corners.Refined | None]:
        import cv2

        board = self.board
        assert isinstance(board, CharucoBoard)
        if self._charuco is None:
            params = cv2.aruco.CharucoParameters()
            params.tryRefineMarkers = True
            self._charuco = cv2.aruco.CharucoDetector(board.cv_board(), params)
        cc, ci, _, _ = self._charuco.detectBoard(gray)
        if ci is None or len(ci) == 0:
            return np.zeros(0, dtype=int), np.zeros((0, 2)), None
        ids = ci.ravel().astype(int)
        pts = cc.reshape(-1, 2).astype(np.float64)
        order = np.argsort(ids)
        ids, pts = ids[order], pts[order]
        # the window must stay clear of the markers' corners, (square - marker) / 2 diagonally
        # from each chessboard corner, and of the neighbouring corners
        g = 0.5 * (board.square_mm - board.marker_mm)
        keep = corners.grid_keepouts(board.square_mm) + [
            (sx * g, sy * g, 0.85) for sx in (-1, 1) for sy in (-1, 1)
        ]
        win = corners.keepout_windows(self._obj_all[ids, :2], pts, keep)
        refined = corners.refine(gray, pts, win, self._obj_all[ids, :2], board.square_mm)
        return ids, refined.image_px, refined

    def _aprilgrid(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import apriltag
        import cv2

        board = self.board
        assert isinstance(board, AprilGrid)
        decimate = 2.0 if max(gray.shape) > 1000 else 1.0
        if self._april is None or self._april_decimate != decimate:
            self._april = apriltag.apriltag(
                board.family,
                threads=1,
                maxhamming=1,
                decimate=decimate,
                blur=0.0,
                refine_edges=True,
            )
            self._april_decimate = decimate
        # Kalibr's corner squares touch every tag corner, which merges the tag's black border
        # with them and makes the quad fit fail on many views: also detect on a copy whose
        # black regions are eroded by one pixel (3x3 max filter), then refine each corner -
        # an X-junction between tag, gaps and corner square - with cornerSubPix at full size.
        ntags = board.tags[0] * board.tags[1]
        found: dict[int, np.ndarray] = {}
        for img in (gray, cv2.dilate(gray, np.ones((3, 3), np.uint8))):
            for d in self._april.detect(img):
                tid = int(d["id"])
                if tid < ntags and tid not in found and int(d["hamming"]) == 0:
                    found[tid] = np.asarray(d["lb-rb-rt-lt"], dtype=np.float64).reshape(4, 2)
        ids: list[int] = []
        pts: list[np.ndarray] = []
        for tid, raw in sorted(found.items()):
            c0 = raw - 0.5  # apriltag's pixel-corner origin -> OpenCV's pixel centres
            side = float(np.mean(np.linalg.norm(c0 - np.roll(c0, 1, axis=0), axis=1)))
            # clear of the tag's first data bits (one border cell, >= side / 8) and of the gap
            w = int(np.clip(round(0.1 * min(side, side * board.spacing * 8 / 2.5)), 2, 20))
            c = cv2.cornerSubPix(
                gray,
                np.ascontiguousarray(c0.reshape(-1, 1, 2), np.float32),
                (w, w),
                (-1, -1),
                (3, 100, 1e-4),
            ).reshape(4, 2)
            h_img, w_img = gray.shape
            if np.min([c0[:, 0], c0[:, 1], w_img - 1 - c0[:, 0], h_img - 1 - c0[:, 1]]) < w + 1:
                continue  # the refinement window would be clipped by the image border
            if np.max(np.linalg.norm(c - c0, axis=1)) > max(2.0, 0.5 * w):
                log.debug("tag %d: corner refinement moved too far, dropped", tid)
                continue
            ids += [4 * tid + k for k in range(4)]
            pts.append(c.astype(np.float64))
        if not ids:
            return np.zeros(0, dtype=int), np.zeros((0, 2))
        ida = np.asarray(ids)
        pta = np.vstack(pts)
        order = np.argsort(ida)
        return ida[order], pta[order]
