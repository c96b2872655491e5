"""The ``car`` model's offline estimate: Whittle fit, ranking by the exact likelihood, passes.

Per axis, the Whittle fit (:mod:`stvision.estimate._whittle`) gives local optima from
several starts; the exact (time-domain, prediction-error) likelihood on the real time
stamps ranks them. The chosen models of all axes then run in one filter and smoother
pass, in scaled coordinates (state ``i`` in mm / T^i: well-conditioned covariances),
with the adaptive process noise (:mod:`stvision.estimate._adaptive`) when asked.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from stvision.estimate._adaptive import Candidates, candidates, car_gain2_of, choose_level
from stvision.estimate._kalman import (
    Checkpoints,
    Columns,
    ForwardPass,
    KalmanProblem,
    StepTable,
    kalman_checkpoints,
    kalman_forward,
    kalman_smooth,
)
from stvision.estimate._models import car_stationary_cov, car_steps
from stvision.estimate._noise import FinalModel
from stvision.estimate._passes import measurement_row, problem_priors
from stvision.estimate._result import AdaptiveReport, build_result
from stvision.estimate._types import N_DIFFUSE_CAR, EstimateResult, NoiseChoice, Prepared
from stvision.estimate._whittle import (
    CAR_F_MIN_HZ,
    car_gain2,
    car_psd,
    car_whittle_multi,
    regular_axis,
)

__all__ = ["CAR_EXTRA_PARAMS", "CAR_LL_TIE", "CarModel", "car_bandwidth_hz", "estimate_car"]

log = logging.getLogger(__name__)

CAR_EXTRA_PARAMS = 4  # car has 4 more free parameters per axis than cj (AIC penalty)
CAR_LL_TIE = 2.0  # exact log-likelihood units within which candidates count as tied
CAR_STATES = 6


def car_bandwidth_hz(params: np.ndarray, q: float, r_mm2: float, dt_s: float) -> float:
    """Frequency at which the ``car`` model's position PSD meets the noise floor ``r dt``."""
    f = np.exp(np.linspace(np.log(0.01), np.log(0.5 / dt_s), 2000))
    above = car_psd(params, q, f) >= r_mm2 * dt_s
    if not np.any(above):
        return float(f[0])
    return float(f[np.flatnonzero(above)[-1]])


@dataclass(frozen=True)
class CarModel:
    """One axis' ``car`` model and its steps in scaled coordinates (state i in mm / T^i).

    ``params`` ``(f1_hz, zeta1, f2_hz, zeta2)``, ``q_psd`` (mm^2/s^11), ``r_mm2`` the
    measurement variance it was fitted with, ``r_scale`` the factor on the prepared
    variances, ``F``, ``Q1`` the transitions and unit process noise per distinct step.
    """

    axis: int
    params: np.ndarray
    q_psd: float
    r_mm2: float
    r_scale: float
    F: StepTable
    Q1: StepTable

    @classmethod
    def on(cls, rec: Prepared, axis: int, params: np.ndarray, q_psd, r_mm2, r_scale) -> CarModel:
        """The model on the record's steps."""
        F, Q1 = car_steps(rec.dt_s, params)
        g = rec.step_s ** np.arange(F.shape[-1])  # well-conditioned covariances
        Fg = F.with_table(F.table * (g[:, None] / g[None, :]))
        return cls(
            axis, params, q_psd, r_mm2, r_scale, Fg, Q1.with_table(Q1.table * np.outer(g, g))
        )


def _car_prior(P0: np.ndarray, params, qs) -> np.ndarray:
    """The ``car`` prior: acceleration and its derivatives at their stationary covariance.

    ``P0`` (B, 6, 6) is the diffuse prior of
    :func:`~stvision.estimate._passes.problem_priors`; position and velocity keep it. The
    model's acceleration is stationary, so its own covariance is the exact prior (a
    diffuse one lets the first samples' noise into the first accelerations).
    """
    P0 = P0.copy()
    P0[:, 2:, :] = 0.0
    P0[:, :, 2:] = 0.0
    for b, (params_b, q_b) in enumerate(zip(params, qs, strict=True)):
        P0[b, 2:, 2:] = car_stationary_cov(params_b, float(q_b))
    return P0


def _stack_steps(tables) -> StepTable:
    """One :class:`StepTable` ``(N, B, n, n)`` of ``B`` of them on the same steps."""
    index = tables[0].index
    for t_ in tables[1:]:
        if t_.index is not index and not np.array_equal(t_.index, index):
            raise ValueError("step tables on different steps")
    return StepTable(np.stack([t_.table for t_ in tables], axis=1), index)


def _car_problem(rec: Prepared, models: list[CarModel], rho: np.ndarray | None) -> KalmanProblem:
    """The filter's problem of several ``car`` models (column ``b`` for ``models[b]``) with
    levels ``rho (N, B)`` (None: stationary), in scaled coordinates."""
    n = CAR_STATES
    g = rec.step_s ** np.arange(n)
    cols = np.array([m.axis for m in models], dtype=int)
    qv = np.array([float(m.q_psd) for m in models])
    rv = np.array([float(m.r_scale) for m in models])
    x0, P0 = problem_priors(rec, rv, cols, n)
    if rho is not None:
        rho = np.asarray(rho, dtype=float)
    P0 = _car_prior(P0, [m.params for m in models], qv if rho is None else qv * rho[0])
    return KalmanProblem(
        _stack_steps([m.F for m in models]),
        _stack_steps([m.Q1 for m in models]),
        qv,
        measurement_row(n),
        Columns(rec.z_mm, cols),
        Columns(rec.var_mm2, cols, rv),
        Columns(rec.measured, cols),
        x0 * g,
        P0 * np.outer(g, g),
        qscale_t=None if rho is None or np.all(rho == 1.0) else rho,
    )


def _car_forward(rec: Prepared, models: list[CarModel], rho: np.ndarray | None) -> ForwardPass:
    """The likelihood of several ``car`` models in one pass (no moments stored)."""
    problem = _car_problem(rec, models, rho)
    return kalman_forward(problem, store=False, n_diffuse=N_DIFFUSE_CAR)


def _car_checkpoints(rec: Prepared, models: list[CarModel], rho: np.ndarray) -> Checkpoints:
    """The checkpointed forward pass of several ``car`` models (smooth the chosen ones from
    it, then divide by ``g``)."""
    return kalman_checkpoints(_car_problem(rec, models, rho), n_diffuse=N_DIFFUSE_CAR)


@dataclass(frozen=True)
class _CarPass:
    """Outcome of the final pass per axis: likelihood sums and moments ``(N, D, 3)``."""

    loglik: np.ndarray
    sum_nis: np.ndarray
    m: np.ndarray
    means: np.ndarray
    variances: np.ndarray
    nu: np.ndarray | None = None  # innovations (N, D) and their variances, for the checks
    S: np.ndarray | None = None


def _car_smooth(
    rec: Prepared, models: list[CarModel], rho: np.ndarray | None, *, smoothed: bool
) -> _CarPass:
    """The smoothed (or filtered) moments of several ``car`` models, in mm units."""
    n = CAR_STATES
    g = rec.step_s ** np.arange(n)
    problem = _car_problem(rec, models, rho)
    fp, xs, Pd = kalman_smooth(
        problem, smoothed=smoothed, states=3, n_diffuse=N_DIFFUSE_CAR, store_innovations=True
    )
    g3 = g[:3]
    return _CarPass(fp.loglik(), fp.sum_nis, fp.m, xs / g3, Pd / (g3 * g3), fp.nu, fp.S)


@dataclass
class _Scored:
    model: CarModel
    bandwidth_hz: float
    loglik: float = float("nan")


def _select_axes(
    rec: Prepared, axes: list[int], zgs: list[np.ndarray], r_noms: np.ndarray
) -> list[CarModel]:
    """Car model of each axis: Whittle local optima ranked by the exact likelihood.

    The Whittle fit weighs every periodogram bin alike, so a sharp, weakly damped factor
    near Nyquist fitted to the noise can win it; the exact (time-domain, prediction-error)
    likelihood on the real time stamps ranks the candidates instead, and among those
    within :data:`CAR_LL_TIE` of the best the one with the lowest equivalent bandwidth is
    kept (the data cannot tell them apart; the smoother one leaks less noise into the
    acceleration). All axes: one batched Whittle search, one scoring pass.
    """
    fits = [
        (zg, float(r), bool(rec.sigma_trusted[d]))
        for d, zg, r in zip(axes, zgs, r_noms, strict=True)
    ]
    all_cands = car_whittle_multi(rec.step_s, fits)
    per_axis: list[list[_Scored]] = []
    for d, cands, r_nom in zip(axes, all_cands, r_noms, strict=True):
        scored = []
        seen: list[np.ndarray] = []
        for params, q_psd, r_mm2, _ in cands:
            key = np.log(np.r_[params, q_psd, r_mm2])
            if any(np.max(np.abs(key - k_)) < 1e-9 for k_ in seen):
                continue  # the same optimum from another start: same score
            seen.append(key)
            model = CarModel.on(rec, d, params, q_psd, r_mm2, r_mm2 / float(r_nom))
            bw_hz = car_bandwidth_hz(params, q_psd, r_mm2, rec.step_s)
            scored.append(_Scored(model, bw_hz))
        per_axis.append(scored)
    # the exact likelihood of every distinct candidate of every axis: one filter pass
    lls = iter(_car_forward(rec, [s.model for scored in per_axis for s in scored], None).loglik())
    out = []
    for d, scored in zip(axes, per_axis, strict=True):
        for s in scored:
            ll = float(next(lls))
            s.loglik = ll if np.isfinite(ll) else -np.inf  # NaN: numerically broken
        best = max(s.loglik for s in scored)
        tied = [s for s in scored if s.loglik >= best - CAR_LL_TIE]
        chosen = min(tied, key=lambda s: s.bandwidth_hz)
        log.debug(
            "axis %d: car candidates (ll, bw) %s",
            d,
            [(round(s.loglik, 1), round(s.bandwidth_hz, 1)) for s in scored],
        )
        out.append(chosen.model)
    return out


def _quiet_model(rec: Prepared, d: int, r_mm2: float) -> tuple[np.ndarray, float]:
    """Critically damped factors at the record's frequency resolution and the ``q`` that
    puts the spectrum at the noise floor there (an axis without motion)."""
    tm = rec.t_s[rec.measured[:, d]]
    f_q = max(CAR_F_MIN_HZ, 1.0 / max(float(tm[-1] - tm[0]), rec.step_s))
    params = np.array([f_q, 1.0, f_q, 1.0])
    q = float(r_mm2 * rec.step_s / car_gain2(params, np.array([2.0 * np.pi * f_q]))[0])
    return params, q


def _car_models(
    rec: Prepared,
    params: np.ndarray | None,
    q: float | np.ndarray | None,
    quiet: dict[int, float],
    r_nom: np.ndarray,
) -> list[CarModel] | None:
    """Each axis' model: fitted (``params`` None), quiet, or the given ``params`` and ``q``.
    None when an axis to fit has too few samples."""
    D = rec.n_axes
    fitted: dict[int, CarModel] = {}
    if params is None:  # the axes to fit: all at once (one Whittle batch, one scoring pass)
        fit_axes = [d for d in range(D) if d not in quiet]
        zgs = [regular_axis(rec, d) for d in fit_axes]
        if any(zg is None for zg in zgs):
            return None
        if fit_axes:
            fitted = dict(
                zip(fit_axes, _select_axes(rec, fit_axes, zgs, r_nom[fit_axes]), strict=True)
            )
    models = []
    for d in range(D):
        if params is None and d in quiet:
            params_d, q_d = _quiet_model(rec, d, quiet[d])
            r_d = quiet[d]
        elif params is None:
            models.append(fitted[d])
            continue
        else:
            pp = np.asarray(params, dtype=float)
            params_d = pp.reshape(-1, 4)[d if pp.size > 4 else 0]
            q_d = float(np.broadcast_to(np.asarray(q, dtype=float).reshape(-1), (D,))[d])
            r_d = float(r_nom[d])
        models.append(CarModel.on(rec, d, params_d, q_d, r_d, r_d / r_nom[d]))
    return models


def _adapt_car(
    rec: Prepared, models: list[CarModel], quiet: dict[int, float], *, smoothed: bool
) -> tuple[np.ndarray, AdaptiveReport, _CarPass | None]:
    """The adaptive process noise of the moving axes: candidates of every axis scored in
    one pass. Returns the levels ``(N, D)``, the report and, when ``smoothed``, the final
    pass (the other axes' stationary models ride along in the candidates' pass, so that
    it holds every axis' final model, smoothed from its checkpoints without filtering
    again)."""
    N, D = rec.t_s.size, rec.n_axes
    used = np.zeros(D, dtype=bool)
    ll_stat = np.full(D, np.nan)
    rho_all = np.ones((N, D))
    moving = [d for d in range(D) if d not in quiet]
    cand: dict[int, Candidates] = {}
    for d in moving:
        params = models[d].params
        gain2 = car_gain2_of(params)
        f_lo = float(min(params[0], params[2]))  # the lower factor's frequency
        cand[d] = candidates(rec, d, gain2, 2, models[d].q_psd, models[d].r_mm2, f_lo)
    owner = [d for d in moving for _ in cand[d].levels]
    rhos = [c for d in moving for c in cand[d].levels]
    if smoothed:
        owner += [d for d in range(D) if d not in moving]
        rhos += [np.ones(N)] * (D - len(moving))
    batch = [models[d] for d in owner]
    if smoothed:
        ck = _car_checkpoints(rec, batch, np.stack(rhos, axis=1))
        fp = ck.fp
    elif owner:
        fp = _car_forward(rec, batch, np.stack(rhos, axis=1))
    lls = fp.loglik() if owner else np.zeros(0)
    col = np.array([owner.index(d) if d in owner else -1 for d in range(D)])
    for d in moving:
        k = len(cand[d].levels)
        best, ll_stat[d] = choose_level(d, cand[d], lls[col[d] : col[d] + k])
        if best:
            rho_all[:, d], used[d] = cand[d].levels[best], True
            col[d] += best
    final = None
    if smoothed:
        g3 = rec.step_s ** np.arange(3)
        x, P = ck.smooth(col, states=3)
        final = _CarPass(fp.loglik()[col], fp.sum_nis[col], fp.m[col], x / g3, P / (g3 * g3))
    report = AdaptiveReport(used, ll_stat, rho_all if used.any() else None)
    return rho_all, report, final


def estimate_car(
    rec: Prepared,
    *,
    params: np.ndarray | None,
    q: float | np.ndarray | None,
    coast_s: float,
    smoothed: bool,
    quiet: dict[int, float] | None = None,
    adaptive: bool = False,
) -> tuple[EstimateResult, FinalModel] | None:
    """``car`` estimate of every axis (None when an axis has too few samples to fit).

    ``params`` None: fitted (Whittle, ranked by the exact likelihood), else the given
    ``(f1_hz, zeta1, f2_hz, zeta2)`` (``(4,)`` or ``(D, 4)``) with the given ``q``.
    ``quiet`` maps axes without motion above the noise to their measurement variance
    (mm^2): they get critically damped factors at the record's frequency resolution and
    the ``q`` that puts the model's spectrum at the noise floor there (no fit).
    ``adaptive``: try the variance-adaptive process noise on the other axes. Returns the
    estimate and its final pass (:class:`~stvision.estimate._noise.FinalModel`).
    """
    quiet = quiet or {}
    D = rec.n_axes
    r_nom = rec.median_var_mm2()
    models = _car_models(rec, params, q, quiet, r_nom)
    if models is None:
        return None
    report = final = None
    rho = None
    if adaptive:
        rho, report, final = _adapt_car(rec, models, quiet, smoothed=smoothed)
    if final is None:  # the final pass of every axis (unless the candidates' pass gave it)
        final = _car_smooth(rec, models, rho, smoothed=smoothed)
    problem = _car_problem(rec, models, rho)
    if final.nu is None:  # the candidates' pass keeps no innovations: filter the chosen ones
        fp = kalman_forward(problem, store=False, n_diffuse=0, store_innovations=True)
        final = dataclasses.replace(final, nu=fp.nu, S=fp.S)
    qs, rs, ll, nis, bw = (np.empty(D) for _ in range(5))
    pars = np.empty((D, 4))
    for d, model in enumerate(models):
        pars[d], qs[d], rs[d] = model.params, model.q_psd, model.r_scale
        ll[d] = float(final.loglik[d])
        nis[d] = float(final.sum_nis[d] / max(final.m[d], 1))
        bw[d] = car_bandwidth_hz(model.params, model.q_psd, model.r_mm2, rec.step_s)
        log.debug(
            "axis %d: car params %s, q %.4g, r %.4g, loglik %.2f",
            d,
            model.params,
            model.q_psd,
            model.r_mm2,
            ll[d],
        )
    if report is not None:  # axes not tried (quiet): their stationary model is the final one
        ll_stat = report.loglik_stationary
        report = AdaptiveReport(
            report.used, np.where(np.isnan(ll_stat), ll, ll_stat), report.q_scale_t
        )
    edge = np.where(bw >= 0.45 / rec.step_s, "high", "").astype(object)
    edge[list(quiet)] = "low"
    choice = NoiseChoice(qs, rs, r_nom * rs, bw, ll, "Whittle ML (car)", edge)
    g3 = rec.step_s ** np.arange(3)
    fm = FinalModel(
        problem,
        N_DIFFUSE_CAR,
        g3,
        choice,
        lambda d, q_d, r_d: car_bandwidth_hz(models[d].params, q_d, r_d, rec.step_s),
        "car",
        pars,
        report,
    )
    res = build_result(
        rec,
        final.means,
        final.variances,
        choice,
        ll,
        nis,
        smoothed=smoothed,
        coast_s=coast_s,
        model="car",
        params=pars,
        adaptive=report,
        innovations=(final.nu, final.S, N_DIFFUSE_CAR),
    )
    return res, fm
