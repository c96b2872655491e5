"""Assembling an :class:`~stvision.estimate.EstimateResult` and logging its diagnostics."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from stvision.estimate._checks import AxisChecks, axis_checks, difference_derivatives
from stvision.estimate._types import EstimateResult, NoiseChoice, Prepared

__all__ = [
    "AdaptiveReport",
    "apply_fallback",
    "build_result",
    "coast_mask",
    "keep_failed",
    "log_fit",
    "run_checks",
]

log = logging.getLogger(__name__)


def coast_mask(
    t_s: np.ndarray, measured: np.ndarray, coast_s: float, *, two_sided: bool
) -> np.ndarray:
    """Validity from the time to the last (and, when ``two_sided``, next) measurement.

    ``measured`` is ``(N,)`` or ``(N, D)``; the result has its shape.
    """
    t = np.asarray(t_s, dtype=float)
    meas = np.asarray(measured, dtype=bool)
    if meas.ndim == 2:
        return np.stack(
            [coast_mask(t, meas[:, d], coast_s, two_sided=two_sided) for d in range(meas.shape[1])],
            axis=1,
        )
    tm = t[meas]
    if tm.size == 0:
        return np.zeros(t.shape, dtype=bool)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(t))))
    idx = np.searchsorted(tm, t, side="right")
    last = np.where(idx > 0, tm[np.maximum(idx - 1, 0)], -np.inf)
    ok = (t - last) <= coast_s + tol
    if two_sided:
        nxt = np.where(idx < tm.size, tm[np.minimum(idx, tm.size - 1)], np.inf)
        ok |= (nxt - t) <= coast_s + tol
    return ok


@dataclass(frozen=True)
class AdaptiveReport:
    """The adaptive process noise's outcome per axis (``(D,)``; ``q_scale_t`` ``(N, D)``
    or None when no axis is adaptive)."""

    used: np.ndarray
    loglik_stationary: np.ndarray
    q_scale_t: np.ndarray | None = None


def _has_signal(rec: Prepared, choice: NoiseChoice, edge: np.ndarray) -> np.ndarray:
    """(D,) bool: the bandwidth exceeds the record's frequency resolution (1 / span)."""
    signal = np.zeros(rec.n_axes, dtype=bool)
    for d in range(rec.n_axes):
        tm = rec.t_s[rec.measured[:, d]]
        span = float(tm[-1] - tm[0]) if tm.size > 1 else 0.0
        res_hz = 1.0 / span if span > 0 else np.inf
        signal[d] = bool(choice.bandwidth_hz[d] > res_hz) and edge[d] != "low"
    return signal


def build_result(
    rec: Prepared,
    means: np.ndarray,
    variances: np.ndarray,
    choice: NoiseChoice,
    loglik: np.ndarray,
    nis: np.ndarray,
    *,
    smoothed: bool,
    coast_s: float,
    model: str,
    params: np.ndarray | None = None,
    adaptive: AdaptiveReport | None = None,
    innovations: tuple[np.ndarray, np.ndarray, int] | None = None,
    white_share: np.ndarray | None = None,
) -> EstimateResult:
    """The result of the axes' moments ``(N, D, >= 3)`` (means and variances of position,
    velocity and acceleration), shaped as the input (``(N,)`` for one axis given as such).

    ``innovations`` ``(nu, S, n_diffuse)``, the forward filter's innovations and their
    variances ``(N, D)``: the self-checks (:attr:`EstimateResult.checks`) are run on them;
    ``white_share`` ``(D,)``: the white part of the measurement noise's variance (1: all).
    """
    std = np.sqrt(np.maximum(variances, 0.0))
    valid = coast_mask(rec.t_s, rec.measured, coast_s, two_sided=smoothed)
    sigma = np.where(rec.measured, np.sqrt(rec.var_mm2 * choice.r_scale[None, :]), np.nan)
    D = rec.n_axes
    scale = np.where(rec.sigma_given, np.sqrt(choice.r_scale) * rec.sigma_factor, np.nan)
    edge = np.full(D, "", dtype=object) if choice.edge is None else np.asarray(choice.edge)
    signal = _has_signal(rec, choice, edge)
    one = rec.one_axis

    def series(a: np.ndarray) -> np.ndarray:  # (N, D) -> (N,) for one axis
        return a[:, 0] if one else a

    def number(a) -> float | np.ndarray:  # (D,) -> float for one axis
        return float(a[0]) if one else np.asarray(a)

    def flag(a: np.ndarray):  # (D,) -> its element for one axis
        return a[0] if one else a

    return EstimateResult(
        t_s=rec.t_s,
        x_mm=series(means[..., 0]),
        v_mm_s=series(means[..., 1]),
        a_mm_s2=series(means[..., 2]),
        x_std_mm=series(std[..., 0]),
        v_std_mm_s=series(std[..., 1]),
        a_std_mm_s2=series(std[..., 2]),
        valid=series(valid),
        model=model,
        q_psd=number(choice.q_psd),
        sigma_mm=series(sigma),
        bandwidth_hz=number(choice.bandwidth_hz),
        loglik=number(loglik),
        nis_mean=number(nis),
        smoothed=smoothed,
        model_params=None if params is None else flag(params),
        sigma_scale=number(scale),
        has_signal=flag(signal),
        search_edge=flag(edge),
        adaptive=None if adaptive is None else flag(np.asarray(adaptive.used, dtype=bool)),
        q_scale_t=(
            None
            if adaptive is None or adaptive.q_scale_t is None
            else series(np.asarray(adaptive.q_scale_t, dtype=float))
        ),
        loglik_stationary=None if adaptive is None else number(adaptive.loglik_stationary),
        checks=None
        if innovations is None
        else run_checks(rec, means, variances, choice, edge, innovations, white_share),
    )


def run_checks(
    rec: Prepared,
    means: np.ndarray,
    variances: np.ndarray,
    choice: NoiseChoice,
    edge: np.ndarray,
    innovations: tuple[np.ndarray, np.ndarray, int],
    white_share: np.ndarray | None = None,
) -> AxisChecks:
    """The self-checks of the moments ``(N, D, >= 1)`` fitted with ``choice``."""
    nu, S, n_diffuse = innovations
    prior = np.where(rec.sigma_given, np.sqrt(rec.median_var_mm2()) / rec.sigma_factor, np.nan)
    return axis_checks(
        nu,
        S,
        n_diffuse,
        rec.z_mm,
        rec.measured,
        means[..., 0],
        variances[..., 0],
        rec.var_mm2 * choice.r_scale[None, :],
        prior_sigma_mm=prior,
        scale_fitted=~rec.sigma_trusted,
        resolved=np.asarray(edge) != "high",
        white_share=white_share,
        moving=_has_signal(rec, choice, np.asarray(edge)),
    )


def log_fit(res: EstimateResult) -> EstimateResult:
    """Log the noise fit's diagnostics: WARNING only where they degrade the estimate."""
    edge = np.atleast_1d(np.asarray(res.search_edge, dtype=object))
    signal = np.atleast_1d(np.asarray(res.has_signal, dtype=bool))
    bw = np.atleast_1d(np.asarray(res.bandwidth_hz, dtype=float))
    for d in range(edge.size):
        if edge[d] == "high":
            log.warning(
                "axis %d: maximum-likelihood bandwidth at the upper edge of the search range "
                "(%.3g Hz, model %s): the estimate is hardly smoothed; the measurement noise "
                "may be under-stated (use sigma_scale='auto') or the motion not resolved by "
                "the frame rate",
                d,
                bw[d],
                res.model,
            )
        elif not signal[d]:
            log.info("axis %d: no motion above the measurement noise (model %s)", d, res.model)
    return res


def apply_fallback(rec: Prepared, res: EstimateResult) -> EstimateResult:
    """``res`` with each axis that failed its self-checks replaced by its measured positions
    (the fitted noise as their standard deviation) and velocity and acceleration from
    central differences of them (NaN where the motion is not resolved by the frame rate):
    :attr:`AxisChecks.fallback` says which (:mod:`~stvision.estimate._checks`)."""
    checks = res.checks
    if checks is None or not np.any(checks.fallback != ""):
        return res
    N, D = rec.z_mm.shape
    arrays = {
        k: np.array(getattr(res, k), dtype=float).reshape(N, D)
        for k in ("x_mm", "v_mm_s", "a_mm_s2", "x_std_mm", "v_std_mm_s", "a_std_mm_s2")
    }
    valid = np.array(res.valid, dtype=bool).reshape(N, D)
    sigma = np.array(res.sigma_mm, dtype=float).reshape(N, D)
    for d in range(D):
        what = checks.fallback[d]
        if not what:
            continue
        m = rec.measured[:, d]
        arrays["x_mm"][:, d] = np.where(m, rec.z_mm[:, d], np.nan)
        arrays["x_std_mm"][:, d] = np.where(m, sigma[:, d], np.nan)
        valid[:, d] = m
        if what == "measured":
            v, a, vs, as_ = difference_derivatives(rec.t_s, rec.z_mm[:, d], m, sigma[:, d])
        else:
            v = a = vs = as_ = np.full(N, np.nan)
        arrays["v_mm_s"][:, d], arrays["a_mm_s2"][:, d] = v, a
        arrays["v_std_mm_s"][:, d], arrays["a_std_mm_s2"][:, d] = vs, as_
    one = rec.one_axis
    shaped = {k: (a[:, 0] if one else a) for k, a in arrays.items()}
    return dataclasses.replace(res, valid=valid[:, 0] if one else valid, **shaped)


def keep_failed(rec: Prepared, res: EstimateResult) -> EstimateResult:
    """``res`` with its estimate kept on every axis (no fallback asked for):
    :attr:`AxisChecks.fallback` ``""`` everywhere; :attr:`AxisChecks.passed` still says
    which axes are not consistent with their data."""
    checks = res.checks
    if checks is None:
        return res
    none = np.full(rec.n_axes, "", dtype=object)
    return dataclasses.replace(res, checks=dataclasses.replace(checks, fallback=none))
