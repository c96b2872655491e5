"""The camera's motion over a whole record: :func:`estimate_camera_motion` -> :class:`CameraMotion`.

Steps (offline; the live path is :mod:`stvision.camera_motion.online`):

1. the references' fixed points at rest (:func:`~stvision.camera_motion.points.fixed_points`);
2. references that move relative to the others are named and excluded
   (:func:`~stvision.camera_motion.fit.inconsistent_references`);
3. the largest model the references' geometry determines (``admissible``) is fitted to every
   frame, robustly; a frame that sees too few points gets the model its points determine
   (:func:`~stvision.camera_motion.fit.fit_frames`);
4. the model's parameters are split into decorrelated components (the eigenvectors of the
   fit's mean information, scaled to unit noise): the well determined image shift apart from
   the poorly determined rotation-against-translation;
5. each component's track is tested for significance (:mod:`~stvision.camera_motion.spectral`)
   and kept only if it shows motion that moves the targets' images by at least
   :data:`MIN_EFFECT_PX`; kept components are smoothed (zero-lag Wiener filter), the others
   left out; nothing kept: the camera is still, model ``none``, no compensation at all;
6. the motion's error covariance per frame: the kept components' noise times the
   smoothing's share, the left-out ones' own motion (and, in frames fitted with a smaller
   model, the fit's covariance plus the spread of the parameters they could not determine);
7. a frame without any usable reference is invalid when the camera is compensated.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stvision.camera_motion.fit import (
    MAX_AMPLIFICATION,
    FrameFit,
    admissible,
    fit_frames,
    inconsistent_references,
    model,
    target_jacobians,
)
from stvision.camera_motion.points import PARAMS, FixedPoints, rotation_matrices
from stvision.camera_motion.spectral import Significance, significance, wiener_smooth

__all__ = ["CameraMotion", "estimate_camera_motion", "plane_homographies"]

log = logging.getLogger(__name__)


#: A significant motion parameter is compensated only if its motion moves the targets' images
#: by at least this much (px RMS): below it, compensating changes nothing that matters and
#: a tracker's slightly coloured noise must not switch the compensation on.
MIN_EFFECT_PX = 0.003


def plane_homographies(p: np.ndarray, G0: np.ndarray, z_c: float) -> np.ndarray:
    """``(N, 3, 3)``: current normalised coordinates -> rest ones, for points of a plane.

    ``G0 = [r1 r2 t]`` is the plane at rest (identity: the virtual plane at depth 1 of
    scale mode); the moved camera sees it as ``G1 = R(theta) G0 + z_c tau e3^T``, so a plane
    point seen at ``x1`` was at ``x0 ~ G0 G1^-1 x1``.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 6)
    G1 = np.einsum("nij,jk->nik", rotation_matrices(p[:, :3]), G0)
    G1[:, :, 2] += z_c * p[:, 3:]
    return np.einsum("ij,njk->nik", G0, np.linalg.inv(G1))


@dataclass
class CameraMotion:
    """The camera's motion relative to the rest frames, frame by frame.

    Attributes
    ----------
    t_s : (N,)
    p : (N, 6)
        The motion applied to the measurement (:data:`PARAMS`; zero when not ``active``).
    cov : (N, 6, 6)
        Its error covariance.
    valid : (N,) bool
        Frames with a usable reference (all True when not ``active``).
    model : str
        The model kept (``none``: the camera is still within the noise).
    active : bool
        Whether the measurement is compensated.
    points : FixedPoints
    raw : (N, 6)
        Per-frame estimates before the significance test and smoothing (diagnostics).
    frame_model : (N,) array of str
        The model each frame could determine.
    tests : dict
        Parameter name -> :class:`Significance` of its track.
    excluded : dict
        Reference name -> reason.
    residual_px : dict
        Reference name -> RMS residual of its points after the fit (px).
    admissible : str
        The largest model the references' geometry determines.
    """

    t_s: np.ndarray
    p: np.ndarray
    cov: np.ndarray
    valid: np.ndarray
    model: str
    active: bool
    points: FixedPoints
    raw: np.ndarray
    frame_model: np.ndarray
    tests: dict[str, Significance] = field(default_factory=dict)
    excluded: dict[str, str] = field(default_factory=dict)
    residual_px: dict[str, float] = field(default_factory=dict)
    admissible: str = "none"
    components: str = ""

    @property
    def references_used(self) -> tuple[str, ...]:
        """The references the motion is measured from (the excluded ones left out)."""
        return tuple(n for n in self.points.names if n not in self.excluded)

    def homographies(self, G0: np.ndarray) -> np.ndarray:
        """Per-frame maps of current normalised coordinates to rest ones (plane points)."""
        return plane_homographies(self.p, G0, self.points.z_c)

    def rest_cov(self, xy0: np.ndarray) -> np.ndarray:
        """``(N, T, 2, 2)`` covariance the motion's error adds to rest positions ``xy0``.

        ``xy0`` are ``(T, 2)`` rest normalised coordinates of targets in the plane.
        """
        J = target_jacobians(self.points.on_plane(xy0), self.points.z_c)
        return np.einsum("tai,nij,tbj->ntab", J, self.cov, J)

    def camera_motion(self) -> np.ndarray:
        """``(N, 6)``: the camera body's rotation (mrad) and optical-centre displacement.

        In the rest camera's axes; the displacement in mm (reference mode) or in units of
        the references' depth (scale mode).
        """
        R = rotation_matrices(self.p[:, :3])
        t = self.points.z_c * self.p[:, 3:]
        c = -np.einsum("nji,nj->ni", R, t)
        return np.column_stack([-1e3 * self.p[:, :3], c])

    def stats(self) -> dict[str, Any]:
        """The camera-stability check: RMS rotation, translation and dominant frequency."""
        m = self.camera_motion()
        ok = self.valid & np.isfinite(m).all(axis=1)
        mm = m[ok] - m[ok].mean(axis=0) if ok.any() else np.zeros((1, 6))
        rms = np.sqrt(np.mean(mm**2, axis=0))
        peaks = [
            (t.signal_var, t.peak_hz)
            for t in self.tests.values()
            if t.significant and np.isfinite(t.peak_hz)
        ]
        dom = max(peaks)[1] if peaks else float("nan")
        kept = set(model(self.model).params)
        return {
            "model": self.model,
            "active": self.active,
            "rotation_mrad_rms": [
                float(v) if i in kept else float("nan") for i, v in enumerate(rms[:3])
            ],
            "translation_rms": [
                float(v) if i + 3 in kept else float("nan") for i, v in enumerate(rms[3:])
            ],
            "dominant_hz": float(dom),
            "frames_without_reference": int(np.count_nonzero(~self.valid)),
            "references": list(self.references_used),
            "excluded": dict(self.excluded),
            "residual_px": dict(self.residual_px),
        }

    def summary(self) -> str:
        """One line for the run's summary: the camera-stability check."""
        s = self.stats()
        unit = "mm" if self.points.plane else "(of the depth)"
        refs = ", ".join(s["references"])
        if self.model == "none":
            sig = max((t.ratio for t in self.tests.values() if np.isfinite(t.ratio)), default=1.0)
            return (
                f"camera still within the noise (motion power at most {sig:.2f}x the noise's, "
                f"references {refs}): not compensated"
            )

        def fmt(v: Sequence[float]) -> str:
            return "/".join("-" if not np.isfinite(x) else f"{x:.3g}" for x in v)

        what = "compensated" if self.active else "measured, NOT compensated (off)"
        n_bad = s["frames_without_reference"]
        return (
            f"camera motion {what} ({self.model}: {model(self.model).description}; "
            f"references {refs}): rotation RMS x/y/z {fmt(s['rotation_mrad_rms'])} mrad, "
            f"translation RMS {fmt(s['translation_rms'])} {unit}, dominant "
            f"{s['dominant_hz']:.3g} Hz"
            + (f", {n_bad} frames without a reference (invalid)" if n_bad else "")
        )

    def write_csv(self, path: Any, frames: np.ndarray | None = None) -> None:
        """Per-frame camera motion: ``frame,time_s,rx_mrad,ry_mrad,rz_mrad,cx_mm,cy_mm,cz_mm,
        valid`` (the renderer's ``camera_motion.csv`` columns, plus ``valid``: a usable
        reference in that frame). The motion is the one applied (zero when not compensated).
        """
        import csv

        from stvision.outputs import AtomicFile

        m = self.camera_motion()
        idx = np.arange(len(self.t_s)) if frames is None else np.asarray(frames)
        # written under a temporary name and renamed when complete (stvision.outputs)
        with AtomicFile(path, "w") as out:
            fh = out.file
            wr = csv.writer(fh)
            wr.writerow(
                [
                    "frame",
                    "time_s",
                    "rx_mrad",
                    "ry_mrad",
                    "rz_mrad",
                    "cx_mm",
                    "cy_mm",
                    "cz_mm",
                    "valid",
                ]
            )
            for i in range(len(self.t_s)):
                wr.writerow(
                    [
                        int(idx[i]),
                        f"{self.t_s[i]:.9f}",
                        *(f"{v:.7f}" for v in m[i]),
                        int(bool(self.valid[i])),
                    ]
                )

    def metadata(self) -> dict[str, str]:
        """``camera_motion_*`` metadata (str -> str) for the result files."""
        s = self.stats()
        out = {
            "camera_motion": self.summary(),
            "camera_motion_model": self.model,
            "camera_motion_compensated": str(self.active).lower(),
            "camera_motion_admissible_model": self.admissible,
            "camera_motion_references": ",".join(s["references"]),
            "camera_motion_rotation_mrad_rms": " ".join(f"{v:.6g}" for v in s["rotation_mrad_rms"]),
            "camera_motion_translation_rms": " ".join(f"{v:.6g}" for v in s["translation_rms"]),
            "camera_motion_translation_unit": "mm" if self.points.plane else "depth",
            "camera_motion_dominant_hz": f"{s['dominant_hz']:.6g}",
            "camera_motion_frames_without_reference": str(s["frames_without_reference"]),
            "camera_motion_significance": " ".join(
                f"{k}={t.ratio:.4g}/{t.threshold:.4g}" for k, t in self.tests.items()
            ),
            "camera_motion_residual_px": " ".join(
                f"{k}={v:.4g}" for k, v in self.residual_px.items()
            ),
        }
        if self.excluded:
            out["camera_motion_excluded"] = "; ".join(f"{k}: {v}" for k, v in self.excluded.items())
        return out


def estimate_camera_motion(
    pts: FixedPoints,
    t_s: np.ndarray,
    obs: np.ndarray,
    w: np.ndarray,
    X_targets: np.ndarray,
    *,
    fs_hz: float | None = None,
    problems: list[str] | None = None,
    mode: str = "auto",
    max_amplification: float | None = None,
) -> CameraMotion:
    """The camera's motion over a record (see module docstring).

    Parameters
    ----------
    pts : FixedPoints
    t_s : (N,)
        Frame times.
    obs, w : (N, P, 2), (N, P)
        The points' observations and weights (:meth:`FixedPoints.observe`).
    X_targets : (T, 3)
        Rest 3-D positions of the measured targets (where the motion's error matters).
    fs_hz : float, optional
        Frame rate (default: from ``t_s``).
    problems : list of str, optional
        Warnings are appended (excluded references).
    mode : {"auto", "on", "off"}
        ``auto``: compensate what is significant; ``on``: every parameter the references
        determine, significant or not; ``off``: measure and report only (not active).
    """
    notes = problems if problems is not None else []
    t = np.asarray(t_s, dtype=np.float64)
    if fs_hz is None:
        dt = np.diff(t)
        fs_hz = 1.0 / float(np.median(dt)) if len(dt) and np.median(dt) > 0 else 1.0
    w = w.copy()
    excluded = inconsistent_references(pts, obs, w)
    for name, why in excluded.items():
        msg = f"reference {name!r} excluded from the camera motion: {why}"
        notes.append(msg)
        log.warning("%s", msg)
        w[:, pts.point_ref == pts.names.index(name)] = 0.0
    Jt = target_jacobians(X_targets, pts.z_c) if len(X_targets) else pts.jacobian()
    seen = w.max(axis=0) > 0
    adm = "none"
    amp = max_amplification or MAX_AMPLIFICATION
    if seen.any():
        var_all = 1.0 / np.nanmedian(np.where(w > 0, w, np.nan)[:, seen], axis=0)
        adm = admissible(pts.jacobian()[seen], var_all, Jt, max_amp=amp).name
    fit = fit_frames(pts, obs, w, Jt, adm, max_amp=amp)
    return _smoothed(pts, t, fit, adm, Jt, fs_hz, excluded, w, mode)


@dataclass(frozen=True)
class _Basis:
    """Decorrelated components of a model's parameters: ``q = W p``, ``p = Winv q``."""

    idx: list[int]
    W: np.ndarray
    Winv: np.ndarray
    names: list[str]


def _basis(fit: FrameFit, name: str, rows: np.ndarray) -> _Basis:
    """The whitening basis of model ``name`` from its mean information over ``rows``.

    Its components have independent noise of unit variance (for calibrated weights): the
    well determined combinations (the image shift) separate from the poorly determined
    ones (rotation against translation), so each is smoothed by its own signal to noise.
    """
    idx = list(model(name).params)
    C = fit.cov[np.ix_(rows, idx, idx)]
    A = np.mean(np.linalg.inv(C), axis=0)
    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    lam = np.clip(lam, 1e-300, None)
    W = np.sqrt(lam)[:, None] * V.T
    Winv = V / np.sqrt(lam)[None, :]
    names = []
    for c in range(len(idx)):
        load = np.abs(Winv[:, c]) / max(float(np.abs(Winv[:, c]).max()), 1e-300)
        names.append("+".join(PARAMS[idx[i]] for i in np.argsort(-load) if load[i] > 0.3))
    return _Basis(idx, W, Winv, names)


def _smoothed(
    pts: FixedPoints,
    t: np.ndarray,
    fit: FrameFit,
    adm: str,
    Jt: np.ndarray,
    fs_hz: float,
    excluded: dict[str, str],
    w: np.ndarray,
    mode: str,
) -> CameraMotion:
    """Significance and smoothing of the fitted motion in decorrelated components."""
    N = len(t)
    p = np.zeros((N, 6))
    cov = np.zeros((N, 6, 6))
    has_ref = np.any(w > 0, axis=1)
    resid = _residuals(pts, fit)
    rows = np.asarray(fit.model == adm)
    tests: dict[str, Significance] = {}
    keep: list[int] = []
    if adm != "none" and np.count_nonzero(rows) >= 16:
        B = _basis(fit, adm, rows)
        Q = fit.p[:, B.idx] @ B.W.T
        gain = np.sqrt(
            np.mean(
                np.sum(np.einsum("tai,ic->tac", Jt[:, :, B.idx], B.Winv) ** 2, axis=1) / 2, axis=0
            )
        )
        Qs = np.zeros_like(Q)
        var_c = np.zeros(len(B.idx))
        for c in range(len(B.idx)):
            st = significance(Q[:, c], rows, fs_hz)
            tests[B.names[c]] = st
            effect = np.sqrt(max(st.signal_var, 0.0)) * gain[c] * pts.image.f_px
            if mode == "on" or (st.significant and effect >= MIN_EFFECT_PX):
                Qs[:, c], share = wiener_smooth(Q[:, c], rows, fs_hz, st.noise_var)
                var_c[c] = max(st.noise_var, 0.0) * share
                keep.append(c)
            else:
                var_c[c] = max(st.signal_var, 0.0)  # left out: its motion is the error
        if keep:
            p[np.ix_(rows, B.idx)] = (Qs @ B.Winv.T)[rows]
            cov[np.ix_(rows, B.idx, B.idx)] = (B.Winv * var_c[None, :]) @ B.Winv.T
            _sub_model_frames(fit, rows, has_ref, p, cov, B)
    active = bool(keep) and mode != "off"
    cm = CameraMotion(
        t,
        p if keep else np.zeros((N, 6)),
        cov if keep else np.zeros((N, 6, 6)),
        has_ref if active else np.ones(N, bool),
        adm if keep else "none",
        active,
        pts,
        fit.p,
        fit.model,
        tests,
        excluded,
        resid,
        adm,
    )
    cm.components = f"{len(keep)} of {len(tests)}"
    return cm


def _sub_model_frames(
    fit: FrameFit,
    rows: np.ndarray,
    has_ref: np.ndarray,
    p: np.ndarray,
    cov: np.ndarray,
    B: _Basis,
) -> None:
    """Frames that saw too few points for the model: their own (smaller) fit, unsmoothed,
    and for the parameters they could not determine the motion's spread as the error."""
    other = has_ref & ~rows
    if not other.any():
        return
    spread = np.var(p[rows][:, B.idx], axis=0) if rows.any() else np.zeros(len(B.idx))
    p[other] = fit.p[other]
    cov[other] = fit.cov[other]
    for k, j in enumerate(B.idx):
        miss = other & (np.abs(fit.cov[:, j, j]) == 0)
        cov[miss, j, j] = spread[k]


def _residuals(pts: FixedPoints, fit: FrameFit) -> dict[str, float]:
    """RMS residual (px) of each reference's points over the frames it is seen in."""
    out = {}
    f = pts.image.f_px
    for r, name in enumerate(pts.names):
        sel = pts.point_ref == r
        ok = fit.w[:, sel] > 0
        if not ok.any():
            continue
        e2 = np.sum(fit.resid[:, sel] ** 2, axis=2)[ok]
        out[name] = float(np.sqrt(np.mean(e2) / 2.0)) * f
    return out
