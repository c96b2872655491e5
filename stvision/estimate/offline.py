"""Offline estimation: forward Kalman filter + RTS smoother, with automatic process noise.

The public API of the offline estimator (the method: :mod:`stvision.estimate`). Its
steps live in private modules: the prepared record and the result types
(:mod:`~stvision.estimate._types`), the filter passes (:mod:`~stvision.estimate._passes`),
the noise search (:mod:`~stvision.estimate._tune`), the ``car`` model
(:mod:`~stvision.estimate._car`, :mod:`~stvision.estimate._whittle`) and the adaptive
process noise (:mod:`~stvision.estimate._adaptive`).
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from stvision.estimate._adaptive import adapt_poly
from stvision.estimate._car import CAR_EXTRA_PARAMS, car_bandwidth_hz, estimate_car
from stvision.estimate._kalman import StepTable
from stvision.estimate._models import MODELS
from stvision.estimate._noise import FinalModel, refit_noise
from stvision.estimate._passes import (
    filterpy_pass,
    final_pass,
    kalman_problem,
    model_steps_of,
    n_diffuse_of,
)
from stvision.estimate._result import (
    apply_fallback,
    build_result,
    coast_mask,
    keep_failed,
    log_fit,
)
from stvision.estimate._tune import tune, tune_ranked
from stvision.estimate._types import (
    N_DIFFUSE_CAR,
    Q_UNITS,
    EstimateResult,
    NoiseChoice,
    Prepared,
    bandwidth_from_q,
    prepare,
    q_from_bandwidth,
)
from stvision.estimate._whittle import axis_line_hz, regular_axis
from stvision.records import PlanePoint, State, nan_state

__all__ = [
    "Q_UNITS",
    "EstimateResult",
    "NoiseChoice",
    "bandwidth_from_q",
    "car_bandwidth_hz",
    "coast_mask",
    "estimate_states",
    "kalman_filter",
    "q_from_bandwidth",
    "smooth",
    "tune_noise",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Request:
    """What :func:`smooth`, :func:`kalman_filter` and :func:`estimate_states` ask for."""

    model: str
    q: float | np.ndarray | str | None
    bandwidth_hz: float | None
    tau_s: float
    coast_s: float
    backend: str
    smoothed: bool
    model_params: np.ndarray | None
    sigma_scale: float | str
    adaptive: bool
    noise: str = "auto"
    fallback: bool = True

    @property
    def auto_q(self) -> bool:
        """The process noise is fitted (neither ``q`` nor ``bandwidth_hz`` given)."""
        q = self.q
        return (q is None or (isinstance(q, str) and q == "auto")) and self.bandwidth_hz is None


def tune_noise(
    t_s: np.ndarray,
    z_mm: np.ndarray,
    sigma_mm: float | np.ndarray | None = None,
    valid: np.ndarray | None = None,
    *,
    model: Literal["ca", "cj", "singer"] = "cj",
    tau_s: float = 0.1,
    sigma_scale: float | Literal["auto"] = "auto",
) -> NoiseChoice:
    """Choose the process noise (and the measurement noise's scale) by maximum likelihood.

    Parameters as :func:`smooth`; with ``sigma_scale="auto"`` (default) or ``sigma_mm``
    None the measurement variances are fitted too (``r_scale`` the factor on the given
    variances). Returns a :class:`NoiseChoice` (per axis).
    """
    rec = prepare(t_s, z_mm, sigma_mm, valid, sigma_scale)
    F, Q1 = model_steps_of(rec, model, tau_s)
    return tune(rec, F, Q1, "auto", None)


def smooth(
    t_s: np.ndarray,
    z_mm: np.ndarray,
    sigma_mm: float | np.ndarray | None = None,
    valid: np.ndarray | None = None,
    *,
    model: Literal["auto", "car", "ca", "cj", "singer"] = "auto",
    q: float | np.ndarray | Literal["auto"] | None = "auto",
    bandwidth_hz: float | None = None,
    tau_s: float = 0.1,
    coast_s: float = 0.1,
    backend: Literal["numpy", "filterpy"] = "numpy",
    model_params: np.ndarray | None = None,
    sigma_scale: float | Literal["auto"] = "auto",
    adaptive: bool = True,
    noise: Literal["auto", "white"] = "auto",
    fallback: bool = True,
    report: bool = True,
) -> EstimateResult:
    """Zero-lag offline estimate: forward Kalman filter and Rauch-Tung-Striebel smoother.

    Parameters
    ----------
    t_s : ndarray, shape (N,)
        Sample times (s), non-decreasing; irregular steps and gaps are fine.
    z_mm : ndarray, shape (N,) or (N, D)
        Measured positions (mm); NaN marks a missing sample. Axes are independent.
    sigma_mm : float or ndarray, optional
        Measurement standard deviation per sample (scalar, ``(N,)`` or ``(N, D)``), e.g.
        the tracker's uncertainty. None: estimated from the data (maximum likelihood).
    valid : ndarray of bool, shape (N,) or (N, D), optional
        Samples to use (default: all finite ones).
    model : {"auto", "car", "cj", "ca", "singer"}
        ``"auto"`` (default): the ``car`` model (two damped second-order factors, fitted
        by Whittle maximum likelihood) or ``cj``, whichever has the higher likelihood of
        the innovations. ``cj``/``ca``: constant jerk / acceleration driven by white noise;
        ``singer``: Singer's model with correlation time ``tau_s`` (s).
    q : float, ndarray (D,), "auto" or None
        Process-noise PSD (units :data:`Q_UNITS`). ``"auto"``/None: maximum likelihood
        (see :mod:`stvision.estimate`). A fixed ``q`` with ``"auto"`` means ``cj``.
    bandwidth_hz : float, optional
        Instead of ``q``: the equivalent bandwidth (:func:`q_from_bandwidth`).
    coast_s : float
        Samples farther than this from the nearest measurement are flagged invalid.
    backend : {"numpy", "filterpy"}
        Vectorised implementation, or the (slower) reference using filterpy's
        ``KalmanFilter`` and ``rts_smoother`` (not for ``car``; ``auto`` then means ``cj``).
    model_params : ndarray, optional
        ``car`` with a fixed ``q``: ``(f1_hz, zeta1, f2_hz, zeta2)``, ``(4,)`` or ``(D, 4)``.
    sigma_scale : "auto" or float
        How to use ``sigma_mm``. ``"auto"`` (default): as *relative* weights, with a common
        factor per axis fitted by maximum likelihood together with the process noise
        (robust to trackers whose covariance is right in shape but not in scale);
        reported in :attr:`EstimateResult.sigma_scale`. A number: the sigmas times it are
        trusted as the absolute noise (``1.0``: as given). Ignored when ``sigma_mm`` is
        None. (With the ``car`` model and a fixed ``q`` the given scale is used.)
    adaptive : bool
        With ``q`` fitted (``"auto"``, numpy backend): also try a variance-adaptive
        process noise, ``q * rho(t)`` with ``rho`` the motion's local level fitted per
        frame of a few of the model's periods, and keep it where its exact likelihood
        beats the stationary model's by more than its degrees of freedom (AIC), so that
        records that rise, hold and decay (earthquake-like) are smoothed by their local
        signal power while stationary data keep one ``q``. Reported in
        :attr:`EstimateResult.adaptive` and :attr:`EstimateResult.q_scale_t`.
    noise : {"auto", "white"}
        ``"auto"`` (default, with a fitted ``q``): where the exact likelihood finds the
        measurement noise correlated (an AR(1) part) or its level periodic (a video
        codec's frame types), refit it by maximum likelihood
        (:mod:`stvision.estimate._noise`); reported in :attr:`EstimateResult.noise`.
        ``"white"``: white noise only (also with a given ``q`` or ``bandwidth_hz``).
    fallback : bool
        Replace the output of an axis that fails its self-checks
        (:attr:`EstimateResult.checks`) by its measured positions and differences of them
        (default True); False keeps the model's estimate (the checks are still reported).
    report : bool
        Log the noise fit's diagnostics (a WARNING per axis whose bandwidth hit the top of
        its search range). False when the caller reports them itself from
        :attr:`EstimateResult.search_edge`, e.g. once for many targets.

    Returns
    -------
    EstimateResult
    """
    request = _Request(
        model,
        q,
        bandwidth_hz,
        tau_s,
        coast_s,
        backend,
        True,
        model_params,
        sigma_scale,
        adaptive,
        noise,
        fallback,
    )
    return _estimate(t_s, z_mm, sigma_mm, valid, request, report=report)


#: The keyword options of :func:`smooth` that :func:`kalman_filter` shares, with their
#: defaults (one signature for both).
_SMOOTH_OPTIONS: dict[str, Any] = {
    name: par.default
    for name, par in inspect.signature(smooth).parameters.items()
    if par.kind is inspect.Parameter.KEYWORD_ONLY and name not in ("adaptive", "fallback")
}


def kalman_filter(
    t_s: np.ndarray,
    z_mm: np.ndarray,
    sigma_mm: float | np.ndarray | None = None,
    valid: np.ndarray | None = None,
    *,
    adaptive: bool = False,
    **options: Any,
) -> EstimateResult:
    """Causal (filtered, not smoothed) estimate over a whole record.

    Parameters and keyword options (``model``, ``q``, ``bandwidth_hz``, ``tau_s``,
    ``coast_s``, ``backend``, ``model_params``, ``sigma_scale``, ``noise``, ``report``) as
    :func:`smooth`, with its defaults; no fallback (the checks are reported). Validity
    is one-sided here: invalid more than ``coast_s`` after the last measurement.
    ``adaptive`` is off by default: its local
    level is fitted from the whole record (past and future samples), so the estimate
    would no longer be causal.
    """
    unknown = sorted(set(options) - set(_SMOOTH_OPTIONS))
    if unknown:
        raise TypeError(f"kalman_filter() got unexpected keyword arguments {unknown}")
    kw = {**_SMOOTH_OPTIONS, **options}
    report = kw.pop("report")
    request = _Request(**kw, smoothed=False, adaptive=adaptive, fallback=False)
    return _estimate(t_s, z_mm, sigma_mm, valid, request, report=report)


def estimate_states(
    points: Iterable[PlanePoint],
    *,
    model: Literal["auto", "car", "ca", "cj", "singer"] = "auto",
    q: float | Literal["auto"] | None = "auto",
    bandwidth_hz: float | None = None,
    tau_s: float = 0.1,
    coast_s: float = 0.1,
    smoothed: bool = True,
    min_points: int = 4,
    sigma_scale: float | Literal["auto"] = "auto",
    adaptive: bool | None = None,
    noise: Literal["auto", "white"] = "auto",
    fallback: bool = True,
) -> list[State]:
    """Turn plane points of many targets into states (one per input point, same order).

    Each target's points are estimated together (both axes), with the measurement
    standard deviations taken from the diagonal of ``cov_mm2`` (estimated from the data
    when they are NaN; the x-y correlation is ignored); ``sigma_scale`` as in
    :func:`smooth` (default: relative weights, scale fitted per axis). Points with
    ``valid=False`` or NaN coordinates are predicted through. A target with fewer than
    ``min_points`` valid points gets invalid NaN states. ``adaptive`` as in :func:`smooth`
    (default: on when ``smoothed``); ``noise`` and ``fallback`` as in :func:`smooth`
    (the fallback only when ``smoothed``).
    """
    request = _Request(
        model=model,
        q=q,
        bandwidth_hz=bandwidth_hz,
        tau_s=tau_s,
        coast_s=coast_s,
        backend="numpy",
        smoothed=smoothed,
        model_params=None,
        sigma_scale=sigma_scale,
        adaptive=smoothed if adaptive is None else adaptive,
        noise=noise,
        fallback=fallback and smoothed,
    )
    pts = list(points)
    out: list[State] = [None] * len(pts)  # type: ignore[list-item]
    groups: dict[str, list[int]] = {}
    for i, pt in enumerate(pts):
        groups.setdefault(pt.target, []).append(i)
    for target, idx in groups.items():
        idx = sorted(idx, key=lambda i: (pts[i].t_s, pts[i].frame))
        for i, state in zip(
            idx, _target_states(target, [pts[i] for i in idx], request, min_points), strict=True
        ):
            out[i] = state
    return out


def _target_states(
    target: str, pts: list[PlanePoint], request: _Request, min_points: int
) -> list[State]:
    """The states of one target's points (in time order) of :func:`estimate_states`."""
    t = np.array([pt.t_s for pt in pts], dtype=float)
    z = np.array([[pt.x_mm, pt.y_mm] for pt in pts], dtype=float)
    ok = np.array([bool(pt.valid) for pt in pts])
    cov = np.array([_diag2(pt.cov_mm2) for pt in pts])
    meas = ok[:, None] & np.isfinite(z)
    n_valid = int(np.count_nonzero(meas.all(axis=1)))
    if n_valid < min_points:
        log.warning("target %r: %d valid points, too few to estimate", target, n_valid)
        return [nan_state(pt.frame, pt.t_s, target) for pt in pts]
    sig = np.sqrt(cov)
    sigma = sig if np.any(np.isfinite(sig) & meas) else None
    res = _estimate(t, z, sigma, meas, request, report=True)
    log.debug("target %r: sigma scale %s, has signal %s", target, res.sigma_scale, res.has_signal)
    vv = res.valid.all(axis=1)
    out = []
    for j, pt in enumerate(pts):
        std = np.array(
            [
                res.x_std_mm[j, 0],
                res.x_std_mm[j, 1],
                res.v_std_mm_s[j, 0],
                res.v_std_mm_s[j, 1],
                res.a_std_mm_s2[j, 0],
                res.a_std_mm_s2[j, 1],
            ]
        )
        out.append(
            State(
                frame=pt.frame,
                t_s=pt.t_s,
                target=target,
                x_mm=float(res.x_mm[j, 0]),
                y_mm=float(res.x_mm[j, 1]),
                vx_mm_s=float(res.v_mm_s[j, 0]),
                vy_mm_s=float(res.v_mm_s[j, 1]),
                ax_mm_s2=float(res.a_mm_s2[j, 0]),
                ay_mm_s2=float(res.a_mm_s2[j, 1]),
                std=std,
                valid=bool(vv[j]),
            )
        )
    return out


def _diag2(cov) -> tuple[float, float]:
    c = np.asarray(cov, dtype=float)
    if c.shape == (2, 2):
        return float(c[0, 0]), float(c[1, 1])
    return float("nan"), float("nan")


def _estimate(t_s, z_mm, sigma_mm, valid, request: _Request, *, report: bool) -> EstimateResult:
    """The estimate of :func:`smooth` and :func:`kalman_filter` (``request.smoothed``):
    the white-noise fit, its noise refitted where its innovations are not white, the
    self-checks and the fallback of the axes that fail them."""
    if request.model not in (*MODELS, "auto"):
        raise ValueError(f"unknown model {request.model!r}; expected one of {(*MODELS, 'auto')}")
    rec = prepare(t_s, z_mm, sigma_mm, valid, request.sigma_scale)
    if not np.any(rec.measured):
        raise ValueError("no valid measurement")
    adaptive = bool(request.adaptive) and request.auto_q and request.backend == "numpy"
    if request.model == "car":
        res, fm = _estimate_car_model(rec, request, adaptive)
    else:
        res, fm = _estimate_kinematic(rec, request, adaptive)
    if fm is not None and request.noise == "auto" and request.auto_q:  # white or correlated
        res = refit_noise(rec, res, fm, smoothed=request.smoothed, coast_s=request.coast_s)
    if request.fallback:
        res = apply_fallback(rec, res)
    elif res.checks is not None:  # the output stays the estimate: flagged invalid
        res = keep_failed(rec, res)
    return log_fit(res) if report else res


_Fit = tuple[EstimateResult, FinalModel | None]


def _estimate_car_model(rec: Prepared, request: _Request, adaptive: bool) -> _Fit:
    """``model="car"``: fitted, or with the given ``model_params`` and ``q``."""
    if request.backend != "numpy":
        raise ValueError("the car model has the numpy backend only")
    auto_q = request.auto_q
    if not auto_q and request.model_params is None:
        raise ValueError("a fixed q for the car model needs model_params")
    car = estimate_car(
        rec,
        params=None if auto_q else request.model_params,
        q=None if auto_q else request.q,
        coast_s=request.coast_s,
        smoothed=request.smoothed,
        adaptive=adaptive,
    )
    if car is None:
        raise ValueError("too few regularly spaced samples to fit the car model (need 32)")
    return car


def _estimate_kinematic(rec: Prepared, request: _Request, adaptive: bool) -> _Fit:
    """``ca``, ``cj``, ``singer``; or ``auto``: ``cj``, or ``car`` where it fits better."""
    try_car = request.model == "auto" and request.auto_q and request.backend == "numpy"
    model = "cj" if request.model == "auto" else request.model
    F, Q1 = model_steps_of(rec, model, request.tau_s)
    if try_car:  # cj's likelihood for the ranking from the same pass
        choice, ll_rank = tune_ranked(
            rec, F, Q1, request.q, request.bandwidth_hz, rank_diffuse=N_DIFFUSE_CAR
        )
        car = _car_if_better(rec, request, choice, ll_rank, adaptive)
        if car is not None:
            return car
    else:
        choice = tune(rec, F, Q1, request.q, request.bandwidth_hz)
    log.debug("noise choice: %s", choice)
    return _finish(rec, F, Q1, choice, model, request, adaptive)


def _car_if_better(
    rec: Prepared, request: _Request, choice: NoiseChoice, ll_rank: np.ndarray, adaptive: bool
) -> _Fit | None:
    """The ``car`` estimate when its likelihood beats ``cj``'s (``ll_rank``, the same
    samples) by more than its extra parameters (AIC); else None.

    Axes where ``cj`` finds no motion above the noise get a quiet ``car`` model (a fit
    would only model the noise's periodogram: sharp spurious factors) and are left out
    of the ranking, unless their data hold a significant spectral line (a vibration that
    ``cj``, a random-motion model, takes for noise; :func:`axis_line_hz`). Both models
    are ranked stationary (the adaptive noise, tried on the winner, is not ranked here).
    """
    D = rec.n_axes
    quiet = {
        d: float(choice.r_mm2[d])
        for d in range(D)
        if choice.edge is not None
        and choice.edge[d] == "low"
        and not np.isfinite(axis_line_hz(regular_axis(rec, d), rec.step_s))
    }
    fit = estimate_car(
        rec,
        params=None,
        q=None,
        coast_s=request.coast_s,
        smoothed=request.smoothed,
        quiet=quiet,
        adaptive=adaptive,
    )
    if fit is None:
        return None
    car = fit[0]
    car_ll = car.loglik if car.loglik_stationary is None else car.loglik_stationary
    ll_cj = float(np.sum(ll_rank))
    ll_car = float(np.sum(car_ll))
    if quiet:  # quiet axes: nothing to rank, compare on the moving axes only
        moving = [d for d in range(D) if d not in quiet]
        ll_cj = float(np.sum(ll_rank[moving]))
        ll_car = float(np.sum(np.atleast_1d(car_ll)[moving]))
    extra = CAR_EXTRA_PARAMS * (D - len(quiet))
    log.debug("auto model: loglik car %.2f (%d more parameters), cj %.2f", ll_car, extra, ll_cj)
    return fit if ll_car - extra > ll_cj else None


def _finish(
    rec: Prepared,
    F: StepTable,
    Q1: StepTable,
    choice: NoiseChoice,
    model: str,
    request: _Request,
    adaptive: bool,
) -> _Fit:
    """The final pass of a ``ca``/``cj``/``singer`` estimate at the chosen noise."""
    axes = np.arange(rec.n_axes)
    smoothed = request.smoothed
    report = None
    fm = None
    if request.backend == "numpy":
        rho = None
        if adaptive:
            rho, report = adapt_poly(rec, F, Q1, choice, model, request.tau_s)
        problem = kalman_problem(rec, F, Q1, choice.q_psd, choice.r_scale, axes, q_scale_t=rho)
        fp, means, variances = final_pass(problem, smoothed=smoothed)
        ll = fp.loglik()
        nis = fp.sum_nis / np.maximum(fp.m, 1)
        innovations = (fp.nu, fp.S, n_diffuse_of(F))
        order = F.shape[-1]
        fm = FinalModel(
            problem,
            n_diffuse_of(F),
            np.ones(3),
            choice,
            lambda d, q_d, r_d: bandwidth_from_q(q_d, np.sqrt(r_d), rec.step_s, order),
            model,
            None,
            report,
        )
    elif request.backend == "filterpy":
        means, variances, ll, nis = filterpy_pass(rec, F, Q1, choice, smoothed=smoothed)
        innovations = None
    else:
        raise ValueError(f"backend must be 'numpy' or 'filterpy', got {request.backend!r}")
    res = build_result(
        rec,
        means,
        variances,
        choice,
        ll,
        nis,
        smoothed=smoothed,
        coast_s=request.coast_s,
        model=model,
        adaptive=report,
        innovations=innovations,
    )
    return res, fm
