"""Per-frame robust least squares of the camera's motion over the fixed points.

Models (:data:`MODELS`, nested): ``shift`` (rotation about the image axes: the image shift,
which also stands for a sideways translation), ``rotation`` (and about the optical axis),
``similarity`` (and the distance: an in-plane similarity of the image) and ``full`` (the
six degrees of freedom: with references spread over the view, rotation and translation
separate by the perspective they induce). A model is *admissible* for a set of visible
points when its parameters are determined without amplifying the points' noise more than
:data:`MAX_AMPLIFICATION` times at the targets (:func:`amplification`); each frame is fitted
with the largest admissible model (up to the chosen one) of the points it sees.

The fit is Gauss-Newton on the exact projection with the rest Jacobian (two iterations
converge to far below the noise at milliradians), weighted by the tracker's uncertainty of
each reference times a noise scale learned from the residuals, robust by Huber weights per
point and frame ([1]_, ch. 6).

References
----------
.. [1] Huber, P. J. and Ronchetti, E. M. (2009) *Robust Statistics*, 2nd ed., Wiley.
.. [2] Hartley, R. and Zisserman, A. (2004) *Multiple View Geometry in Computer Vision*,
   2nd ed., Cambridge University Press, sec. 13.1 (the homography a plane induces between
   two views: rotation and translation act differently across the view).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from stvision.camera_motion.points import FixedPoints, interaction_matrix
from stvision.camera_motion.spectral import white_noise_var

__all__ = [
    "MotionModel",
    "MODELS",
    "MAX_AMPLIFICATION",
    "model",
    "amplification",
    "admissible",
    "FrameFit",
    "fit_frames",
    "inconsistent_references",
    "target_jacobians",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MotionModel:
    """A set of motion parameters (indices into :data:`~stvision.camera_motion.PARAMS`)."""

    name: str
    params: tuple[int, ...]
    description: str


MODELS: tuple[MotionModel, ...] = (
    MotionModel("none", (), "no camera motion"),
    MotionModel("shift", (0, 1), "rotation about the image axes (the image shift)"),
    MotionModel("rotation", (0, 1, 2), "rotation (pan, tilt, roll)"),
    MotionModel("similarity", (0, 1, 2, 5), "rotation and distance (an in-plane similarity)"),
    MotionModel("full", (0, 1, 2, 3, 4, 5), "rotation and translation (6 DoF)"),
)

#: Largest noise amplification (target image motion error over a point's noise) of an
#: admissible model.
MAX_AMPLIFICATION = 12.0

#: Huber threshold, in noise standard deviations of a point's residual.
_HUBER = 3.0


def model(name: str) -> MotionModel:
    """The model of this name."""
    for m in MODELS:
        if m.name == name:
            return m
    raise KeyError(name)


def amplification(
    J_points: np.ndarray, var: np.ndarray, J_targets: np.ndarray, params: Sequence[int]
) -> float:
    """Noise amplification of a model: RMS target image error over the points' RMS noise.

    Parameters
    ----------
    J_points : (P, 2, 6)
        Jacobians of the visible points.
    var : (P,)
        Their noise variances (relative).
    J_targets : (T, 2, 6)
        Jacobians at the targets (where the motion's error matters).
    params : sequence of int
        The model's parameters.

    Returns
    -------
    float
        ``inf`` when the model is not determined by the points.
    """
    idx = list(params)
    if not idx:
        return 0.0
    Jp = J_points[:, :, idx]
    A = np.einsum("p,pai,paj->ij", 1.0 / var, Jp, Jp)
    if len(Jp) * 2 < len(idx) or np.linalg.cond(A) > 1e12:
        return float("inf")
    C = np.linalg.inv(A)
    Jt = J_targets[:, :, idx]
    e2 = np.einsum("tai,ij,taj->t", Jt, C, Jt) / 2.0
    return float(np.sqrt(np.max(e2) / np.mean(var)))


def admissible(
    J_points: np.ndarray,
    var: np.ndarray,
    J_targets: np.ndarray,
    upto: str = "full",
    max_amp: float = MAX_AMPLIFICATION,
) -> MotionModel:
    """The largest model up to ``upto`` that these points determine (``none`` if none)."""
    best = MODELS[0]
    for m in MODELS[1:]:
        if amplification(J_points, var, J_targets, m.params) <= max_amp:
            best = m
        if m.name == upto:
            break
    return best


@dataclass
class FrameFit:
    """Per-frame motion estimates.

    Attributes
    ----------
    p : (N, 6)
        Motion parameters (0 where not estimated).
    cov : (N, 6, 6)
        Their covariance in units of the weights (0 rows/columns where not estimated).
    model : (N,) array of str
        The model fitted in each frame (``none``: no usable point).
    resid : (N, P, 2)
        Residuals of the points (normalised; 0 where not observed).
    w : (N, P)
        Final weights (robust weights included).
    scale : (R,)
        Noise scale of the references (residual RMS over the weights' prediction; 1 when
        there is no redundancy to learn it from).
    """

    p: np.ndarray
    cov: np.ndarray
    model: np.ndarray
    resid: np.ndarray
    w: np.ndarray
    scale: np.ndarray


def _solve(
    pts: FixedPoints, obs: np.ndarray, w: np.ndarray, idx: list[int], iters: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton for frames sharing one model: ``p (n, 6)``, ``cov (n, k, k)``, resid."""
    n = len(obs)
    p = np.zeros((n, 6))
    J = pts.jacobian()[:, :, idx]
    A = np.einsum("np,pai,paj->nij", w, J, J)
    A += np.eye(len(idx)) * (1e-12 * np.trace(A, axis1=1, axis2=2)[:, None, None] / len(idx))
    Ainv = np.linalg.inv(A)
    for _ in range(iters):
        e = obs - pts.project(p)
        e[w == 0] = 0.0
        b = np.einsum("np,pai,npa->ni", w, J, e)
        p[:, idx] += np.einsum("nij,nj->ni", Ainv, b)
    e = obs - pts.project(p)
    e[w == 0] = 0.0
    return p, Ainv, e


def fit_frames(
    pts: FixedPoints,
    obs: np.ndarray,
    w0: np.ndarray,
    J_targets: np.ndarray,
    upto: str = "full",
    *,
    robust_rounds: int = 2,
    iters: int = 2,
    max_amp: float = MAX_AMPLIFICATION,
) -> FrameFit:
    """Fit every frame with the largest admissible model (up to ``upto``) it supports.

    Parameters
    ----------
    pts : FixedPoints
    obs : (N, P, 2), w0 : (N, P)
        Observations and weights (:meth:`FixedPoints.observe`).
    J_targets : (T, 2, 6)
        Jacobians at the targets (for the admissibility of a frame's model).
    upto : str
        The largest model to fit.
    robust_rounds : int
        Re-weighting rounds (noise scale and Huber weights).
    max_amp : float
        Admissibility bound (:func:`admissible`).
    """
    N, P = w0.shape
    R = len(pts.names)
    scale = np.ones(R)
    hub = np.ones((N, P))
    Jp = pts.jacobian()
    for rnd in range(robust_rounds + 1):
        w = w0 * hub / (scale[pts.point_ref] ** 2)[None, :]
        fit = _fit_by_pattern(pts, obs, w, Jp, J_targets, upto, iters, max_amp)
        if rnd == robust_rounds:
            break
        u2 = np.sum(fit.resid**2, axis=2) * w0  # squared residual in the tracker's sigmas
        scale = _learn_scales(pts, u2, w0, fit)
        s2 = (scale[pts.point_ref] ** 2)[None, :]
        u = np.sqrt(u2 / s2)
        hub = np.where(u > _HUBER, _HUBER / np.maximum(u, 1e-12), 1.0)
    fit.scale = scale
    return fit


def _fit_by_pattern(
    pts: FixedPoints,
    obs: np.ndarray,
    w: np.ndarray,
    Jp: np.ndarray,
    J_targets: np.ndarray,
    upto: str,
    iters: int,
    max_amp: float,
) -> FrameFit:
    """One weighted fit of all frames, grouped by which points they see."""
    N, P = w.shape
    p = np.zeros((N, 6))
    cov = np.zeros((N, 6, 6))
    names = np.full(N, "none", dtype=object)
    resid = np.zeros((N, P, 2))
    seen = w > 0
    keys, inv = np.unique(seen, axis=0, return_inverse=True)
    inv = inv.ravel()
    for g, key in enumerate(keys):
        rows = np.flatnonzero(inv == g)
        if not key.any():
            continue
        wm = np.median(w[rows][:, key], axis=0)
        m = admissible(Jp[key], 1.0 / wm, J_targets, upto, max_amp)
        if not m.params:
            continue
        idx = list(m.params)
        pg, cg, eg = _solve(pts, obs[rows], w[rows], idx, iters)
        p[rows] = pg
        cov[np.ix_(rows, idx, idx)] = cg
        names[rows] = m.name
        resid[rows] = eg
    return FrameFit(p, cov, names, resid, w, np.ones(len(pts.names)))


def _learn_scales(pts: FixedPoints, u2: np.ndarray, w0: np.ndarray, fit: FrameFit) -> np.ndarray:
    """The noise scale of the points: residual over predicted, robustly, where redundant.

    One scale for all references: with a few references, a scale per reference would
    hand the model's own misfit to whichever reference fits worst and then trust the
    others more, a feedback that ends with one reference carrying all the misfit. A
    reference that moves is found by :func:`inconsistent_references` instead.
    """
    R = len(pts.names)
    k = np.array([len(model(str(n)).params) for n in fit.model])
    n_obs = 2 * np.count_nonzero(w0 > 0, axis=1)
    redundancy = np.where(n_obs > 0, 1.0 - k / np.maximum(n_obs, 1), 0.0)
    ok = (w0 > 0) & (redundancy[:, None] > 0.2)
    if np.count_nonzero(ok) < 10:
        return np.ones(R)
    vals = (u2 / np.maximum(redundancy[:, None], 1e-6))[ok]
    # a point's squared residual is ~ chi^2 with 2 dof: median 1.386
    s2 = float(np.median(vals)) / 1.386
    return np.full(R, np.sqrt(s2) if np.isfinite(s2) and s2 > 0 else 1.0)


def inconsistent_references(
    pts: FixedPoints, obs: np.ndarray, w: np.ndarray, *, margin: float = 3.0
) -> dict[str, str]:
    """References whose apparent motion no camera motion shared with the others explains.

    A camera motion moves the images of fixed points nearly alike: two references a
    normalised distance ``d`` apart differ by the camera's roll and distance change times
    ``d`` (and less from perspective), so their difference stays within ``margin * (d +
    0.1)`` times the smaller one's own image motion plus six times their tracking noise
    (the larger of the tracker's stated one and the track's own white noise, from its
    spectrum: trackers understate it on real images). A "fixed" tag
    that moves (glued to the specimen) breaks this with every other reference; one whose
    every partner is inconsistent with it is returned. With two references that disagree,
    the one that is not the plane's (the first) is returned.

    Returns
    -------
    dict
        Name -> reason, for a warning.
    """
    R = len(pts.names)
    if R < 2:
        return {}
    f = pts.image.f_px
    shift = np.full((len(obs), R, 2), np.nan)
    stated = np.zeros(R)
    own = np.full(R, np.nan)
    centre = np.zeros((R, 2))
    for r in range(R):
        sel = pts.point_ref == r
        d = obs[:, sel] - pts.xy0[sel][None]
        ok = np.all(w[:, sel] > 0, axis=1)
        shift[ok, r] = d[ok].mean(axis=1)
        stated[r] = float(np.sqrt(np.median(1.0 / w[:, sel][w[:, sel] > 0]))) if ok.any() else 0.0
        v = [white_noise_var(np.nan_to_num(shift[:, r, k]), ok) for k in range(2)]
        if np.isfinite(v).any():
            own[r] = float(np.sqrt(np.nanmean(v)))
        centre[r] = pts.xy0[sel].mean(axis=0)
    # the tracker's stated noise, or the track's own white noise (its spectrum) if more, but
    # no more than the references' typical one (a reference that jumps is not "noisy")
    typical = float(np.nanmedian(own)) if np.isfinite(own).any() else 0.0
    noise = np.maximum(stated, np.nan_to_num(np.minimum(own, typical)))
    bad_pair = np.zeros((R, R), bool)
    info: dict[tuple[int, int], tuple[float, float]] = {}
    for a in range(R):
        for b in range(a + 1, R):
            ok = np.isfinite(shift[:, a, 0]) & np.isfinite(shift[:, b, 0])
            if np.count_nonzero(ok) < 5:
                continue
            ra = shift[ok, a] - np.median(shift[ok, a], axis=0)
            rb = shift[ok, b] - np.median(shift[ok, b], axis=0)
            diff = float(np.sqrt(np.mean(np.sum((ra - rb) ** 2, axis=1))))
            own = min(
                float(np.sqrt(np.mean(np.sum(ra**2, axis=1)))),
                float(np.sqrt(np.mean(np.sum(rb**2, axis=1)))),
            )
            dist = float(np.linalg.norm(centre[a] - centre[b]))
            floor = 6.0 * np.hypot(noise[a], noise[b]) + 0.05 / f
            allowed = margin * (dist + 0.1) * own + floor
            info[(a, b)] = (diff * f, allowed * f)
            bad_pair[a, b] = bad_pair[b, a] = diff > allowed
            if not bad_pair[a, b]:
                # a reference that moves for a while only (a track that latches onto the
                # specimen passing over it) is diluted in the whole record's RMS: the same
                # test on windows of the record
                wd, wa = _worst_window(ra, rb, margin * (dist + 0.1), floor)
                if wd > wa:
                    info[(a, b)] = (wd * f, wa * f)
                    bad_pair[a, b] = bad_pair[b, a] = True
    out: dict[str, str] = {}
    partners = [
        [b for b in range(R) if b != a and ((min(a, b), max(a, b)) in info)] for a in range(R)
    ]
    for a in range(R):
        if not partners[a] or not all(bad_pair[a, b] for b in partners[a]):
            continue
        if R == 2 and a == 0:
            continue  # two that disagree: keep the plane's reference
        worst = max(info[(min(a, b), max(a, b))][0] for b in partners[a])
        out[pts.names[a]] = (
            f"it moves relative to the other references ({worst:.2f} px RMS apart, more "
            "than any camera motion explains)"
            + (
                ": which of the two moves cannot be told, the plane's reference is kept"
                if R == 2
                else ""
            )
        )
    return out


#: Window of the windowed consistency test (valid samples; at least a tenth of the record).
CONSISTENCY_WINDOW = 30


def _worst_window(ra: np.ndarray, rb: np.ndarray, gain: float, floor: float) -> tuple[float, float]:
    """The window of ``ra``/``rb`` (shifts of two references about their record medians)
    whose RMS difference most exceeds what camera motion explains there (``gain`` times the
    smaller own RMS motion, plus ``floor``); returns ``(difference, allowed)`` of it."""
    n = len(ra)
    w = max(CONSISTENCY_WINDOW, n // 10)
    if n < 2 * w:
        return 0.0, 1.0
    best = (0.0, 1.0)
    for s in range(0, n - w + 1, max(1, w // 2)):
        da, db = ra[s : s + w], rb[s : s + w]
        diff = float(np.sqrt(np.mean(np.sum((da - db) ** 2, axis=1))))
        own = min(
            float(np.sqrt(np.mean(np.sum(da**2, axis=1)))),
            float(np.sqrt(np.mean(np.sum(db**2, axis=1)))),
        )
        allowed = gain * own + floor
        if diff - allowed > best[0] - best[1]:
            best = (diff, allowed)
    return best


def target_jacobians(X_targets: np.ndarray, z_c: float) -> np.ndarray:
    """``(T, 2, 6)`` image Jacobians at the targets' rest 3-D positions."""
    return interaction_matrix(X_targets, z_c)
