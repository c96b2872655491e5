"""Measurement noise that is not white: an AR(1) part and a periodic (frame-type) variance.

Video compression makes the tracker's error correlated from frame to frame (motion-
compensated prediction carries a frame's error into the next) and its level periodic
(intra-coded frames, every group of pictures, have less error). A white-noise model then
takes the slow part of the noise for motion and states too small an uncertainty. Where the
self-checks (:mod:`stvision.estimate._checks`) find the innovations of the white model not
white, the noise is refitted:

1. **Periodic variance.** The smoothed residual ``e_k = z_k - x_k`` of the white model,
   normalised per axis, is split by phase ``k mod G`` for periods ``G`` =
   :data:`PERIODS`; the likelihood ratio of one variance per phase against one for all
   (Bartlett 1937; ``chi^2_{G-1}``) picks the period with the smallest p-value, kept when
   it is below :data:`PHASE_P` (over all periods tried) and the phases' variances differ by
   more than :data:`PHASE_MIN_RATIO`. The variances of the samples are then multiplied by
   their phase's factor ``g`` (mean 1), shared by the axes (a property of the video).
2. **AR(1) part.** The state of every axis' model is augmented with a noise state ``c``,
   ``c_k = phi^(dt/T) c_{k-1} + eta_k``, measured as ``z_k = p_k + s_k c_k + w_k`` (``s_k``
   the square root of the phase factor, ``w`` white with ``white_share`` of the noise
   variance). ``phi``, ``white_share`` and the process noise's level (a factor on the white
   fit's, the model's shape held) are fitted by the exact likelihood of the innovations
   on a grid (every candidate of every axis in one filter pass), the common noise scale
   concentrated out where it is not trusted; a parabola refines the level. An axis keeps
   the white model unless the AR(1) one gains more than :data:`AIC_GAIN` in
   log-likelihood (Akaike: two more parameters).

References
----------
Bartlett, M. S. (1937). Properties of sufficiency and statistical tests. Proc. R. Soc.
Lond. A 160, 268-282 (the test of equal variances).
Harvey, A. C. (1989). Forecasting, Structural Time Series Models and the Kalman Filter.
Cambridge University Press, ch. 3 (state augmentation for serially correlated noise).
Bar-Shalom, Y., Li, X. R., Kirubarajan, T. (2001). Estimation with Applications to
Tracking and Navigation. Wiley, ch. 8.3 (coloured measurement noise).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import stats

from stvision.estimate._checks import PREDICTABLE_MAX, WHITE_P
from stvision.estimate._kalman import (
    SCALE_MIN,
    Columns,
    KalmanProblem,
    StepTable,
    kalman_forward,
    kalman_smooth,
)
from stvision.estimate._result import AdaptiveReport, build_result
from stvision.estimate._types import EstimateResult, NoiseChoice, NoiseModel, Prepared

__all__ = [
    "AIC_GAIN",
    "AR1_GRID",
    "PERIODS",
    "Candidate",
    "FinalModel",
    "NoiseFit",
    "augmented",
    "fit_ar1",
    "needs_refit",
    "refit_axes",
    "noise_model",
    "phase_pattern",
    "refit_noise",
    "with_phase",
]

PERIODS = tuple(range(2, 33))  # periods (samples) of a variance pattern tried
PHASE_P = 1e-6  # p-value (of the best period, before the multiple-test factor) to keep it
PHASE_MIN_RATIO = 1.5  # the phases' largest variance over their smallest, at least
PHASE_FACTORS = (0.05, 0.1, 0.2, 0.4, 2.5)  # variance of the deviant phase over the others
AR1_GRID = (0.3, 0.5, 0.65, 0.8, 0.9, 0.95)  # AR(1) coefficients per median step tried
WHITE_GRID = (0.02, 0.3)  # white shares of the noise variance tried with them
COARSE_LEVELS = tuple(10.0 ** np.array([-1.5, -0.5, 0.5]))  # process-noise levels (factors
# on the white fit's) of the coarse grid, then a fine grid around the best:
FINE_DECADES = 0.5  # +- this many decades,
LEVEL_FINE = 5  # this many levels, with the neighbouring AR(1) coefficients
AIC_GAIN = 2.0  # log-likelihood gain per axis for the AR(1) model over the white one
SCREEN_NOISES = ((0.8, 0.3), (0.95, 0.02))  # the screen's AR(1) noises, at the levels ...
SCREEN_LEVELS = tuple(10.0 ** np.array([-1.5, -0.5]))  # ... (a noise that takes up part
# of the motion's fitted level)
SWITCH_GAIN = 10.0  # log-likelihood gain of the stationary AR(1) model over the stationary
# white one that makes an axis with an adaptive (white-noise) level stationary with AR(1)


class Phase(NamedTuple):
    """A frame-type pattern per sample: ``scale`` ``s_k`` (the square root of the phase's
    variance factor) and ``intra``, the samples of the deviant phase whose noise is
    independent of the others' (an intra-coded frame: the AR(1) part restarts into it and
    out of it)."""

    scale: np.ndarray
    intra: np.ndarray

    @classmethod
    def none(cls, n: int) -> Phase:
        return cls(np.ones(n), np.zeros(n, dtype=bool))


def phase_pattern(
    t_s: np.ndarray, resid: np.ndarray, step_s: float
) -> tuple[int, np.ndarray | None, float]:
    """``(period, factors, p)``: the variance pattern of the residuals ``resid (N, D)``
    (NaN: not measured), or ``(0, None, p)`` when none is significant (see the module).

    ``factors`` ``(period,)`` has mean 1 over the phases; phase ``i`` holds the samples
    ``k`` with ``round((t_k - t_0) / step_s) % period == i``.
    """
    k = np.rint((t_s - t_s[0]) / step_s).astype(np.int64)
    r = np.asarray(resid, dtype=float)
    ok = np.isfinite(r)
    scale = np.array(
        [np.mean(r[ok[:, d], d] ** 2) if ok[:, d].any() else 1.0 for d in range(r.shape[1])]
    )
    u2 = np.where(ok, r * r / np.maximum(scale, 1e-300), np.nan)
    rows = np.isfinite(u2).any(axis=1)
    e2 = np.nanmean(u2[rows], axis=1)
    kk = k[rows]
    n = e2.size
    total = float(np.mean(e2)) if n else 1.0
    tried: list[tuple[int, np.ndarray, float]] = []
    for G in PERIODS:
        if n < 16 * G:
            break
        ph = kk % G
        cnt = np.bincount(ph, minlength=G)
        if np.any(cnt < 8):
            continue
        var = np.bincount(ph, weights=e2, minlength=G) / cnt
        # Bartlett's statistic on mean squares (zero-mean residuals)
        lr = n * np.log(total) - float(np.sum(cnt * np.log(np.maximum(var, 1e-300))))
        tried.append((G, var, lr))
    best = (0, None, 1.0)
    if tried:
        ps = stats.chi2.sf([x[2] for x in tried], [x[0] - 1 for x in tried])
        i = int(np.argmin(ps))
        best = (tried[i][0], tried[i][1] / total, float(ps[i]))
    G, g, p = best
    if (
        g is None
        or p * len(PERIODS) > PHASE_P
        or np.max(g) / max(np.min(g), 1e-12) < PHASE_MIN_RATIO
    ):
        return 0, None, p
    return G, g / np.mean(g), p


def _pattern_candidates(period: int, factors: np.ndarray | None) -> list:
    """Patterns to score by likelihood: the most deviant phase of the detected pattern at
    the factors :data:`PHASE_FACTORS` against the other phases.

    The smoothed residual locates the pattern but not its level: a frame with less error
    than its neighbours (an intra-coded one between correlated predicted ones) shows a
    *larger* residual, the smoother following its neighbours' common error. The level is
    left to the likelihood.
    """
    if not period or factors is None:
        return []
    dev = int(np.argmax(np.abs(np.log(factors) - np.mean(np.log(factors)))))
    out = []
    for gamma in PHASE_FACTORS:
        g = np.ones(period)
        g[dev] = gamma
        out.append((period, g / np.mean(g), dev))
    return out


def with_phase(
    rec: Prepared, period: int, factors: np.ndarray | None, dev: int | None = None
) -> tuple[Prepared, Phase]:
    """The record with its variances times the phase factors, and the :class:`Phase` of
    its samples (``dev``: the deviant phase, whose noise is independent)."""
    N = rec.t_s.size
    if not period or factors is None:
        return rec, Phase.none(N)
    k = np.rint((rec.t_s - rec.t_s[0]) / rec.step_s).astype(np.int64)
    gk = factors[k % period]
    intra = (k % period == dev) if dev is not None else np.zeros(N, dtype=bool)
    return dataclasses.replace(rec, var_mm2=rec.var_mm2 * gk[:, None]), Phase(np.sqrt(gk), intra)


def _as_steps(a, n_problems: int) -> StepTable:
    """``a`` (ndarray or StepTable, shared or per problem) as a per-problem StepTable."""
    if not isinstance(a, StepTable):
        a = StepTable(np.asarray(a), np.arange(np.asarray(a).shape[0]))
    tab = a.table
    if tab.ndim == 3:
        tab = np.broadcast_to(tab[:, None], (tab.shape[0], n_problems, *tab.shape[1:]))
    return StepTable(tab, a.index)


def _row_steps(index: np.ndarray, dt_s: np.ndarray, rows: int) -> np.ndarray:
    """The step (s) of each row of a step table (0 for rows of no step)."""
    out = np.zeros(rows)
    first = np.full(rows, -1)
    seen = np.unique(index, return_index=True)
    first[seen[0]] = seen[1]
    has = first >= 0
    out[has] = dt_s[first[has]]
    return out


@dataclass(frozen=True)
class Candidate:
    """One noise candidate of problem ``src``: level factor, AR(1) coefficient, white share
    and a common scale of all its noise (the concentrated one, once fitted)."""

    src: int
    level: float
    phi: float
    white: float
    scale: float = 1.0


def augmented(
    base: KalmanProblem, rec: Prepared, s_k: Phase, cands: list[Candidate]
) -> KalmanProblem:
    """The problems of ``cands``: each the ``base`` problem ``src`` (on ``rec``'s variances,
    phase-scaled) with its process noise times ``level`` and the AR(1) noise state
    appended (see the module); the state restarts (from its stationary variance) on the
    steps into and out of the intra samples of ``s_k``."""
    N, B0 = base.shape
    n = base.n_states
    K = len(cands)
    src = np.array([c.src for c in cands], dtype=int)
    phi = np.array([c.phi for c in cands])
    white = np.array([c.white for c in cands])
    level = np.array([c.level for c in cands])
    scale = np.array([c.scale for c in cands])
    F0 = _as_steps(base.F, B0)
    Q0 = _as_steps(base.Qa, B0)
    if not np.array_equal(F0.index, Q0.index):
        raise ValueError("transitions and process noise on different steps")
    rows = F0.table.shape[0]
    dt_row = _row_steps(F0.index, rec.dt_s, rows)
    cols = base.z.cols[src]
    rv = (base.R.scale[src] if base.R.scale is not None else np.ones(K)) * scale
    r0 = np.array([float(np.median(rec.var_mm2[rec.measured[:, d], d])) for d in cols]) * rv
    index = F0.index
    restart = s_k.intra | np.r_[False, s_k.intra[:-1]]
    restart[0] = False
    if np.any(restart):  # the restarting steps: rows of their own (after the others)
        index = np.where(restart, index + rows, index)
        dt_row = np.r_[dt_row, dt_row]
        F0 = StepTable(np.concatenate([F0.table, F0.table]), index)
        Q0 = StepTable(np.concatenate([Q0.table, Q0.table]), index)
    a = phi[None, :] ** (dt_row[:, None] / rec.step_s)
    if np.any(restart):
        a[rows:] = 0.0
    rows = F0.table.shape[0]
    F = np.zeros((rows, K, n + 1, n + 1))
    F[:, :, :n, :n] = F0.table[:, src]
    F[:, :, n, n] = a
    Q = np.zeros((rows, K, n + 1, n + 1))
    Q[:, :, :n, :n] = Q0.table[:, src]
    Qc = np.zeros((rows, K, n + 1, n + 1))
    Qc[:, :, n, n] = (1.0 - a * a) * ((1.0 - white) * r0)[None, :]
    H = np.zeros((N, n + 1))
    H[:, 0] = 1.0
    H[:, n] = s_k.scale
    x0 = np.zeros((K, n + 1))
    x0[:, :n] = base.x0[src]
    P0 = np.zeros((K, n + 1, n + 1))
    P0[:, :n, :n] = base.P0[src]
    P0[:, n, n] = (1.0 - white) * r0
    return KalmanProblem(
        StepTable(F, index),
        StepTable(Q, index),
        base.qscale[src] * level * scale,
        H,
        Columns(rec.z_mm, cols),
        Columns(rec.var_mm2, cols, rv * white),
        Columns(rec.measured, cols),
        x0,
        P0,
        Qc=StepTable(Qc, index),
        qscale_t=None if base.qscale_t is None else np.asarray(base.qscale_t)[:, src],
    )


@dataclass(frozen=True)
class NoiseFit:
    """The AR(1) refit per problem of the base (``(B0,)``): the chosen candidates, the
    concentrated scale ``c`` of each (1 where trusted), the log-likelihood of each, and
    whether the AR(1) model beat the white one (by :data:`AIC_GAIN`)."""

    chosen: list[Candidate]
    scale: np.ndarray
    loglik: np.ndarray
    loglik_white: np.ndarray
    better: np.ndarray
    scale_white: np.ndarray


def _scores(problem: KalmanProblem, n_diffuse: int, concentrated: np.ndarray):
    fp = kalman_forward(problem, store=False, n_diffuse=n_diffuse)
    ll_plain = fp.loglik()
    ll_conc, c = fp.concentrated()
    return np.where(concentrated, ll_conc, ll_plain), np.where(concentrated, c, 1.0)


def _score(base, rec, s_k, cands, n_diffuse, concentrated) -> tuple[np.ndarray, np.ndarray]:
    """Log-likelihood and concentrated scale of each candidate (one filter pass)."""
    if not cands:
        return np.zeros(0), np.zeros(0)
    src = [x.src for x in cands]
    return _scores(augmented(base, rec, s_k, cands), n_diffuse, concentrated[src])


def _coarse(which: np.ndarray, noises, levels) -> list[Candidate]:
    """The white noise at the fitted level of every problem, and the AR(1) ``noises`` at
    the ``levels`` of the problems ``which``."""
    out = []
    for b, fit in enumerate(which):
        out.append(Candidate(b, 1.0, 0.0, 1.0))
        if fit:
            out += [Candidate(b, float(lv), p, w) for p, w in noises for lv in levels]
    return out


def _fine(x: Candidate) -> list[Candidate]:
    """Levels around ``x``'s, with its and the neighbouring AR(1) coefficients."""
    i = AR1_GRID.index(x.phi)
    phis = AR1_GRID[max(0, i - 1) : i + 2]
    lv = np.log10(x.level) + np.linspace(-FINE_DECADES, FINE_DECADES, LEVEL_FINE)
    return [Candidate(x.src, float(10.0**v), p, x.white) for p in phis for v in lv]


def fit_ar1(
    base: KalmanProblem,
    rec: Prepared,
    s_k: Phase,
    n_diffuse: int,
    concentrated: np.ndarray,
    which: np.ndarray | None = None,
    *,
    screen: bool = False,
) -> NoiseFit:
    """The AR(1) noise of every problem of ``base`` by maximum likelihood (see the module).

    ``concentrated`` ``(B0,)``: the problem's noise scale is fitted (else trusted);
    ``which`` ``(B0,)``: the problems to fit (default all; the others are scored white).
    A coarse grid (every AR(1) noise of :data:`AR1_GRID` x :data:`WHITE_GRID` at the
    levels :data:`COARSE_LEVELS`), then a fine one around the best (the levels within
    :data:`FINE_DECADES`, the neighbouring coefficients). ``screen``: the coarse grid of
    the :data:`SCREEN_NOISES` at the :data:`SCREEN_LEVELS` only (a test for correlation,
    no refinement).
    """
    B0 = base.shape[1]
    which = np.ones(B0, dtype=bool) if which is None else np.asarray(which, dtype=bool)
    if screen:
        cands = _coarse(which, SCREEN_NOISES, SCREEN_LEVELS)
    else:
        cands = _coarse(which, [(p, w) for p in AR1_GRID for w in WHITE_GRID], COARSE_LEVELS)
    ll, c = _score(base, rec, s_k, cands, n_diffuse, concentrated)
    white = np.full(B0, -np.inf)
    c_white = np.ones(B0)
    best: list[int] = [-1] * B0
    for i, x in enumerate(cands):
        if x.phi == 0.0:
            white[x.src], c_white[x.src] = ll[i], c[i]
        if best[x.src] < 0 or ll[i] > ll[best[x.src]]:
            best[x.src] = i
    chosen = [cands[best[b]] for b in range(B0)]
    loglik = np.array([ll[best[b]] for b in range(B0)])
    scale = np.array([c[best[b]] for b in range(B0)])
    fine = [] if screen else [f for x in chosen if x.phi > 0 for f in _fine(x)]
    llf, cf = _score(base, rec, s_k, fine, n_diffuse, concentrated)
    for i, x in enumerate(fine):
        if llf[i] > loglik[x.src]:
            chosen[x.src], loglik[x.src], scale[x.src] = x, llf[i], cf[i]
    better = (loglik - white > AIC_GAIN) & np.array([x.phi > 0 for x in chosen])
    return NoiseFit(chosen, scale, loglik, white, better, c_white)


def noise_model(fit: NoiseFit, period: int, factors: np.ndarray | None) -> NoiseModel:
    """The :class:`~stvision.estimate._types.NoiseModel` of a fit (white where not better)."""
    phi = np.array([x.phi if b else 0.0 for x, b in zip(fit.chosen, fit.better, strict=True)])
    white = np.array([x.white if b else 1.0 for x, b in zip(fit.chosen, fit.better, strict=True)])
    return NoiseModel(phi, white, period, factors)


@dataclass(frozen=True)
class FinalModel:
    """The white-noise estimate's final pass, as needed to refit its noise.

    ``problem`` the final problems (one per axis, ``B = D``), ``n_diffuse`` their diffuse
    start, ``unscale`` ``(3,)`` what the means of ``(p, v, a)`` are divided by (scaled
    coordinates), ``choice`` the noise chosen, ``bandwidth(d, q_psd, r_mm2)`` the
    equivalent bandwidth (Hz), and what :func:`~stvision.estimate._result.build_result`
    needs besides (``model``, ``params``, ``adaptive``).
    """

    problem: KalmanProblem
    n_diffuse: int
    unscale: np.ndarray
    choice: NoiseChoice
    bandwidth: Callable[[int, float, float], float]
    model: str
    params: np.ndarray | None = None
    adaptive: AdaptiveReport | None = None


def refit_axes(res: EstimateResult) -> np.ndarray:
    """``(D,)`` bool: the axes whose innovations are not white (the first self-check)."""
    c = res.checks
    if c is None:
        return np.zeros(0, dtype=bool)
    with np.errstate(invalid="ignore"):
        return (c.ljung_box_p < WHITE_P) & (c.predictable > PREDICTABLE_MAX)


def needs_refit(res: EstimateResult) -> bool:
    """Some axis' innovations are not white (the first self-check failed)."""
    return bool(np.any(refit_axes(res)))


def refit_noise(
    rec: Prepared, res: EstimateResult, fm: FinalModel, *, smoothed: bool, coast_s: float
) -> EstimateResult:
    """The estimate with the noise refitted (periodic variance, AR(1) part; see the
    module), or ``res`` when neither is found."""
    x = np.asarray(res.x_mm, dtype=float).reshape(rec.z_mm.shape)
    resid = np.where(rec.measured, rec.z_mm - x, np.nan)
    period, factors, _ = phase_pattern(rec.t_s, resid, rec.step_s)
    # Where the white-noise model's level is adaptive, it takes part of a correlated
    # noise's slow component for motion, and leaves innovations nearly white; an AR(1)
    # noise on top of it then absorbs motion that the level leaves (its likelihood still
    # wins). So: a screen of the exact likelihood on the model as fitted (the adaptive
    # level kept) decides which axes have a correlated noise (or a frame-type pattern)
    # that the level does not explain; those are refitted stationary with the noise model,
    # the others keep their estimate.
    conc = ~rec.sigma_trusted[fm.problem.z.cols]
    best = None
    white0 = None
    for per, fac, dev in [(0, None, None)] + _pattern_candidates(period, factors):
        rec2, s_k = with_phase(rec, per, fac, dev)
        fit = fit_ar1(fm.problem, rec2, s_k, fm.n_diffuse, conc, screen=True)
        ll = np.maximum(fit.loglik, fit.loglik_white)
        if white0 is None:
            white0 = fit.loglik_white  # white, no pattern: the model as fitted
        score = float(np.sum(ll)) - (1.0 if per else 0.0)  # AIC: the pattern's factor
        if best is None or score > best[0]:
            best = (score, per, fac, dev, ll)
    _, period, factors, dev, ll = best
    which = ll - white0 > SWITCH_GAIN
    if not np.any(which):
        return res
    rho = fm.problem.qscale_t
    if rho is not None:
        rho = np.where(which[None, :], 1.0, rho)
        rho = None if np.all(rho == 1.0) else rho
    base = dataclasses.replace(fm.problem, qscale_t=rho)
    rec2, s_k = with_phase(rec, period, factors, dev)
    fit = fit_ar1(base, rec2, s_k, fm.n_diffuse, conc, which)
    # the other axes: white at their level (and adaptive profile), under the pattern
    other = fit_ar1(base, rec2, s_k, fm.n_diffuse, conc, np.zeros(rec.n_axes, dtype=bool))
    fit = NoiseFit(
        [x if which[x.src] else Candidate(x.src, 1.0, 0.0, 1.0) for x in fit.chosen],
        np.where(which, fit.scale, other.scale_white),
        np.where(which, fit.loglik, other.loglik_white),
        np.where(which, fit.loglik_white, other.loglik_white),
        fit.better & which,
        np.where(which, fit.scale_white, other.scale_white),
    )
    # the refit's scale multiplies the first fit's: the product at least SCALE_MIN
    floor = SCALE_MIN / np.asarray(fm.choice.r_scale, dtype=float)
    final = [
        Candidate(b, x_.level, x_.phi, x_.white, max(float(fit.scale[b]), floor[b]))
        if fit.better[b]
        else Candidate(b, 1.0, 0.0, 1.0, max(float(fit.scale_white[b]), floor[b]))
        for b, x_ in enumerate(fit.chosen)
    ]
    problem = augmented(base, rec2, s_k, final)
    fp, xs, Pd = kalman_smooth(
        problem, n_diffuse=fm.n_diffuse, smoothed=smoothed, states=3, store_innovations=True
    )
    noise = noise_model(fit, period, factors)
    g = fm.unscale
    ch = fm.choice
    level = np.array([c.level for c in final])
    scale = np.array([c.scale for c in final])
    q_psd = ch.q_psd * level * scale
    r_scale = ch.r_scale * scale
    r_mm2 = rec2.median_var_mm2() * r_scale
    bw = np.array([fm.bandwidth(d, q_psd[d], r_mm2[d]) for d in range(rec.n_axes)])
    edge = np.array(ch.edge if ch.edge is not None else [""] * rec.n_axes, dtype=object)
    edge = np.where(bw >= 0.45 / rec.step_s, "high", np.where(edge == "high", "", edge))
    ll = fp.loglik()
    adaptive = fm.adaptive  # the refitted axes are stationary (see above)
    if adaptive is not None:
        used = np.asarray(adaptive.used, dtype=bool) & ~which
        ll_stat = np.where(which, ll, adaptive.loglik_stationary)
        adaptive = AdaptiveReport(used, ll_stat, rho if used.any() else None)
    choice = NoiseChoice(
        q_psd, r_scale, r_mm2, bw, ll, ch.method + ", ML AR(1) noise", edge.astype(object)
    )
    out = build_result(
        rec2,
        xs / g,
        Pd / (g * g),
        choice,
        ll,
        fp.sum_nis / np.maximum(fp.m, 1),
        smoothed=smoothed,
        coast_s=coast_s,
        model=fm.model,
        params=fm.params,
        adaptive=adaptive,
        innovations=(fp.nu, fp.S, fm.n_diffuse),
        white_share=noise.white_share,
    )
    return dataclasses.replace(out, noise=noise)
