"""Image conversions shared by sources, trackers and calibration (one home for each)."""

from __future__ import annotations

import numpy as np

__all__ = ["to_grey"]


def to_grey(image: np.ndarray) -> np.ndarray:
    """A C-contiguous 2-D ``uint8`` grey image from a grey, 1-, 3- (BGR) or 4-channel (BGRA) frame.

    Colour is converted with OpenCV's ITU-R BT.601 weights (``cv2.COLOR_BGR2GRAY``); other
    dtypes are clipped to 0..255 and cast. A grey ``uint8`` contiguous input is returned as is
    (no copy).
    """
    img = np.asarray(image)
    if img.ndim == 3:
        import cv2

        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        else:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)
