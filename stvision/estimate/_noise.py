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

import numpy as np
from scipy import stats

from stvision.estimate._checks import PREDICTABLE_MAX, WHITE_P
from stvision.estimate._kalman import (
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
    "noise_model",
    "phase_pattern",
    "refit_noise",
    "with_phase",
]

PERIODS = tuple(range(2, 33))  # periods (samples) of a variance pattern tried
PHASE_P = 1e-6  # p-value (of the best period, before the multiple-test factor) to keep it
PHASE_MIN_RATIO = 1.5  # the phases' largest variance over their smallest, at least
PHASE_FACTORS = (0.05, 0.15, 0.4, 2.5)  # variance of the deviant phase over the others, tried
AR1_GRID = (0.3, 0.5, 0.65, 0.8, 0.9, 0.95)  # AR(1) coefficients per median step tried
WHITE_GRID = (0.02, 0.3)  # white shares of the noise variance tried with them
LEVEL_DECADES = 3.0  # process-noise level factors tried: 10^-3 .. 10^3 of the white fit's
LEVEL_POINTS = 7
LEVEL_FINE = 7
AIC_GAIN = 2.0  # log-likelihood gain per axis for the AR(1) model over the white one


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
    best = (0, None, 1.0)
    total = float(np.mean(e2)) if n else 1.0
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
        p = float(stats.chi2.sf(lr, G - 1))
        if p < best[2]:
            best = (G, var / total, p)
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
        out.append((period, g / np.mean(g)))
    return out


def with_phase(
    rec: Prepared, period: int, factors: np.ndarray | None
) -> tuple[Prepared, np.ndarray]:
    """The record with its variances times the phase factors, and ``s_k`` ``(N,)``."""
    N = rec.t_s.size
    if not period or factors is None:
        return rec, np.ones(N)
    k = np.rint((rec.t_s - rec.t_s[0]) / rec.step_s).astype(np.int64)
    gk = factors[k % period]
    return dataclasses.replace(rec, var_mm2=rec.var_mm2 * gk[:, None]), np.sqrt(gk)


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
    base: KalmanProblem, rec: Prepared, s_k: np.ndarray, cands: list[Candidate]
) -> KalmanProblem:
    """The problems of ``cands``: each the ``base`` problem ``src`` (on ``rec``'s variances,
    phase-scaled) with its process noise times ``level`` and the AR(1) noise state
    appended (see the module)."""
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
    F = np.zeros((rows, K, n + 1, n + 1))
    F[:, :, :n, :n] = F0.table[:, src]
    a = phi[None, :] ** (dt_row[:, None] / rec.step_s)
    F[:, :, n, n] = a
    Q = np.zeros((rows, K, n + 1, n + 1))
    Q[:, :, :n, :n] = Q0.table[:, src]
    Qc = np.zeros((rows, K, n + 1, n + 1))
    Qc[:, :, n, n] = (1.0 - a * a) * ((1.0 - white) * r0)[None, :]
    H = np.zeros((N, n + 1))
    H[:, 0] = 1.0
    H[:, n] = s_k
    x0 = np.zeros((K, n + 1))
    x0[:, :n] = base.x0[src]
    P0 = np.zeros((K, n + 1, n + 1))
    P0[:, :n, :n] = base.P0[src]
    P0[:, n, n] = (1.0 - white) * r0
    return KalmanProblem(
        StepTable(F, F0.index),
        StepTable(Q, F0.index),
        base.qscale[src] * level * scale,
        H,
        Columns(rec.z_mm, cols),
        Columns(rec.var_mm2, cols, rv * white),
        Columns(rec.measured, cols),
        x0,
        P0,
        Qc=StepTable(Qc, F0.index),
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


def _grid(B0: int, order: int) -> list[Candidate]:
    levels = 10.0 ** np.linspace(-LEVEL_DECADES, LEVEL_DECADES, LEVEL_POINTS)
    noise = [(0.0, 1.0)] + [(p, w) for p in AR1_GRID for w in WHITE_GRID]
    return [Candidate(b, float(lv), p, w) for b in range(B0) for p, w in noise for lv in levels]


def _scores(problem: KalmanProblem, n_diffuse: int, concentrated: np.ndarray):
    fp = kalman_forward(problem, store=False, n_diffuse=n_diffuse)
    ll_plain = fp.loglik()
    ll_conc, c = fp.concentrated()
    return np.where(concentrated, ll_conc, ll_plain), np.where(concentrated, c, 1.0)


def fit_ar1(
    base: KalmanProblem,
    rec: Prepared,
    s_k: np.ndarray,
    n_diffuse: int,
    concentrated: np.ndarray,
) -> NoiseFit:
    """The AR(1) noise of every problem of ``base`` by maximum likelihood (see the module).

    ``concentrated`` ``(B0,)``: the problem's noise scale is fitted (else trusted).
    """
    B0 = base.shape[1]
    cands = _grid(B0, base.n_states)
    ll, c = _scores(
        augmented(base, rec, s_k, cands), n_diffuse, concentrated[[x.src for x in cands]]
    )
    white = np.full(B0, -np.inf)
    c_white = np.ones(B0)
    best: list[int] = [-1] * B0
    for i, x in enumerate(cands):
        if x.phi == 0.0 and x.level == 1.0:
            white[x.src], c_white[x.src] = ll[i], c[i]
        if best[x.src] < 0 or ll[i] > ll[best[x.src]]:
            best[x.src] = i
    # refine the level at the best noise of each problem: a fine grid and a parabola
    step = 2.0 * LEVEL_DECADES / (LEVEL_POINTS - 1)
    fine = []
    for b in range(B0):
        x = cands[best[b]]
        lv = np.log10(x.level) + np.linspace(-step, step, LEVEL_FINE)
        fine += [Candidate(b, float(10.0**v), x.phi, x.white) for v in lv]
    llf, cf = _scores(
        augmented(base, rec, s_k, fine), n_diffuse, concentrated[[x.src for x in fine]]
    )
    chosen, scale, loglik = [], np.ones(B0), np.full(B0, -np.inf)
    for b in range(B0):
        sl = slice(b * LEVEL_FINE, (b + 1) * LEVEL_FINE)
        j = int(np.argmax(llf[sl]))
        cand = fine[sl][j]
        if ll[best[b]] > llf[sl][j]:
            cand, j_ll, j_c = cands[best[b]], ll[best[b]], c[best[b]]
        else:
            j_ll, j_c = llf[sl][j], cf[sl][j]
        chosen.append(cand)
        scale[b], loglik[b] = j_c, j_ll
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


def needs_refit(res: EstimateResult) -> bool:
    """Some axis' innovations are not white (the first self-check failed)."""
    c = res.checks
    if c is None:
        return False
    return bool(np.any((c.ljung_box_p < WHITE_P) & (c.predictable > PREDICTABLE_MAX)))


def refit_noise(
    rec: Prepared, res: EstimateResult, fm: FinalModel, *, smoothed: bool, coast_s: float
) -> EstimateResult:
    """The estimate with the noise refitted (periodic variance, AR(1) part; see the
    module), or ``res`` when neither is found."""
    x = np.asarray(res.x_mm, dtype=float).reshape(rec.z_mm.shape)
    resid = np.where(rec.measured, rec.z_mm - x, np.nan)
    period, factors, _ = phase_pattern(rec.t_s, resid, rec.step_s)
    base = fm.problem
    conc = ~rec.sigma_trusted[base.z.cols]
    best = None
    for per, fac in [(0, None)] + _pattern_candidates(period, factors):
        rec2, s_k = with_phase(rec, per, fac)
        fit = fit_ar1(base, rec2, s_k, fm.n_diffuse, conc)
        ll = np.where(fit.better, fit.loglik, fit.loglik_white)
        score = float(np.sum(ll)) - (1.0 if per else 0.0)  # AIC: the pattern's factor
        if best is None or score > best[0]:
            best = (score, per, fac, rec2, s_k, fit)
    _, period, factors, rec2, s_k, fit = best
    if not period and not np.any(fit.better):
        return res
    final = [
        Candidate(b, x_.level, x_.phi, x_.white, float(fit.scale[b]))
        if fit.better[b]
        else Candidate(b, 1.0, 0.0, 1.0, float(fit.scale_white[b]))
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
        adaptive=fm.adaptive,
        innovations=(fp.nu, fp.S, fm.n_diffuse),
        white_share=noise.white_share,
    )
    return dataclasses.replace(out, noise=noise)
