"""Raster helpers of the synthetic renderer: region boxes, vignetting, fast Gaussian noise."""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from stvision.camera import CameraModel

__all__ = ["merge_boxes", "vignetting_map", "noise_table"]

Box = tuple[int, int, int, int]  # x, y, w, h (pixels)


def _overlap(a: Box, b: Box) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def merge_boxes(boxes: Sequence[tuple[list[str], Box]]) -> list[tuple[list[str], Box]]:
    """Merge overlapping ``(names, (x, y, w, h))`` boxes into their bounding boxes.

    Repeats until no two boxes overlap; the names of merged boxes are concatenated.
    """
    out = [(list(n), tuple(b)) for n, b in boxes]
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i][1], out[j][1]
                if _overlap(a, b):
                    x0, y0 = min(a[0], b[0]), min(a[1], b[1])
                    x1 = max(a[0] + a[2], b[0] + b[2])
                    y1 = max(a[1] + a[3], b[1] + b[3])
                    out[i] = (out[i][0] + out[j][0], (x0, y0, x1 - x0, y1 - y0))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out  # type: ignore[return-value]


def vignetting_map(camera: CameraModel, strength: float) -> np.ndarray | None:
    """Gain ``1 - strength * r^2 / r_max^2`` per pixel (a cos^4-like falloff; None if 0)."""
    if strength == 0:
        return None
    u = (np.arange(camera.width, dtype=np.float32) - camera.cx) / camera.fx
    w = (np.arange(camera.height, dtype=np.float32) - camera.cy) / camera.fy
    r2 = u[None, :] ** 2 + w[:, None] ** 2
    r2max = float(r2.max())
    return (1.0 - strength * r2 / r2max).astype(np.float32)


@lru_cache(maxsize=8)
def noise_table(sigma: float) -> np.ndarray:
    """65536 equiprobable Gaussian quantiles scaled to ``sigma`` (fast exact-rate noise).

    Indexing it with uniform 16-bit integers draws Gaussian noise (truncated at 4.3
    sigma) about four times faster than ``Generator.standard_normal``. Read-only.
    """
    from scipy.special import ndtri

    q = ndtri((np.arange(65536) + 0.5) / 65536)
    q /= q.std()
    out = (sigma * q).astype(np.float32)
    out.setflags(write=False)
    return out
