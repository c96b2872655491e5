"""Self-checks of a fitted estimate, per axis, and the defensible fallback where one fails.

A smoother is only as good as its model of the motion and of the noise. Three checks per
axis test that model against the data it was fitted to (Bar-Shalom et al. 2001, ch. 5.4;
Harvey 1989, ch. 5.4):

whiteness
    The forward filter's standardised innovations ``u_k = nu_k / sqrt(S_k)`` of a model
    that fits are white. The Ljung-Box statistic ``Q = n (n + 2) sum_l rho_l^2 / (n - l)``
    over ``h`` lags is ``chi^2_h`` (Ljung & Box 1978); its p-value is reported. Long
    records reject any misfit, however small, so an axis fails only when also the
    *predictable share* of the innovations' variance (``1 - prod_l (1 - phi_ll^2)``, the
    partial autocorrelations ``phi_ll`` of the Durbin-Levinson recursion) exceeds
    :data:`PREDICTABLE_MAX`: the model leaves that much of the data's structure unused,
    e.g. a signal it took for noise, or correlated noise taken for motion. A share above
    :data:`PREDICTABLE_MAX` first calls for a noise model with correlation
    (:mod:`stvision.estimate._noise`), and is a warning if it stays; above
    :data:`PREDICTABLE_FAIL` the axis fails, unless a given noise level (the tracker's
    sigma) confirms the fitted one within :data:`PRIOR_CONFIRM`: a deterministic motion
    (a pure sine) leaves correlated innovations in a random-motion model while its
    smoothed estimate is right, and only the noise level tells it from a signal taken
    for noise.
normalised innovation squared (NIS)
    ``mean(u_k^2)`` is ``chi^2_m / m`` for ``m`` innovations; its two-sided 99.9 % band is
    reported. Where the noise level is fitted (its scale concentrated out of the
    likelihood) the mean is 1 by construction: the band then tests only a noise level that
    was given and trusted, and the local NIS (windows of :data:`NIS_WINDOW` innovations)
    tests that the level holds over the record.
residual
    The smoothed positions' residual against the measurements, ``e_k = z_k - x_k``, has
    variance ``R_k - P_k`` (the fitted noise less the smoothed position's variance; the
    smoothed error is orthogonal to the data, for a correlated noise model too).
    ``sum(e_k^2) / sum(R_k - P_k)`` above :data:`RESIDUAL_BAND` means the smoother moved
    the positions by more than the fitted noise explains (a failure); below it, the noise
    is overstated (a warning). Locally: the largest standardised residual beyond the
    Bonferroni bound of the record (at least :data:`PEAK_MIN_SIGMA`), or a run of
    :data:`BURST_WINDOW` innovations whose squares sum beyond :data:`BURST_FAIL` times
    their ``chi^2`` bound (the model did not follow a fast move), fails the axis (beyond
    the bound itself: a warning). Given a prior noise level (the
    tracker's sigma), a fitted noise above :data:`PRIOR_MAX` times it means motion was
    taken for noise (and on an axis without motion, a white one above
    :data:`PRIOR_WHITE_MAX` times it).

An axis failing a check keeps its measured positions (with the fitted noise as their
standard deviation), and velocity and acceleration from central differences of them
(their standard deviations from the same noise); where the motion is not resolved by the
frame rate (the fitted bandwidth at Nyquist) velocity and acceleration are NaN. The reason
is named per axis.

References
----------
Ljung, G. M., Box, G. E. P. (1978). On a measure of lack of fit in time series models.
Biometrika 65(2), 297-303.
Bar-Shalom, Y., Li, X. R., Kirubarajan, T. (2001). Estimation with Applications to
Tracking and Navigation. Wiley, ch. 5.4 (filter consistency: NIS, whiteness).
Harvey, A. C. (1989). Forecasting, Structural Time Series Models and the Kalman Filter.
Cambridge University Press, ch. 5.4 (diagnostic checking).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = [
    "MIN_CHECK_SAMPLES",
    "NIS_WINDOW",
    "PREDICTABLE_FAIL",
    "PREDICTABLE_MAX",
    "PEAK_P",
    "PRIOR_CONFIRM",
    "PRIOR_MAX",
    "PRIOR_WHITE_MAX",
    "RESIDUAL_BAND",
    "WHITE_P",
    "BURST_P",
    "BURST_FAIL",
    "BURST_WINDOW",
    "AxisChecks",
    "axis_checks",
    "difference_derivatives",
    "ljung_box",
]

WHITE_P = 1e-3  # Ljung-Box p-value below which the innovations are not white ...
PREDICTABLE_MAX = 0.05  # ... and more than this share of their variance predictable: the
# noise is refitted (correlated noise) and, if it stays so, a warning ...
PREDICTABLE_FAIL = 0.2  # ... and above this share the axis fails (the model misses the data)
RESIDUAL_BAND = (0.5, 2.0)  # sum (z - x)^2 / sum (R - P) outside this: residual inconsistent
PRIOR_MAX = 10.0  # fitted noise sigma above this times the given (tracker's) sigma: fails
PRIOR_WHITE_MAX = 3.0  # on an axis where no motion is found, a fitted white noise above
# this times the given sigma fails too: a motion at the frame rate's limit (broadband to
# Nyquist) looks like white noise, and only the tracker's noise level tells it (on moving
# axes of compressed video the fitted noise is up to ~5x the tracker's and right)
PRIOR_CONFIRM = 2.0  # within this factor of the given sigma the fitted noise is confirmed
NIS_WINDOW = 256  # innovations per window of the local NIS (fewer on short records) ...
NIS_WINDOWS_MIN = 8  # ... so that there are at least this many windows of >= 32
NIS_LOCAL_MAX = 0.25  # warn when more than this share of windows leave their 99.9 % band
PEAK_P = 1e-3  # a residual beyond the Bonferroni bound at this level: the model lost the motion
PEAK_MIN_SIGMA = 7.0
BURST_WINDOW = 5  # consecutive residuals summed by the burst check ...
BURST_P = 1e-7  # ... against the chi^2 bound at this level (Bonferroni over the windows)
BURST_FAIL = 1.2  # the axis fails above this many times the bound (a warning above 1):
# compressed video's heavy-tailed errors reach 1.13x where the model follows the motion
# (the table of mp4v scenes of 12 s: acceleration 2.2-3.4 % kept, 9.8 % RMS from the
# fallback's central differences), motion that the frame rate does not resolve 1.29-2.2x
# (the recorded building video at 20 frames/s)
MIN_CHECK_SAMPLES = 32  # fewer innovations: whiteness and NIS are not tested (reported) ...
MIN_RESIDUAL_SAMPLES = 8  # ... the residual and the prior noise level down to this many
NIS_P = 1e-3  # two-sided band of the NIS: its 0.05 % and 99.95 % points


@dataclass(frozen=True)
class AxisChecks:
    """Self-checks of an estimate, per axis (arrays ``(D,)``; :mod:`~stvision.estimate._checks`).

    Attributes
    ----------
    n : ndarray of int
        Innovations checked (after the diffuse start).
    lags : ndarray of int
        Lags of the Ljung-Box statistic.
    ljung_box_p : ndarray
        Its p-value (small: not white).
    predictable : ndarray
        Share of the innovations' variance predictable from their past ``lags`` values.
    nis_mean : ndarray
        Mean normalised innovation squared (1 by construction where the scale was fitted).
    nis_band : ndarray, shape (D, 2)
        Its 99.9 % band.
    nis_local_out : ndarray
        Share of windows of :data:`NIS_WINDOW` innovations whose mean NIS leaves its band.
    residual_ratio : ndarray
        ``sum((z - x)^2) / sum(R - P)`` of the smoothed positions (about 1: the residual
        of the optimal smoother has variance ``R - P``, for any noise the model holds).
    residual_peak : ndarray
        The largest ``|z - x| / sqrt(R - P)``: beyond the Gaussian bound of the record's
        length (probability :data:`PEAK_P`) the axis fails (the model did not follow the
        motion somewhere, e.g. an under-sampled fast move).
    residual_burst : ndarray
        The largest sum of the squared standardised innovations over
        :data:`BURST_WINDOW` consecutive measurements, over its ``chi^2`` bound at
        :data:`BURST_P` (Bonferroni over the windows): above 1 the axis fails (a run of
        samples where the model could not follow the motion; a tracker's isolated
        outliers do not make a run, and the innovations are white under a correlated
        noise model too).
    prior_ratio : ndarray
        Fitted noise sigma over the given sigma (median of each); NaN without a given one.
    passed : ndarray of bool
        All checks passed (or the axis was not checked: see ``reason``).
    reason : ndarray of str
        ``""`` when passed; else why (the first failed check), e.g. ``"innovations not
        white (...)"``; ``"not checked: ..."`` for an axis with too few samples.
    fallback : ndarray of str
        What the output of the axis is: ``""`` (the estimate), ``"measured"`` (measured
        positions, derivatives from differences) or ``"measured, no derivatives"``.
    warning : ndarray of str
        A finding that does not replace the output (``""`` for none): the noise level
        varies over the record (local NIS), so the stated uncertainty holds on average only.
    """

    n: np.ndarray
    lags: np.ndarray
    ljung_box_p: np.ndarray
    predictable: np.ndarray
    nis_mean: np.ndarray
    nis_band: np.ndarray
    nis_local_out: np.ndarray
    residual_ratio: np.ndarray
    residual_peak: np.ndarray
    residual_burst: np.ndarray
    prior_ratio: np.ndarray
    passed: np.ndarray
    reason: np.ndarray
    fallback: np.ndarray
    warning: np.ndarray

    def axis(self, d: int) -> dict:
        """Axis ``d``'s values as plain numbers (for a summary or metadata)."""
        return {
            "n": int(self.n[d]),
            "ljung_box_p": float(self.ljung_box_p[d]),
            "predictable": float(self.predictable[d]),
            "nis_mean": float(self.nis_mean[d]),
            "nis_band": [float(v) for v in self.nis_band[d]],
            "nis_local_out": float(self.nis_local_out[d]),
            "residual_ratio": float(self.residual_ratio[d]),
            "residual_peak": float(self.residual_peak[d]),
            "residual_burst": float(self.residual_burst[d]),
            "prior_ratio": float(self.prior_ratio[d]),
            "passed": bool(self.passed[d]),
            "reason": str(self.reason[d]),
            "fallback": str(self.fallback[d]),
            "warning": str(self.warning[d]),
        }


def ljung_box(u: np.ndarray, lags: int) -> tuple[float, float, float]:
    """``(Q, p, predictable)`` of the sequence ``u`` over ``lags`` lags (Ljung & Box 1978).

    ``predictable`` is ``1 - prod_l (1 - phi_ll^2)``: the share of the variance that the
    best linear predictor of order ``lags`` explains (Durbin-Levinson recursion on the
    sample autocorrelations).
    """
    u = np.asarray(u, dtype=float)
    n = u.size
    u = u - u.mean()
    den = float(u @ u)
    if n <= lags + 1 or den <= 0:
        return float("nan"), float("nan"), float("nan")
    acf = np.array([float(u[:-k] @ u[k:]) / den for k in range(1, lags + 1)])
    q = float(n * (n + 2) * np.sum(acf**2 / (n - np.arange(1, lags + 1))))
    p = float(stats.chi2.sf(q, lags))
    return q, p, _predictable(acf)


def _predictable(acf: np.ndarray) -> float:
    """``1 - prod (1 - phi_kk^2)`` from the autocorrelations ``acf[0] = rho_1, ...``: one
    minus the prediction-error variance of the best linear predictor of that order (the
    Yule-Walker equations, a Toeplitz system; equal to the Durbin-Levinson product)."""
    from scipy.linalg import solve_toeplitz

    r = np.r_[1.0, acf[:-1]]
    try:
        a = solve_toeplitz(r, acf)
    except np.linalg.LinAlgError:
        return 1.0
    return float(np.clip(acf @ a, 0.0, 1.0))


def _local_nis(nis: np.ndarray) -> float:
    """Share of windows (:data:`NIS_WINDOW` innovations, fewer to make
    :data:`NIS_WINDOWS_MIN` of them) whose mean NIS leaves its 99.9 % band; NaN when
    the record is too short."""
    w = min(NIS_WINDOW, nis.size // NIS_WINDOWS_MIN)
    if w < 32:
        return float("nan")
    k = nis.size // w
    means = nis[: k * w].reshape(k, w).mean(axis=1)
    lo = stats.chi2.ppf(0.5 * NIS_P, w) / w
    hi = stats.chi2.ppf(1.0 - 0.5 * NIS_P, w) / w
    return float(np.mean((means < lo) | (means > hi)))


def _axis_values(u: np.ndarray) -> tuple[int, float, float, float, tuple[float, float], float]:
    """``(lags, p, predictable, nis_mean, band, local_out)`` of the innovations ``u``."""
    m = u.size
    lags = int(min(20, max(5, m // 10)))
    _, p, pred = ljung_box(u, lags)
    nis = u * u
    band = (
        float(stats.chi2.ppf(0.5 * NIS_P, m) / m),
        float(stats.chi2.ppf(1.0 - 0.5 * NIS_P, m) / m),
    )
    return lags, p, pred, float(np.mean(nis)), band, _local_nis(nis)


def axis_checks(
    nu: np.ndarray,
    S: np.ndarray,
    n_diffuse: int,
    z_mm: np.ndarray,
    measured: np.ndarray,
    x_mm: np.ndarray,
    x_var_mm2: np.ndarray,
    r_mm2: np.ndarray,
    *,
    prior_sigma_mm: np.ndarray,
    scale_fitted: np.ndarray,
    resolved: np.ndarray,
    white_share: np.ndarray | None = None,
    moving: np.ndarray | None = None,
) -> AxisChecks:
    """The checks of every axis (see the module) and the fallback that a failure calls for.

    Parameters
    ----------
    nu, S : ndarray, shape (N, D)
        Innovations and their variances (NaN where not measured).
    n_diffuse : int
        First innovations of each axis left out (the diffuse start).
    z_mm, measured, x_mm, x_var_mm2, r_mm2 : ndarray, shape (N, D)
        Measurements, which are used, smoothed positions, their variances and the fitted
        measurement-noise variances.
    prior_sigma_mm : ndarray, shape (D,)
        Given noise level (median tracker sigma), NaN when none.
    scale_fitted : ndarray of bool, shape (D,)
        The noise level was fitted (its NIS mean is 1 by construction).
    resolved : ndarray of bool, shape (D,)
        The motion is resolved by the frame rate (bandwidth below Nyquist): decides
        whether a fallback keeps derivatives from differences.
    white_share : ndarray, shape (D,), optional
        The white part of the fitted noise's variance (default 1: white noise).
    moving : ndarray of bool, shape (D,), optional
        Motion was found above the noise (default: on every axis).
    """
    D = z_mm.shape[1]
    ws = np.ones(D) if white_share is None else np.asarray(white_share, dtype=float)
    mv = np.ones(D, dtype=bool) if moving is None else np.asarray(moving, dtype=bool)
    keys = ("p", "pred", "nis", "local", "resid", "prior", "peak", "burst")
    out = {k: np.full(D, np.nan) for k in keys}
    n = np.zeros(D, dtype=int)
    lags = np.zeros(D, dtype=int)
    band = np.full((D, 2), np.nan)
    reason = np.full(D, "", dtype=object)
    for d in range(D):
        ok = np.flatnonzero(measured[:, d] & np.isfinite(nu[:, d]))[n_diffuse:]
        u = nu[ok, d] / np.sqrt(S[ok, d])
        n[d] = u.size
        m = measured[:, d]
        fitted_sigma = float(np.sqrt(np.median(r_mm2[m, d]))) if np.any(m) else np.nan
        out["prior"][d] = fitted_sigma / prior_sigma_mm[d]
        if np.count_nonzero(m) < MIN_RESIDUAL_SAMPLES:
            reason[d] = f"not checked: {np.count_nonzero(m)} measurements"
            continue
        e2 = (z_mm[m, d] - x_mm[m, d]) ** 2
        den = np.maximum(r_mm2[m, d] - x_var_mm2[m, d], 1e-3 * r_mm2[m, d])
        out["resid"][d] = float(np.sum(e2) / np.sum(den))
        # the peak against a variance no smaller than a quarter of the typical one: a
        # frame type's fitted variance (a coarse grid of levels) is not a sample's own
        out["peak"][d] = float(np.sqrt(np.max(e2 / np.maximum(den, 0.25 * np.median(den)))))
        out["burst"][d], at = _burst(u * u)
        if u.size >= MIN_CHECK_SAMPLES:
            lags[d], out["p"][d], out["pred"][d], out["nis"][d], band[d], out["local"][d] = (
                _axis_values(u)
            )
        reason[d] = _first_failure(
            out["p"][d],
            out["pred"][d],
            out["nis"][d],
            band[d],
            out["local"][d],
            out["resid"][d],
            out["prior"][d],
            bool(scale_fitted[d]),
            float(out["prior"][d] * np.sqrt(ws[d])) if not mv[d] else float("nan"),
        )
        if not reason[d] and out["burst"][d] > BURST_FAIL:
            k = int(ok[at])
            reason[d] = (
                f"innovations {out['burst'][d]:.3g}x their bound over {BURST_WINDOW} "
                f"samples from sample {k}: the model does not follow the motion there"
            )
        if not reason[d] and out["peak"][d] > _peak_limit(int(np.count_nonzero(m))):
            reason[d] = (
                f"smoothed position {out['peak'][d]:.3g} sigma from its measurement (at most "
                f"{_peak_limit(int(np.count_nonzero(m))):.2g}): the model does not follow the "
                "motion there"
            )
    failed = np.array([bool(r) and not r.startswith("not checked") for r in reason])
    warning = np.array(
        [
            _warning(out["p"][d], out["pred"][d], out["local"][d], out["prior"][d], out["resid"][d])
            for d in range(D)
        ],
        dtype=object,
    )
    for d in range(D):
        if not failed[d] and 1.0 < out["burst"][d] <= BURST_FAIL:
            note = (
                f"innovations {out['burst'][d]:.3g}x their bound over {BURST_WINDOW} samples: "
                "a fast move or a heavy-tailed error; the stated uncertainty there may be low"
            )
            warning[d] = f"{warning[d]}; {note}" if warning[d] else note
    fallback = np.where(
        failed, np.where(resolved, "measured", "measured, no derivatives"), ""
    ).astype(object)
    return AxisChecks(
        n,
        lags,
        out["p"],
        out["pred"],
        out["nis"],
        band,
        out["local"],
        out["resid"],
        out["peak"],
        out["burst"],
        out["prior"],
        ~failed,
        reason,
        fallback,
        warning,
    )


def _warning(p: float, pred: float, local: float, prior: float, resid: float) -> str:
    """Findings that leave the estimate in place but its uncertainty in doubt."""
    out = []
    if not np.isfinite(p) and np.isfinite(resid):
        out.append(f"fewer than {MIN_CHECK_SAMPLES} innovations: whiteness and NIS not tested")
    if resid < RESIDUAL_BAND[0]:
        out.append(
            f"smoothed positions closer to the measurements than the fitted noise implies "
            f"(residual {resid:.3g}x): the stated uncertainty may be conservative"
        )
    gross = pred > PREDICTABLE_FAIL and not prior <= PRIOR_CONFIRM  # then a failure
    if p < WHITE_P and pred > PREDICTABLE_MAX and not gross:
        out.append(
            f"innovations correlated ({100 * pred:.0f} % of their variance "
            "predictable): the stated uncertainty may be low"
        )
    if local > NIS_LOCAL_MAX:
        out.append(
            f"noise level not constant ({100 * local:.0f} % of windows outside their NIS "
            "band): the stated uncertainty holds on average"
        )
    return "; ".join(out)


def _burst(u2: np.ndarray) -> tuple[float, int]:
    """``(ratio, start)``: the largest sum of :data:`BURST_WINDOW` consecutive standardised
    squared residuals ``u2`` over its ``chi^2`` bound at :data:`BURST_P` (Bonferroni over
    the windows), and where that window starts; NaN for a record shorter than a window."""
    if u2.size < BURST_WINDOW:
        return float("nan"), 0
    sums = np.convolve(u2, np.ones(BURST_WINDOW), "valid")
    k = int(np.argmax(sums))
    bound = float(stats.chi2.isf(BURST_P / sums.size, BURST_WINDOW))
    return float(sums[k] / bound), k


def _peak_limit(n: int) -> float:
    """The largest standardised residual of ``n`` that Gaussian noise exceeds with
    probability :data:`PEAK_P` (two-sided, Bonferroni over the samples), at least
    :data:`PEAK_MIN_SIGMA` (real tracker errors have heavier tails than Gaussian ones:
    compressed video gives 6-sigma residuals where the estimate is right)."""
    return max(PEAK_MIN_SIGMA, float(stats.norm.isf(0.5 * PEAK_P / max(n, 1))))


def _first_failure(
    p, pred, nis, band, local, resid, prior, scale_fitted: bool, prior_white: float
) -> str:
    """The reason of the first failed check, ``""`` when all pass."""
    confirmed = prior <= PRIOR_CONFIRM  # the given sigma vouches for the fitted noise
    if p < WHITE_P and pred > PREDICTABLE_FAIL and not confirmed:
        return (
            f"innovations not white (Ljung-Box p {p:.2g}, {100 * pred:.0f} % of their "
            "variance predictable)"
        )
    if not scale_fitted and np.isfinite(nis) and not band[0] <= nis <= band[1]:
        return f"NIS mean {nis:.3g} outside its 99.9 % band {band[0]:.3g}-{band[1]:.3g}"
    if resid > RESIDUAL_BAND[1]:
        return (
            f"smoothed positions {resid:.3g}x farther from the measurements than the fitted "
            f"noise explains (at most {RESIDUAL_BAND[1]})"
        )
    if prior > PRIOR_MAX:
        return f"fitted noise {prior:.3g}x the given sigma: motion taken for noise"
    if prior_white > PRIOR_WHITE_MAX:
        return (
            f"no motion found, and the fitted white noise is {prior_white:.3g}x the given "
            f"sigma (at most {PRIOR_WHITE_MAX:g}): a motion at the frame rate's limit taken "
            "for noise"
        )
    return ""


def difference_derivatives(
    t_s: np.ndarray, z_mm: np.ndarray, measured: np.ndarray, sigma_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Velocity and acceleration from differences of measured positions, and their
    standard deviations from the measurements' (one axis, ``(N,)`` each).

    At each sample, the derivatives of the parabola through it and its two neighbours
    (``v_k = (z_{k+1} - z_{k-1}) / (t_{k+1} - t_{k-1})`` on a regular grid, and the second
    divided difference ``a_k``) where both neighbours are measured; else through the two
    next samples on one side (at the ends of the record and of its gaps: one-sided
    differences), else NaN. The standard deviations propagate independent measurement
    errors; they do not include the differences' truncation error (small for motion well
    below the Nyquist rate).
    """
    N = t_s.size
    v, a, vs, as_ = (np.full(N, np.nan) for _ in range(4))
    if N < 3:
        return v, a, vs, as_
    z = np.where(measured, z_mm, np.nan)
    # the triples (k-1, k, k+1), then (k, k+1, k+2), then (k-2, k-1, k)
    for offsets in ((-1, 0, 1), (0, 1, 2), (-2, -1, 0)):
        todo = np.flatnonzero(np.isnan(v) & measured)
        idx = todo[:, None] + np.array(offsets)[None, :]
        inside = np.all((idx >= 0) & (idx < N), axis=1)
        todo, idx = todo[inside], idx[inside]
        if not todo.size:
            continue
        tt, zz, ss = t_s[idx], z[idx], sigma_mm[idx]
        ok = np.all(np.isfinite(zz), axis=1) & (np.diff(tt, axis=1) > 0).all(axis=1)
        todo, tt, zz, ss = todo[ok], tt[ok], zz[ok], ss[ok]
        wv, wa = _parabola_weights(tt, t_s[todo])
        v[todo] = np.sum(wv * zz, axis=1)
        a[todo] = np.sum(wa * zz, axis=1)
        vs[todo] = np.sqrt(np.sum((wv * ss) ** 2, axis=1))
        as_[todo] = np.sqrt(np.sum((wa * ss) ** 2, axis=1))
    return v, a, vs, as_


def _parabola_weights(tt: np.ndarray, t0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights ``(M, 3)`` of the first derivative at ``t0`` and the second derivative of
    the parabola through the points at times ``tt`` ``(M, 3)`` (Lagrange form)."""
    wv = np.empty_like(tt)
    wa = np.empty_like(tt)
    for i in range(3):
        j, k = [m for m in range(3) if m != i]
        den = (tt[:, i] - tt[:, j]) * (tt[:, i] - tt[:, k])
        wv[:, i] = (2.0 * t0 - tt[:, j] - tt[:, k]) / den
        wa[:, i] = 2.0 / den
    return wv, wa
