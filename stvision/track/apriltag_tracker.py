"""AprilTag targets: full-frame detection to acquire, region-of-interest detection to track.

- The first frame, and any frame where a tag is lost, runs one full-frame detection
  (``decimate`` 2 and a light blur by default); every other frame detects each tag only in
  a small window around its constant-velocity prediction, so the per-frame cost does not
  grow with the image size.
- Each detection is refined by edge fits of the outer border (:mod:`stvision.track.refine`)
  and reported as one centre with a covariance propagated from the fits.
- Identity and geometry checks: the tag ID must match, a second detection of the same ID
  is disambiguated by distance to the prediction, and a detection whose size differs by
  more than a factor 1.6 from the tag's previous size is rejected.

Boundary with the ``apriltag`` binding (apriltag-python 3.4.5), converted once in
:func:`corners_from_detection`: its corners have the pixel *corner* as origin (subtract
0.5 px for OpenCV's convention) and their order does not follow its key name
(``lb-rb-rt-lt``); we sort them by image geometry into TL, TR, BR, BL as seen. Also, with
``decimate=1`` and ``blur != 0`` the binding blurs the caller's array *in place*: we always
pass it a private copy in that case.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from stvision.camera import CameraModel
from stvision.records import Frame, Observation
from stvision.targets import Target
from stvision.track._common import MotionPredictor, invalid_observation, to_gray
from stvision.track.refine import border_cells, refine_tag

__all__ = ["AprilTagTracker", "corners_from_detection", "sort_corners_image_order"]

log = logging.getLogger(__name__)

#: Corner standard deviation assumed for unrefined detector corners (px), see PITFALLS.md.
DETECTOR_CORNER_SIGMA_PX = 0.05


def sort_corners_image_order(corners: np.ndarray) -> np.ndarray:
    """Order four quadrilateral corners TL, TR, BR, BL as seen in the image.

    The cycle is made clockwise on screen (image y down) and started at the corner from
    which the edge that points most nearly toward image-right leaves (the top edge).

    Parameters
    ----------
    corners : ndarray
        ``(4, 2)`` corners in cyclic order (either direction).

    Returns
    -------
    ndarray
        ``(4, 2)`` corners TL, TR, BR, BL.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    x, y = c[:, 0], c[:, 1]
    area2 = np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)  # > 0: clockwise on screen
    if area2 < 0:
        c = c[::-1]
    d = np.roll(c, -1, axis=0) - c
    cosx = d[:, 0] / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    k = int(np.argmax(cosx + 1e-9 * np.arange(4)[::-1]))  # ties: first corner wins
    return np.roll(c, -k, axis=0)


def corners_from_detection(det: dict, offset_xy: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Corners of one apriltag-python detection in OpenCV convention and image order.

    Parameters
    ----------
    det : dict
        A detection from ``apriltag.apriltag.detect`` (key ``'lb-rb-rt-lt'``).
    offset_xy : (float, float)
        Origin of the detected sub-image in the full image (x, y).

    Returns
    -------
    ndarray
        ``(4, 2)`` corners TL, TR, BR, BL, pixel centres at integers.
    """
    raw = np.asarray(det["lb-rb-rt-lt"], dtype=np.float64).reshape(4, 2)
    c = raw - 0.5 + np.asarray(offset_xy, dtype=np.float64)
    return sort_corners_image_order(c)


def _edge_px(corners: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1).mean())


@dataclass
class _TagState:
    target: Target
    predictor: MotionPredictor = field(default_factory=MotionPredictor)
    corners: np.ndarray | None = None  # last valid corners (image order)
    lost: bool = True

    def reset(self) -> None:
        self.predictor.reset()
        self.corners = None
        self.lost = True


class AprilTagTracker:
    """Track the tag targets of a targets file (see module docstring).

    Parameters
    ----------
    targets : sequence of Target
        The tag targets (``kind == "tag"``) to track.
    family : str
        AprilTag family.
    camera : CameraModel, optional
        Used by the refinement to straighten edges.
    refine : bool
        Refine corners by edge fits (default True).
    decimate, blur : float
        Full-frame detector settings.
    roi_margin : float
        ROI margin around the predicted tag, as a fraction of its edge.
    min_roi_margin_px : float
        Minimum ROI margin in pixels.
    reacquire_every : int
        While a tag is lost, run the full-frame detection every this many frames.
    threads : int
        Detector threads.
    """

    def __init__(
        self,
        targets: list[Target] | tuple[Target, ...],
        family: str = "tag36h11",
        camera: CameraModel | None = None,
        *,
        refine: bool = True,
        decimate: float = 2.0,
        blur: float = 0.8,
        roi_margin: float = 0.6,
        min_roi_margin_px: float = 12.0,
        reacquire_every: int = 1,
        threads: int = 1,
    ) -> None:
        import apriltag

        self.family = family
        self.camera = camera
        self.refine = refine
        self.cells = border_cells(family) if refine else None
        self.roi_margin = roi_margin
        self.min_roi_margin_px = min_roi_margin_px
        self.reacquire_every = max(1, int(reacquire_every))
        self.blur = blur
        self._full = apriltag.apriltag(
            family, threads=threads, maxhamming=1, decimate=decimate, blur=blur, refine_edges=True
        )
        self._full_decimate = decimate
        self._roi_det = {
            1.0: apriltag.apriltag(
                family, threads=1, maxhamming=1, decimate=1.0, blur=blur, refine_edges=True
            ),
            2.0: apriltag.apriltag(
                family, threads=1, maxhamming=1, decimate=2.0, blur=blur, refine_edges=True
            ),
        }
        self.states = [_TagState(t) for t in targets]
        self._by_id = {t.tag_id: i for i, t in enumerate(targets)}
        self._since_full = 10**9
        self.n_full = 0  # full-frame detections run (diagnostics)

    # ------------------------------------------------------------------ detection
    def _detect(self, det, img: np.ndarray, decimate: float) -> list[dict]:
        if decimate == 1.0 and self.blur != 0.0:
            img = img.copy()  # the binding blurs its input in place in this configuration
        else:
            img = np.ascontiguousarray(img)
        return list(det.detect(img))

    def _full_frame(self, gray: np.ndarray) -> dict[int, list[np.ndarray | dict]]:
        self.n_full += 1
        found: dict[int, list] = {}
        for d in self._detect(self._full, gray, self._full_decimate):
            if d["id"] in self._by_id:
                found.setdefault(int(d["id"]), []).append(d)
        return found

    def _roi_detect(self, gray: np.ndarray, st: _TagState, frame: int) -> tuple | None:
        assert st.corners is not None
        pred = st.corners + st.predictor.step(frame)
        L = _edge_px(st.corners)
        m = max(self.roi_margin * L, self.min_roi_margin_px) + 0.5 * float(
            np.abs(st.predictor.velocity).max()
        )
        h, w = gray.shape
        x0 = int(max(0, np.floor(pred[:, 0].min() - m)))
        y0 = int(max(0, np.floor(pred[:, 1].min() - m)))
        x1 = int(min(w, np.ceil(pred[:, 0].max() + m) + 1))
        y1 = int(min(h, np.ceil(pred[:, 1].max() + m) + 1))
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        dec = 2.0 if L >= 60 else 1.0
        dets = [
            d
            for d in self._detect(self._roi_det[dec], gray[y0:y1, x0:x1], dec)
            if d["id"] == st.target.tag_id
        ]
        return self._choose(dets, st, frame, (x0, y0))

    def _choose(self, dets: list[dict], st: _TagState, frame: int, off=(0.0, 0.0)) -> tuple | None:
        best = None
        pred_c = None
        if st.corners is not None:
            pred_c = st.corners.mean(axis=0) + st.predictor.step(frame)
        for d in dets:
            c = corners_from_detection(d, off)
            if st.corners is not None and not st.lost:
                ratio = _edge_px(c) / max(_edge_px(st.corners), 1e-9)
                if not 1 / 1.6 < ratio < 1.6:
                    continue
            dist = 0.0 if pred_c is None else float(np.linalg.norm(c.mean(axis=0) - pred_c))
            if best is None or dist < best[0]:
                best = (dist, c, d)
        return None if best is None else (best[1], best[2])

    # ------------------------------------------------------------------ observation
    def _observe(self, gray, frame: Frame, st: _TagState, corners, det) -> Observation:
        quality = float(det.get("margin", np.nan))
        res = None
        if self.cells is not None:
            res = refine_tag(gray, corners, self.cells, self.camera)
        if res is not None:
            corners_out, centre, cov = res.corners_px, res.center_px, res.cov_px2
            # floor: model error of the edge fits (bit-pattern leakage, interpolation)
            cov = cov + np.eye(2) * (0.002**2)
        else:
            corners_out = corners
            centre = _diag_centre(corners)
            cov = np.eye(2) * (DETECTOR_CORNER_SIGMA_PX**2 / 4)
        st.corners = corners_out
        st.lost = False
        st.predictor.update(frame.index, centre)
        return Observation(
            frame.index,
            frame.t_s,
            st.target.name,
            float(centre[0]),
            float(centre[1]),
            cov,
            corners_out.copy(),
            quality,
            True,
        )

    def track_gray(self, gray: np.ndarray, frame: Frame) -> list[Observation]:
        """Track on an already converted grey image (see :meth:`track`)."""
        results: list[tuple | None] = [None] * len(self.states)
        need_full = False
        for i, st in enumerate(self.states):
            if st.lost or st.corners is None:
                need_full = True
                continue
            results[i] = self._roi_detect(gray, st, frame.index)
            if results[i] is None:
                st.lost = True
                need_full = True
        self._since_full += 1
        if need_full and self._since_full >= self.reacquire_every:
            self._since_full = 0
            found = self._full_frame(gray)
            for i, st in enumerate(self.states):
                if results[i] is None and st.target.tag_id in found:
                    results[i] = self._choose(found[st.target.tag_id], st, frame.index)
        out = []
        for st, r in zip(self.states, results, strict=True):
            if r is None:
                st.lost = True
                out.append(invalid_observation(frame.index, frame.t_s, st.target.name))
            else:
                out.append(self._observe(gray, frame, st, r[0], r[1]))
        return out

    def track(self, frame: Frame) -> list[Observation]:
        """One observation per tag target, in the order given at construction."""
        return self.track_gray(to_gray(frame.image), frame)

    def reset(self) -> None:
        for st in self.states:
            st.reset()
        self._since_full = 10**9


def _diag_centre(c: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals of a quadrilateral (image of a square's centre)."""
    p0, p1, p2, p3 = c
    d1, d2 = p2 - p0, p3 - p1
    A = np.array([[d1[0], -d2[0]], [d1[1], -d2[1]]])
    try:
        lam = np.linalg.solve(A, p1 - p0)
    except np.linalg.LinAlgError:
        return c.mean(axis=0)
    return p0 + lam[0] * d1
