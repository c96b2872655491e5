"""AprilTag detection for the tag tracker: full-frame acquisition in two passes, detection in
a window, and full-resolution corners for small tags.

Boundary with the ``apriltag`` binding (apriltag-python 3.4.5), converted once in
:func:`corners_from_detection`: its corners have the pixel *corner* as origin (subtract
0.5 px for OpenCV's convention) and their order does not follow its key name
(``lb-rb-rt-lt``); :func:`stvision.geometry.order_corners` sorts them by image geometry into
TL, TR, BR, BL as seen. With ``decimate=1`` and ``blur != 0`` the binding blurs the caller's
array *in place*: :meth:`TagDetector.detect` always passes it a private copy then. The
binding's actual defaults are decimate 2 and no blur (its documentation says decimate 1).

Sensitivity (10 real webcam frames of ~30 tags, 12-41 px; 171 sightings by the binding with
its defaults): decimate 2 with blur 0.8 finds 186, decimate 1 without blur more on the
smallest tags (30 of 30 in a frame where the defaults find 3); the two passes of
:meth:`TagDetector.full_frame` together find at least what either finds.
"""

from __future__ import annotations

import numpy as np

from stvision.geometry import order_corners

__all__ = [
    "DEFAULT_DECIMATE",
    "DEFAULT_BLUR",
    "SMALL_TAG_PX",
    "TagDetector",
    "corners_from_detection",
]

#: The most sensitive setting on small tags (full resolution, no blur): the second pass.
DEFAULT_DECIMATE, DEFAULT_BLUR = 1.0, 0.0
#: Tags smaller than this (edge, px) are searched in their window at full resolution and
#: without blur.
SMALL_TAG_PX = 40.0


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
    return order_corners(c)


def _edge_px(corners: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1).mean())


class TagDetector:
    """The detectors of one tracker (one family, the targets' IDs).

    Parameters
    ----------
    family : str
    ids : set of int
        The targets' tag IDs (others are ignored).
    decimate, blur : float
        The first full-frame pass's settings.
    threads : int
        Detector threads of the full-frame passes.

    Attributes
    ----------
    n_full, n_full2 : int
        Full-frame detections run, and second passes among them (diagnostics).
    """

    def __init__(
        self, family: str, ids: set[int], *, decimate: float, blur: float, threads: int = 1
    ) -> None:
        import apriltag

        def make(dec: float, b: float, th: int = 1):
            return apriltag.apriltag(
                family, threads=th, maxhamming=1, decimate=dec, blur=b, refine_edges=True
            )

        self.ids = set(int(i) for i in ids)
        self.decimate, self.blur = float(decimate), float(blur)
        self._full = make(self.decimate, self.blur, threads)
        second = (self.decimate, self.blur) != (DEFAULT_DECIMATE, DEFAULT_BLUR)
        self._full2 = make(DEFAULT_DECIMATE, DEFAULT_BLUR, threads) if second else None
        self._win = {
            k: make(*k)
            for k in {(1.0, self.blur), (2.0, self.blur), (DEFAULT_DECIMATE, DEFAULT_BLUR)}
        }
        self.n_full = 0
        self.n_full2 = 0

    @staticmethod
    def detect(det, img: np.ndarray, decimate: float, blur: float) -> list[dict]:
        """Run one binding detector on ``img`` (never modified)."""
        if decimate == 1.0 and blur != 0.0:
            img = img.copy()  # the binding blurs its input in place in this configuration
        else:
            img = np.ascontiguousarray(img)
        return list(det.detect(img))

    def full_frame(self, gray: np.ndarray, want: set[int] | None = None) -> dict[int, list]:
        """Full-frame detection of the targets' tags: the configured pass, then, for tags in
        ``want`` (default: all) it missed, a pass at full resolution without blur, so
        acquisition finds at least what the plain detector finds. ID -> detections."""
        self.n_full += 1
        found: dict[int, list] = {}
        for d in self.detect(self._full, gray, self.decimate, self.blur):
            if int(d["id"]) in self.ids:
                found.setdefault(int(d["id"]), []).append(d)
        want = self.ids if want is None else set(want)
        if self._full2 is not None and want - set(found):
            self.n_full2 += 1
            for d in self.detect(self._full2, gray, DEFAULT_DECIMATE, DEFAULT_BLUR):
                tid = int(d["id"])
                if tid in want and tid in self.ids and tid not in found:
                    found.setdefault(tid, []).append(d)
        return found

    def window(self, crop: np.ndarray, edge_px: float) -> list[dict]:
        """Detections in an image window around a tag of edge ``edge_px``: decimated for
        large tags, full resolution for small ones (without blur below :data:`SMALL_TAG_PX`)."""
        dec, blur = (2.0 if edge_px >= 60 else 1.0), self.blur
        if edge_px < SMALL_TAG_PX:
            dec, blur = DEFAULT_DECIMATE, DEFAULT_BLUR
        return self.detect(self._win[(dec, blur)], crop, dec, blur)

    def fine_corners(self, gray: np.ndarray, corners: np.ndarray, tag_id: int) -> np.ndarray | None:
        """The tag's corners from a detection at full resolution without blur (the most
        accurate setting) in a window around ``corners``; None if not found there."""
        L = _edge_px(corners)
        h, w = gray.shape
        x0, y0 = np.floor(corners.min(axis=0) - 0.75 * L - 2).astype(int)
        x1, y1 = np.ceil(corners.max(axis=0) + 0.75 * L + 3).astype(int)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        det = self._win[(DEFAULT_DECIMATE, DEFAULT_BLUR)]
        best = None
        for d in self.detect(det, gray[y0:y1, x0:x1], DEFAULT_DECIMATE, DEFAULT_BLUR):
            if int(d["id"]) != int(tag_id):
                continue
            c = corners_from_detection(d, (x0, y0))
            dist = float(np.linalg.norm(c.mean(axis=0) - corners.mean(axis=0)))
            if dist < 0.5 * L and (best is None or dist < best[0]):
                best = (dist, c)
        return None if best is None else best[1]
