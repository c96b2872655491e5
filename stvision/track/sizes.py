"""Do the tags' declared sizes agree? A check of ``size_mm`` against the image.

Every tag's ``size_mm`` sets a scale: with a calibrated camera, a tag of known size on a plane
of known orientation fixes the plane's distance. Tags on one plane (the reference plane, where
the measurement puts every target) must then agree on that distance; a tag whose declared
size is off by ``k`` puts the plane ``k`` times nearer or farther. :func:`size_consistency`
computes, per tag, the plane distance its own corners and declared size give, over the first
frames where it is seen, and names every tag that disagrees with the others' median by more
than :data:`TOLERANCE`, with the size it appears to have (declared size x median distance /
its distance). With one tag there is nothing to check against: the note says so (the scale
rests on the declared size).

Plane distance of one tag: with the common plane normal ``n`` (camera frame; the mean of the
tags' own pose normals, IPPE square solutions) and the undistorted rays ``r_j`` of its
corners, the corners on the plane ``n . X = D`` are ``X_j = D r_j / (n . r_j)``, so the mean
edge is ``D l`` with ``l`` the mean edge of ``r_j / (n . r_j)``: ``D = size_mm / l``.

References
----------
Collins, T. and Bartoli, A. (2014). Infinitesimal plane-based pose estimation. IJCV 109(3)
(IPPE, ``cv2.SOLVEPNP_IPPE_SQUARE``).
"""

from __future__ import annotations

import logging

import numpy as np

from stvision.camera import CameraModel
from stvision.targets import TargetsConfig

__all__ = ["TOLERANCE", "FRAMES", "plane_distances", "size_consistency"]

log = logging.getLogger(__name__)

#: relative disagreement of a tag's plane distance with the others' median that is named
TOLERANCE = 0.02
#: frames (where a tag is seen with its corners) used per tag
FRAMES = 30


def _normal(camera: CameraModel, corners: np.ndarray, size_mm: float) -> np.ndarray | None:
    """Unit normal (camera frame, toward the camera) of one tag's plane from its corners."""
    import cv2

    h = 0.5 * size_mm
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)  # TL TR BR BL
    xy = camera.undistort(corners)
    ok, rvec, _ = cv2.solvePnP(
        obj, xy.reshape(-1, 1, 2), np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if not ok:
        return None
    n = cv2.Rodrigues(rvec)[0][:, 2]
    return n if n[2] < 0 else -n


def plane_distances(
    camera: CameraModel, corners: dict[str, np.ndarray], sizes_mm: dict[str, float]
) -> dict[str, float]:
    """Each tag's distance (mm) to the common plane from its corners and declared size.

    Parameters
    ----------
    camera : CameraModel
    corners : dict
        Tag name -> ``(M, 4, 2)`` corners (image order TL, TR, BR, BL) over M frames.
    sizes_mm : dict
        Tag name -> declared edge (mm).

    Returns
    -------
    dict
        Tag name -> median over its frames of ``D = size_mm / l`` (see module docstring).
    """
    normals = []
    for name, c in corners.items():
        for q in c[: min(len(c), 5)]:
            n = _normal(camera, q, sizes_mm[name])
            if n is not None:
                normals.append(n)
    if not normals:
        return {}
    n = np.mean(normals, axis=0)
    n /= np.linalg.norm(n)
    out = {}
    for name, c in corners.items():
        d = []
        for q in c:
            xy = camera.undistort(q)
            r = np.column_stack([xy, np.ones(4)])
            den = r @ n
            if np.any(np.abs(den) < 1e-9):
                continue
            p = r / den[:, None]
            ell = float(np.mean(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)))
            d.append(sizes_mm[name] / ell)
        if d:
            out[name] = float(np.median(np.abs(d)))
    return out


def size_consistency(
    config: TargetsConfig,
    camera: CameraModel | None,
    names: list[str],
    corners: np.ndarray | None,
    valid: np.ndarray,
    frames: int = FRAMES,
) -> list[str]:
    """Warnings (and the single-tag note) about the tags' declared sizes.

    Parameters
    ----------
    config : TargetsConfig
    camera : CameraModel or None
        Without a camera nothing is checked.
    names : list of str
        Column names of ``corners`` / ``valid``.
    corners : ndarray or None
        ``(N, T, 4, 2)`` tag corners per frame (NaN where not seen).
    valid : ndarray
        ``(N, T)``.
    frames : int
        Frames per tag used (its first ones with corners).

    Returns
    -------
    list of str
        One line per tag whose size disagrees, or the single-tag note; empty when all agree.
    """
    tags = [t for t in config.targets if t.kind == "tag" and t.name in names]
    if not tags:
        return []
    ref = config.reference
    if len(tags) == 1:
        if ref is None:
            return []
        return [
            f"scale rests on the declared size_mm of {ref.name!r} ({ref.size_mm:g} mm): one "
            "tag, nothing to check it against"
        ]
    if camera is None or corners is None:
        return []
    col = {n: j for j, n in enumerate(names)}
    seen: dict[str, np.ndarray] = {}
    for t in tags:
        c = corners[:, col[t.name]]
        ok = valid[:, col[t.name]] & np.all(np.isfinite(c), axis=(1, 2))
        if np.any(ok):
            seen[t.name] = c[ok][:frames]
    sizes = {t.name: float(t.size_mm or 0.0) for t in tags}
    dist = plane_distances(camera, seen, sizes)
    if len(dist) < 2:
        return []
    return _verdict(dist, sizes)


def _verdict(dist: dict[str, float], sizes: dict[str, float]) -> list[str]:
    med = float(np.median(list(dist.values())))
    off = {n: d / med - 1.0 for n, d in dist.items() if abs(d / med - 1.0) > TOLERANCE}
    if not off:
        log.info("tag sizes agree: plane distances within %.1f %%", 100 * TOLERANCE)
        return []
    if len(dist) == 2:
        (a, da), (b, db) = dist.items()
        return [
            f"tags {a!r} ({sizes[a]:g} mm) and {b!r} ({sizes[b]:g} mm) disagree on their plane's "
            f"distance by {100 * abs(da / db - 1):.1f} %: a declared size_mm is wrong ({b!r} "
            f"appears to be {sizes[b] * da / db:.1f} mm if {a!r} is right; {a!r} "
            f"{sizes[a] * db / da:.1f} mm if {b!r} is right), or they are not in one plane"
        ]
    out = []
    for n, e in sorted(off.items(), key=lambda x: -abs(x[1])):
        out.append(
            f"tag {n!r}: declared size_mm {sizes[n]:g} puts it {100 * abs(e):.1f} % "
            f"{'farther' if e > 0 else 'nearer'} than the other tags' plane; it appears to "
            f"be {sizes[n] / (1 + e):.1f} mm (or it is not in their plane)"
        )
    return out
