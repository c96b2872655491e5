"""What the calibration used, for a user to see: every corner as CSV, and an overlay per view.

:func:`corner_rows` lists every corner the detector found, with ``used`` = 1 when it is in
the final solution (its view kept, the corner neither dropped by the refinement nor rejected as
an outlier); :func:`write_corners_csv` writes them as ``image,corner,u_px,v_px,used``.
:func:`draw_overlay` draws them on the view: used corners green, outliers red, corners the
refinement dropped orange (a cross at the detector's position), each with its refinement window.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from calib.detect import Detection
from calib.solve import Calibration

__all__ = ["CORNER_COLUMNS", "corner_rows", "write_corners_csv", "draw_overlay", "overlay_name"]

#: columns of ``stvision calibrate --corners``
CORNER_COLUMNS = ("image", "corner", "u_px", "v_px", "used")

_GREEN, _RED, _ORANGE, _GREY = (60, 200, 60), (40, 40, 230), (0, 150, 255), (160, 160, 160)


def _used_ids(cal: Calibration | None) -> dict[str, set[int]]:
    if cal is None:
        return {}
    return {v.name: set(np.asarray(v.ids).tolist()) for v in cal.views}


def corner_rows(
    detections: list[Detection], cal: Calibration | None
) -> list[tuple[str, int, float, float, int]]:
    """``(image, corner id, u_px, v_px, used)`` for every corner found, view by view."""
    used = _used_ids(cal)
    rows: list[tuple[str, int, float, float, int]] = []
    for d in detections:
        kept = used.get(d.name, set())
        items = [(int(i), p, int(int(i) in kept)) for i, p in zip(d.ids, d.image_px, strict=True)]
        items += [(int(i), p, 0) for i, p in zip(d.dropped_ids, d.dropped_px, strict=True)]
        for cid, p, u in sorted(items, key=lambda x: x[0]):
            rows.append((d.name, cid, float(p[0]), float(p[1]), u))
    return rows


def write_corners_csv(path: str | Path, detections: list[Detection], cal: Calibration | None):
    """Write :func:`corner_rows` to ``path`` (header :data:`CORNER_COLUMNS`)."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CORNER_COLUMNS)
        for name, cid, u, v, used in corner_rows(detections, cal):
            w.writerow([name, cid, f"{u:.4f}", f"{v:.4f}", used])
    return path


def overlay_name(name: str) -> str:
    """File name of a view's overlay: the image's stem (``video#frame`` -> ``video_frame``)."""
    stem = Path(name.split("#")[0]).stem
    return f"{stem}_{name.split('#')[1]}.png" if "#" in name else f"{stem}.png"


def draw_overlay(
    image: np.ndarray, det: Detection, cal: Calibration | None, status: str = ""
) -> np.ndarray:
    """The view in colour with its corners drawn (see the module docstring), and a status line.

    Parameters
    ----------
    image : ndarray
        The view (grey or BGR).
    det : Detection
    cal : Calibration or None
        The solution (None: nothing was solved, corners drawn grey).
    status : str
        Text written at the top (e.g. why the view was skipped).

    Returns
    -------
    ndarray
        BGR uint8 image.
    """
    import cv2

    img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    img = np.ascontiguousarray(img, dtype=np.uint8).copy()
    in_solution = any(v.name == det.name for v in cal.views) if cal is not None else False
    used = _used_ids(cal).get(det.name, set())
    wins = det.window_px if det.window_px is not None else np.zeros(det.n)
    for cid, p, w in zip(det.ids, det.image_px, wins, strict=True):
        colour = _GREEN if int(cid) in used else (_RED if in_solution else _GREY)
        c = (int(round(p[0] * 4)), int(round(p[1] * 4)))
        cv2.circle(img, c, 8, colour, 1, cv2.LINE_AA, shift=2)
        if w > 0:
            r = int(round(w * 4))
            cv2.rectangle(img, (c[0] - r, c[1] - r), (c[0] + r, c[1] + r), colour, 1, shift=2)
    for p in det.dropped_px:
        x, y = int(round(p[0])), int(round(p[1]))
        cv2.drawMarker(img, (x, y), _ORANGE, cv2.MARKER_TILTED_CROSS, 9, 1)
    text = status or (
        f"{det.n - len([i for i in det.ids if int(i) not in used])} used, "
        f"{len([i for i in det.ids if int(i) not in used])} rejected, "
        f"{det.dropped_ids.size} dropped by refinement"
    )
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.rectangle(img, (0, 0), (tw + 10, th + 10), (0, 0, 0), -1)
    cv2.putText(
        img, text, (5, th + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA
    )
    return img
