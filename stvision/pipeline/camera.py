"""The camera's motion from an offline record's references: :func:`measure_camera_motion`.

The glue between the observation store and :mod:`stvision.camera_motion`: the references'
observations, the rest frames of the plane pose, the targets' rest positions (where the
motion's error matters), then :func:`~stvision.camera_motion.estimate_camera_motion`.
:func:`compensation` turns the result into the per-frame homographies and the covariance
the plane mapping adds.
"""

from __future__ import annotations

import logging

import numpy as np

from stvision.camera_motion import CameraMotion, ImageModel, estimate_camera_motion, fixed_points
from stvision.geometry import PlaneMapper
from stvision.pipeline.store import ObservationStore
from stvision.targets import TargetsConfig

__all__ = ["measure_camera_motion", "compensation"]

log = logging.getLogger(__name__)


def _rest_normalised(
    mapper: PlaneMapper, uv: np.ndarray, valid: np.ndarray, rest: np.ndarray
) -> np.ndarray:
    """``(T, 2)`` rest normalised position of each column (rest frames, else first seen)."""
    T = uv.shape[1]
    out = np.full((T, 2), np.nan)
    for j in range(T):
        ok = valid[:, j] & np.isfinite(uv[:, j]).all(axis=1)
        use = ok & rest
        if not use.any():
            use = np.zeros_like(ok)
            idx = np.flatnonzero(ok)
            if len(idx):
                use[idx[0]] = True
        if use.any():
            out[j] = mapper.rest_normalised(uv[use, j]).mean(axis=0)
    return out


def measure_camera_motion(
    store: ObservationStore,
    config: TargetsConfig,
    mapper: PlaneMapper,
    rest: np.ndarray,
    problems: list[str],
    mode: str = "auto",
) -> tuple[CameraMotion, np.ndarray] | None:
    """The camera's motion over the record, from every reference of the targets file.

    Parameters
    ----------
    rest : (N,) bool
        The frames the plane pose was averaged over (the zero of the camera's motion).
    mode : {"auto", "on", "off"}
        See :attr:`stvision.pipeline.options.ExtractOptions.camera_motion`.

    Returns
    -------
    (CameraMotion, xy0) or None
        ``xy0`` (T, 2): every column's rest normalised position. None without a reference
        seen in the rest frames.
    """
    refs = [t for t in config.references if t.name in store.col]
    if not refs:
        return None
    cols = [store.col[t.name] for t in refs]
    uv = store.view("uv")
    valid = store.view("valid")
    corners = store.view("corners")[:, cols] if store.has_corners else None
    image = ImageModel(mapper.camera)
    G0 = mapper.plane_matrix() if mapper.pose is not None else None
    pts = fixed_points(
        [t.name for t in refs],
        uv[:, cols],
        corners,
        valid[:, cols],
        rest,
        image,
        plane_G=G0,
        sizes_mm=[t.size_mm if t.kind == "tag" else None for t in refs],
        problems=problems,
    )
    if pts is None:
        return None
    cov = store.cov_full()
    obs, w = pts.observe(uv[:, cols], corners, cov[:, cols], valid[:, cols], [t.name for t in refs])
    xy0 = _rest_normalised(mapper, uv, valid, rest)
    moving = [store.col[t.name] for t in config.moving if t.name in store.col]
    tx = xy0[moving]
    tx = tx[np.isfinite(tx).all(axis=1)]
    X_t = pts.on_plane(tx) if len(tx) else np.zeros((0, 3))
    cm = estimate_camera_motion(pts, store.view("t_s"), obs, w, X_t, problems=problems, mode=mode)
    log.info("%s", cm.summary())
    return cm, xy0


def compensation(
    cm: CameraMotion, mapper: PlaneMapper, xy0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame rest homographies ``(N, 3, 3)`` and the added covariance ``(N, T, 2, 2)`` mm^2.

    ``xy0`` (T, 2): the columns' rest normalised positions (NaN: no covariance added).
    """
    hc = cm.homographies(mapper.plane_matrix())
    N, T = len(cm.t_s), len(xy0)
    add = np.zeros((N, T, 2, 2))
    ok = np.isfinite(xy0).all(axis=1)
    if ok.any():
        c = cm.rest_cov(xy0[ok])  # (N, T', 2, 2) rest normalised
        J = mapper.rest_jacobian(xy0[ok])  # (T', 2, 2)
        add[:, ok] = np.einsum("tab,ntbc,tdc->ntad", J, c, J)
    return hc, add
