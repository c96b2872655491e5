"""Offline estimation: forward Kalman filter + RTS smoother, with automatic process noise.

See the package docstring (:mod:`stvision.estimate`) for the method.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from stvision.estimate._adaptive import (
    ADAPT_POLY_BW,
    _adapt_axis,
    _adapt_candidates,
    _adapt_choose,
    _car_gain2_of,
    _model_spectrum,
)
from stvision.estimate._kalman import (
    LOG2PI,
    Columns,
    ForwardPass,
    StepTable,
    kalman_checkpoints,
    kalman_forward,
    kalman_smooth,
)
from stvision.estimate._models import MODELS, model_steps
from stvision.estimate._whittle import (
    CAR_F_MIN_HZ,
    _car_gain2,
    _car_whittle_multi,
    _regular,
    car_psd,
)
from stvision.records import PlanePoint, State, nan_state

__all__ = [
    "EstimateResult",
    "NoiseChoice",
    "smooth",
    "kalman_filter",
    "tune_noise",
    "estimate_states",
    "q_from_bandwidth",
    "bandwidth_from_q",
    "coast_mask",
]

log = logging.getLogger(__name__)

N_DIFFUSE_CAR = 6  # car model: measurements left out of its likelihood (and of cj's, to compare)
N_DIFFUSE = 3  # first measurements per axis left out of the likelihood (diffuse prior)
COARSE_POINTS = 20
FINE_POINTS = 9


@dataclass(frozen=True)
class EstimateResult:
    """Estimated kinematics of one target (one axis: arrays ``(N,)``; ``D`` axes: ``(N, D)``).

    Attributes
    ----------
    t_s : ndarray, shape (N,)
        Times of the estimates (s).
    x_mm, v_mm_s, a_mm_s2 : ndarray
        Position, velocity and acceleration.
    x_std_mm, v_std_mm_s, a_std_mm_s2 : ndarray
        Their standard deviations (posterior, from the filter's covariance).
    valid : ndarray of bool
        False where the estimate coasted longer than ``coast_s`` without measurement.
    model : str
        ``"ca"`` or ``"singer"`` (``"ca+bias"`` for fusion).
    q_psd : float or ndarray, shape (D,)
        Process-noise PSD used, in :attr:`q_units`: white jerk (mm^2/s^5) for ``ca``,
        white snap (mm^2/s^7) for ``cj``, the driving noise (mm^2/s^5) for ``singer``.
    sigma_mm : ndarray
        Measurement standard deviation used per sample (NaN where no measurement).
    bandwidth_hz : float or ndarray
        Equivalent bandwidth ``(q / (r T))**(1/6) / (2 pi)``: the frequency at which the
        model's position spectrum meets the measurement-noise floor (the smoother's gain
        is 1/2 there), with ``r`` the median measurement variance and ``T`` the median step.
    loglik : float or ndarray
        Log-likelihood of the innovations at the chosen noise levels.
    nis_mean : float or ndarray
        Mean normalised innovation squared (about 1 when the noise model fits).
    smoothed : bool
        True for RTS-smoothed (offline) estimates, False for causal filter estimates.
    bias_mm_s2, bias_std_mm_s2 : ndarray or None
        Accelerometer bias estimate and std (fusion only).
    clock_offset_s : float or None
        Accelerometer clock minus camera clock used (fusion only).
    model_params : ndarray or None
        ``car`` model only: ``(f1_hz, zeta1, f2_hz, zeta2)`` per axis (``(4,)`` or ``(D, 4)``).
    sigma_scale : float or ndarray or None
        Factor applied to the given ``sigma_mm`` (fitted by maximum likelihood with
        ``sigma_scale="auto"``, or the number given); a calibration of the tracker's
        uncertainty: > 1 means the tracker under-reports its error. NaN for an axis whose
        sigma was not given (estimated from the data); None for fusion.
    has_signal : bool or ndarray or None
        Per axis: whether the fitted motion rises above the measurement noise (its
        equivalent bandwidth exceeds the record's frequency resolution). False is normal
        for an axis that does not move (e.g. y of a horizontal motion).
    search_edge : str or ndarray or None
        Per axis: ``""``, or ``"low"``/``"high"`` when the maximum-likelihood bandwidth
        hit the lower/upper end of its search range (``"high"``: the data hardly smooth
        and a warning was logged).
    adaptive : bool or ndarray or None
        Per axis: whether the variance-adaptive process noise was used (the process-noise
        PSD at sample ``k`` is ``q_psd * q_scale_t[k]``); None when it was not tried.
    q_scale_t : ndarray or None
        The adaptive process noise's local level per sample (``(N,)`` or ``(N, D)``;
        1 on axes that stay stationary), None when no axis is adaptive. :attr:`q_psd`
        stays the stationary maximum-likelihood level (the online filter's).
    loglik_stationary : float or ndarray or None
        Log-likelihood of the stationary model (one ``q`` for the whole record), beside
        :attr:`loglik` of the model used; None when the adaptive noise was not tried.
    """

    t_s: np.ndarray
    x_mm: np.ndarray
    v_mm_s: np.ndarray
    a_mm_s2: np.ndarray
    x_std_mm: np.ndarray
    v_std_mm_s: np.ndarray
    a_std_mm_s2: np.ndarray
    valid: np.ndarray
    model: str
    q_psd: float | np.ndarray
    sigma_mm: np.ndarray
    bandwidth_hz: float | np.ndarray
    loglik: float | np.ndarray
    nis_mean: float | np.ndarray
    smoothed: bool = True
    bias_mm_s2: np.ndarray | None = None
    bias_std_mm_s2: np.ndarray | None = None
    clock_offset_s: float | None = None
    model_params: np.ndarray | None = None
    sigma_scale: float | np.ndarray | None = None
    has_signal: bool | np.ndarray | None = None
    search_edge: str | np.ndarray | None = None
    adaptive: bool | np.ndarray | None = None
    q_scale_t: np.ndarray | None = None
    loglik_stationary: float | np.ndarray | None = None

    @property
    def q_units(self) -> str:
        """Units of :attr:`q_psd`."""
        return Q_UNITS[self.model.split("+")[0]]


Q_UNITS = {"ca": "mm^2/s^5", "singer": "mm^2/s^5", "cj": "mm^2/s^7", "car": "mm^2/s^11"}


@dataclass(frozen=True)
class NoiseChoice:
    """Noise levels chosen by :func:`tune_noise` (per axis, shape ``(D,)``).

    ``q_psd`` process-noise PSD (units as :attr:`EstimateResult.q_units`), ``r_scale``
    factor applied to the measurement variances (1 when they were given and trusted),
    ``r_mm2`` the median measurement variance used, ``bandwidth_hz`` the equivalent
    bandwidth, ``loglik`` the likelihood, ``method`` a short description.
    """

    q_psd: np.ndarray
    r_scale: np.ndarray
    r_mm2: np.ndarray
    bandwidth_hz: np.ndarray
    loglik: np.ndarray
    method: str
    edge: np.ndarray | None = None
    """Per axis ``""``, ``"low"`` or ``"high"``: the search ended at that end of its range."""


def q_from_bandwidth(bandwidth_hz: float, sigma_mm: float, dt_s: float, order: int = 3) -> float:
    """Process-noise PSD (mm^2/s^5) whose equivalent bandwidth is ``bandwidth_hz``.

    For the white-jerk model the position spectrum is ``q / w**6`` and a white
    measurement noise of variance ``sigma**2`` sampled every ``dt`` has spectrum
    ``sigma**2 dt``; they meet at ``w_c = (q / (sigma**2 dt))**(1/6)``. The steady-state
    smoother is then close to a low-pass ``1 / (1 + (w / w_c)**6)``.
    """
    return float((2.0 * np.pi * bandwidth_hz) ** (2 * order) * sigma_mm**2 * dt_s)


def bandwidth_from_q(q: float, sigma_mm: float, dt_s: float, order: int = 3) -> float:
    """Inverse of :func:`q_from_bandwidth` (Hz)."""
    r = max(sigma_mm**2 * dt_s, 1e-300)
    return float((max(q, 0.0) / r) ** (1.0 / (2 * order)) / (2.0 * np.pi))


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


# --------------------------------------------------------------------------- inputs


@dataclass
class _Prepared:
    t: np.ndarray  # (N,)
    dt: np.ndarray  # (N,), dt[0] = 0
    z: np.ndarray  # (N, D)
    meas: np.ndarray  # (N, D) bool
    w: np.ndarray  # (N, D) measurement variance (absolute, or r0 guess when unknown)
    known: np.ndarray  # (D,) bool: sigma given
    T: float  # median step
    squeeze: bool
    fit_scale: np.ndarray | None = None  # (D,) bool: sigma given as relative weights only
    scale_given: float = 1.0  # factor applied to the given sigmas (sigma_scale a number)

    @property
    def trusted(self) -> np.ndarray:
        """(D,) bool: sigma given and trusted in absolute terms."""
        fit = np.zeros_like(self.known) if self.fit_scale is None else self.fit_scale
        return self.known & ~fit


def _sigma_scale_arg(sigma_scale) -> float | None:
    """None for ``"auto"``, else the positive factor."""
    if isinstance(sigma_scale, str):
        if sigma_scale != "auto":
            raise ValueError(f"sigma_scale must be 'auto' or a number > 0, got {sigma_scale!r}")
        return None
    f = float(sigma_scale)
    if not (f > 0 and np.isfinite(f)):
        raise ValueError(f"sigma_scale must be 'auto' or a number > 0, got {sigma_scale!r}")
    return f


def _prepare(t_s, z_mm, sigma_mm, valid, sigma_scale="auto") -> _Prepared:
    factor = _sigma_scale_arg(sigma_scale)
    t = np.asarray(t_s, dtype=float).reshape(-1)
    z = np.asarray(z_mm, dtype=float)
    squeeze = z.ndim == 1
    if squeeze:
        z = z[:, None]
    if z.ndim != 2 or z.shape[0] != t.size:
        raise ValueError(f"z_mm must be (N,) or (N, D) with N = len(t_s) = {t.size}; got {z.shape}")
    if t.size == 0:
        raise ValueError("no samples")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s must be finite")
    dt = np.diff(t, prepend=t[0])
    if np.any(dt < 0):
        raise ValueError("t_s must be non-decreasing")
    N, D = z.shape
    meas = np.isfinite(z)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.ndim == 1:
            v = v[:, None]
        meas &= np.broadcast_to(v, (N, D))
    pos = dt[dt > 0]
    T = float(np.median(pos)) if pos.size else 1.0
    w = np.empty((N, D))
    known = np.zeros(D, dtype=bool)
    sig = None
    if sigma_mm is not None:
        s = np.asarray(sigma_mm, dtype=float)
        if s.ndim == 1 and s.size == N and D > 1:
            s = s[:, None]
        sig = np.array(np.broadcast_to(s, (N, D)), dtype=float)
    for d in range(D):
        m = meas[:, d]
        if sig is not None:
            sd = sig[:, d]
            ok = np.isfinite(sd) & (sd > 0)
            if np.any(ok & m):
                fill = float(np.median(sd[ok & m]))
                sd = np.where(ok, sd, fill)
                w[:, d] = np.maximum(sd * (factor or 1.0), 1e-9) ** 2
                known[d] = True
                continue
        w[:, d] = _rough_noise_var(t, z[:, d], m)
    fit = known & (factor is None)
    return _Prepared(t, dt, z, meas, w, known, T, squeeze, fit, factor or 1.0)


def _rough_noise_var(t: np.ndarray, z: np.ndarray, m: np.ndarray) -> float:
    """Rough white-noise variance from third differences (an upper bound for smooth motion)."""
    zz = z[m]
    if zz.size < 8:
        return 1e-4
    d3 = np.diff(zz, 3)
    mad = 1.4826 * np.median(np.abs(d3 - np.median(d3)))
    var = mad**2 / 20.0
    scale = float(np.ptp(zz)) if zz.size else 1.0
    return float(max(var, (1e-9 * max(scale, 1e-3)) ** 2, 1e-12))


def _prior(p: _Prepared, R: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Diffuse-ish prior at step 0 for each column of the (N, B) problem set (n states)."""
    N, B = R.shape
    x0 = np.zeros((B, n))
    P0 = np.zeros((B, n, n))
    for b in range(B):
        d = b % p.z.shape[1]
        m = p.meas[:, d]
        idx = np.flatnonzero(m)
        if idx.size == 0:
            P0[b] = np.diag(10.0 ** (6 + 2 * np.arange(n)))
            continue
        tm = p.t[idx]
        zm = p.z[idx, d]
        vs, as_ = 10.0, 1000.0
        if idx.size >= 3:
            dtm = np.diff(tm)
            good = dtm > 0
            if np.any(good):
                vel = np.diff(zm)[good] / dtm[good]
                vs = max(vs, 2.0 * float(np.max(np.abs(vel))))
                if vel.size >= 2:
                    tv = 0.5 * (tm[1:] + tm[:-1])[good]
                    dtv = np.diff(tv)
                    g2 = dtv > 0
                    if np.any(g2):
                        acc = np.diff(vel)[g2] / dtv[g2]
                        as_ = max(as_, 2.0 * float(np.max(np.abs(acc))))
        lead = p.t[idx[0]] - p.t[0]
        x0[b, 0] = zm[0]
        p00 = R[idx[0], b] + (vs * lead) ** 2 + (0.5 * as_ * lead**2) ** 2
        stds = [np.sqrt(p00), vs, as_]
        while len(stds) < n:  # higher derivatives: up to a quarter of the sampling rate
            stds.append(stds[-1] * 2.0 * np.pi * 0.25 / p.T)
        P0[b] = np.diag(np.square(stds[:n]))
    return x0, P0


# --------------------------------------------------------------------------- core


def _run(
    p: _Prepared,
    F: np.ndarray,
    Q1: np.ndarray,
    qscale: np.ndarray,
    rscale: np.ndarray,
    cols: np.ndarray,
    *,
    n_diffuse: int | None = None,
    qscale_t: np.ndarray | None = None,
    n_diffuse_alt: int | None = None,
) -> ForwardPass:
    """Filter the axes ``cols`` (B,) with process scale ``qscale`` and R = rscale * w.

    ``qscale_t`` (N, B): per-step factor on ``qscale`` (adaptive process noise);
    ``n_diffuse_alt``: also the likelihood after that many first measurements.
    The likelihood only; :func:`_run_final` also smooths and returns the moments.
    """
    args, nd = _problem(p, F, Q1, qscale, rscale, cols, n_diffuse)
    return kalman_forward(
        *args, store=False, n_diffuse=nd, qscale_t=qscale_t, n_diffuse_alt=n_diffuse_alt
    )


def _problem(p: _Prepared, F, Q1, qscale, rscale, cols, n_diffuse):
    """Arguments of the filter for the axes ``cols`` (the columns are not copied)."""
    rscale = np.asarray(rscale, dtype=float)
    cols = np.asarray(cols, dtype=int)
    z = Columns(p.z, cols)
    R = Columns(p.w, cols, rscale)
    meas = Columns(p.meas, cols)
    x0, P0 = _prior_cols(p, rscale, cols, F.shape[-1])
    h = np.zeros(F.shape[-1])
    h[0] = 1.0
    nd = max(N_DIFFUSE, F.shape[-1]) if n_diffuse is None else n_diffuse
    return (F, Q1, qscale, h, z, R, meas, x0, P0), nd


def _run_final(
    p: _Prepared,
    F,
    Q1,
    qscale: np.ndarray,
    rscale: np.ndarray,
    cols: np.ndarray,
    *,
    smoothed: bool,
    qscale_t: np.ndarray | None = None,
) -> tuple[ForwardPass, np.ndarray, np.ndarray]:
    """:func:`_run` with the moments: the smoothed (or filtered) means of position,
    velocity and acceleration ``(N, B, 3)`` and their variances ``(N, B, 3)``."""
    args, nd = _problem(p, F, Q1, qscale, rscale, cols, None)
    return kalman_smooth(*args, n_diffuse=nd, qscale_t=qscale_t, smoothed=smoothed, states=3)


def _prior_cols(p: _Prepared, rscale: np.ndarray, cols: np.ndarray, n: int):
    """Prior of each problem: axis ``cols[b]``, measurement variances ``rscale[b] * w``."""
    x0d, P0d = _prior(p, p.w, n)  # (D, 3), using absolute-ish w for the position prior
    x0 = x0d[cols].copy()
    P0 = P0d[cols].copy()
    # position variance: use the actual first-measurement variance of each problem
    for b, d in enumerate(cols):
        idx = np.flatnonzero(p.meas[:, d])
        if idx.size:
            P0[b, 0, 0] += p.w[idx[0], d] * rscale[b] - p.w[idx[0], d]
    return x0, P0


def _matrices(p: _Prepared, model: str, tau_s: float):
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; expected one of {MODELS}")
    return model_steps(model, p.dt, tau_s=tau_s)


def _median_r(p: _Prepared) -> np.ndarray:
    D = p.z.shape[1]
    out = np.empty(D)
    for d in range(D):
        m = p.meas[:, d]
        out[d] = float(np.median(p.w[m, d])) if np.any(m) else float(np.median(p.w[:, d]))
    return out


def _tune(
    p: _Prepared,
    F: np.ndarray,
    Q1: np.ndarray,
    q: float | Sequence[float] | np.ndarray | str | None,
    bandwidth_hz: float | None,
    rank_diffuse: int | None = None,
):
    """The noise levels by maximum likelihood (:class:`NoiseChoice`).

    With ``rank_diffuse``, returns ``(choice, loglik (D,))``, the latter the likelihood at
    the choice after that many first measurements (to rank models; for a concentrated
    scale, with the prior scaled as the noise), from the same filter pass.
    """
    D = p.z.shape[1]
    T = p.T
    r_nom = _median_r(p)
    order = F.shape[-1]
    lam_of = lambda logf: T * (2.0 * np.pi * np.exp(logf)) ** (2 * order)  # noqa: E731
    auto = q is None or (isinstance(q, str) and q == "auto")
    if isinstance(q, str) and q != "auto":
        raise ValueError(f"q must be 'auto', None or a number, got {q!r}")
    known = p.trusted  # sigma given and trusted; else its scale is fitted (concentrated)

    if not auto:
        q_arr = np.broadcast_to(np.asarray(q, dtype=float).reshape(-1), (D,)).astype(float)
        if np.any(~(q_arr >= 0)):
            raise ValueError("q must be >= 0")
    # ----- parameter maps per axis: theta -> (qscale, rscale, concentrate)
    # mode 0: known sigma, search q (theta = log f); mode 1: unknown sigma, search lambda
    # (theta = log f) with r concentrated; mode 2: fixed q, unknown sigma: search r
    # (theta = log r); mode 3: nothing to search.
    modes = np.empty(D, dtype=int)
    q_fixed = np.zeros(D)
    for d in range(D):
        if auto and bandwidth_hz is None:
            modes[d] = 0 if known[d] else 1
        elif auto:  # bandwidth given
            modes[d] = 3 if known[d] else 1
        else:
            modes[d] = 3 if known[d] else 2
        if modes[d] == 3:
            q_fixed[d] = q_arr[d] if not auto else float(lam_of(np.log(bandwidth_hz)) * r_nom[d])

    def qr(d: int, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if modes[d] == 0:
            return lam_of(theta) * r_nom[d], np.ones_like(theta)
        if modes[d] == 1:
            return lam_of(theta) * r_nom[d], np.ones_like(theta)
        if modes[d] == 2:
            return np.full_like(theta, q_arr[d]), np.exp(theta) / r_nom[d]
        return np.full_like(theta, q_fixed[d]), np.ones_like(theta)

    def evaluate(thetas: np.ndarray, alt: int | None = None):
        """thetas (D, K) -> loglik (D, K), scale c (D, K) (and, with ``alt``, the
        likelihood after ``alt`` first measurements at scale c, (D, K))."""
        Dd, K = thetas.shape
        qs = np.empty((Dd, K))
        rs = np.empty((Dd, K))
        for d in range(Dd):
            qs[d], rs[d] = qr(d, thetas[d])
        cols = np.repeat(np.arange(Dd), K)
        fp = _run(p, F, Q1, qs.reshape(-1), rs.reshape(-1), cols, n_diffuse_alt=alt)
        ll_plain = fp.loglik()
        ll_conc, c = fp.concentrated()
        conc = np.repeat(modes == 1, K)
        ll = np.where(conc, ll_conc, ll_plain).reshape(Dd, K)
        cc = np.where(conc, c, 1.0).reshape(Dd, K)
        if alt is None:
            return ll, cc
        a = fp.alt
        # R, Q and P0 all scaled by c: S by c, the innovations unchanged
        ll_alt = -0.5 * (a.sum_logS + a.m * np.log(cc.reshape(-1)) + a.sum_nis / cc.reshape(-1))
        ll_alt = np.where(conc, ll_alt - 0.5 * a.m * LOG2PI, a.loglik())
        return ll, cc, ll_alt.reshape(Dd, K)

    search = np.isin(modes, (0, 1)) & (bandwidth_hz is None) | (modes == 2)
    edge = np.full(D, "", dtype=object)
    theta_hat = np.zeros(D)
    if bandwidth_hz is not None:
        theta_hat[:] = np.log(bandwidth_hz)
    if np.any(search):
        lo_f, hi_f = np.log(0.05), np.log(0.5 / T)
        coarse = np.empty((D, COARSE_POINTS))
        for d in range(D):
            if modes[d] == 2:
                coarse[d] = np.log(r_nom[d]) + np.linspace(np.log(1e-6), np.log(1e2), COARSE_POINTS)
            else:
                coarse[d] = np.linspace(lo_f, hi_f, COARSE_POINTS)
        ll, _ = evaluate(coarse)
        fine = np.empty((D, FINE_POINTS))
        for d in range(D):
            i = int(np.nanargmax(ll[d]))
            if search[d] and i in (0, COARSE_POINTS - 1):
                # bandwidth search: index 0 = lowest bandwidth; r search: index 0 = least
                # noise, i.e. the widest bandwidth
                low = (i == 0) != (modes[d] == 2)
                edge[d] = "low" if low else "high"
            a = coarse[d, max(i - 1, 0)]
            b = coarse[d, min(i + 1, COARSE_POINTS - 1)]
            fine[d] = np.linspace(a, b, FINE_POINTS)
        llf, _ = evaluate(fine)
        for d in range(D):
            if not search[d]:
                continue
            j = int(np.nanargmax(llf[d]))
            th = fine[d, j]
            if 0 < j < FINE_POINTS - 1:
                y0, y1, y2 = llf[d, j - 1 : j + 2]
                den = y0 - 2 * y1 + y2
                if den < 0:
                    h = fine[d, 1] - fine[d, 0]
                    th = th + 0.5 * h * (y0 - y2) / den
            theta_hat[d] = th
            if edge[d]:
                log.debug(
                    "axis %d: maximum-likelihood noise level at the %s edge of the search "
                    "range (%s = %.3g)",
                    d,
                    edge[d],
                    "r" if modes[d] == 2 else "bandwidth_hz",
                    float(np.exp(th)),
                )
    # final values
    q_out = np.empty(D)
    rs_out = np.ones(D)
    need_c = modes == 1
    for d in range(D):
        if modes[d] in (0, 1):
            qs, _ = qr(d, np.array([theta_hat[d]]))
            q_out[d] = qs[0]
        elif modes[d] == 2:
            q_out[d] = q_arr[d]
            rs_out[d] = float(np.exp(theta_hat[d]) / r_nom[d])
        else:  # mode 3
            q_out[d] = q_fixed[d]
    ll_final, c, *rank = evaluate(theta_hat[:, None], rank_diffuse)
    for d in range(D):
        if need_c[d]:
            q_out[d] *= c[d, 0]
            rs_out[d] *= c[d, 0]
    methods = {
        0: "ML q (sigma given)",
        1: "ML q and r (concentrated)",
        2: "ML r (q given)",
        3: "fixed",
    }
    method = ", ".join(sorted({methods[int(mo)] for mo in modes}))
    r_used = r_nom * rs_out
    bw = np.array([bandwidth_from_q(q_out[d], np.sqrt(r_used[d]), T, order) for d in range(D)])
    choice = NoiseChoice(q_out, rs_out, r_used, bw, ll_final[:, 0], method, edge)
    return choice if rank_diffuse is None else (choice, rank[0][:, 0])


def _finish(
    p: _Prepared,
    F: np.ndarray,
    Q1: np.ndarray,
    choice: NoiseChoice,
    *,
    smoothed: bool,
    coast_s: float,
    model: str,
    backend: str,
    adaptive: bool = False,
    tau_s: float = 0.1,
) -> EstimateResult:
    D = p.z.shape[1]
    cols = np.arange(D)
    extra = {}
    if backend == "numpy":
        rho = None
        if adaptive:
            rho, extra = _adapt_poly(p, F, Q1, choice, model, tau_s)
        fp, xs, Ps = _run_final(
            p, F, Q1, choice.q_psd, choice.r_scale, cols, smoothed=smoothed, qscale_t=rho
        )
        ll = fp.loglik()
        nis = fp.sum_nis / np.maximum(fp.m, 1)
    elif backend == "filterpy":
        xs, Ps, ll, nis = _filterpy_pass(p, F, Q1, choice, smoothed=smoothed)
    else:
        raise ValueError(f"backend must be 'numpy' or 'filterpy', got {backend!r}")
    return _result(
        p, xs, Ps, choice, ll, nis, smoothed=smoothed, coast_s=coast_s, model=model, **extra
    )


def _adapt_poly(p: _Prepared, F, Q1, choice: NoiseChoice, model: str, tau_s: float):
    """Adaptive process noise of the ``ca``/``cj``/``singer`` axes (see :func:`_adapt_axis`).

    Returns the per-sample level ``(N, D)`` (None when no axis is adaptive) and the
    result's adaptive fields.
    """
    D = p.z.shape[1]
    gain2, m = _model_spectrum(model, None, tau_s)
    rho = np.ones((p.t.size, D))
    used = np.zeros(D, dtype=bool)
    ll_stat = np.full(D, np.nan)
    for d in range(D):
        if choice.edge is not None and choice.edge[d] == "low":
            continue  # no motion above the noise: nothing to adapt to

        def score(rhos, d=d):
            K = rhos.shape[1]
            fp = _run(
                p,
                F,
                Q1,
                np.full(K, choice.q_psd[d]),
                np.full(K, choice.r_scale[d]),
                np.full(K, d),
                qscale_t=rhos,
            )
            return fp.loglik()

        f_lo = float(choice.bandwidth_hz[d]) / ADAPT_POLY_BW
        r_d, ll_stat[d] = _adapt_axis(
            p, d, gain2, m, float(choice.q_psd[d]), float(choice.r_mm2[d]), f_lo, score
        )
        if r_d is not None:
            rho[:, d], used[d] = r_d, True
    extra = {"adaptive": used, "loglik_stationary": ll_stat}
    if used.any():
        extra["q_scale_t"] = rho
        return rho, extra
    return None, extra


def _result(
    p: _Prepared,
    xs,
    Pd,
    choice: NoiseChoice,
    ll,
    nis,
    *,
    smoothed,
    coast_s,
    model,
    params=None,
    adaptive=None,
    q_scale_t=None,
    loglik_stationary=None,
) -> EstimateResult:
    std = np.sqrt(np.maximum(Pd, 0.0))  # (N, D, >= 3): Pd the variances
    valid = coast_mask(p.t, p.meas, coast_s, two_sided=smoothed)
    sigma = np.where(p.meas, np.sqrt(p.w * choice.r_scale[None, :]), np.nan)

    def sq(a):
        return a[:, 0] if p.squeeze else a

    def sc(a):
        return float(a[0]) if p.squeeze else np.asarray(a)

    D = p.z.shape[1]
    scale = np.where(p.known, np.sqrt(choice.r_scale) * p.scale_given, np.nan)
    edge = np.full(D, "", dtype=object) if choice.edge is None else np.asarray(choice.edge)
    signal = np.zeros(D, dtype=bool)
    for d in range(D):
        tm = p.t[p.meas[:, d]]
        span = float(tm[-1] - tm[0]) if tm.size > 1 else 0.0
        res_hz = 1.0 / span if span > 0 else np.inf
        signal[d] = bool(choice.bandwidth_hz[d] > res_hz) and edge[d] != "low"

    def sv(a):
        return a[0] if p.squeeze else a

    return EstimateResult(
        t_s=p.t,
        x_mm=sq(xs[..., 0]),
        v_mm_s=sq(xs[..., 1]),
        a_mm_s2=sq(xs[..., 2]),
        x_std_mm=sq(std[..., 0]),
        v_std_mm_s=sq(std[..., 1]),
        a_std_mm_s2=sq(std[..., 2]),
        valid=sq(valid),
        model=model,
        q_psd=sc(choice.q_psd),
        sigma_mm=sq(sigma),
        bandwidth_hz=sc(choice.bandwidth_hz),
        loglik=sc(ll),
        nis_mean=sc(nis),
        smoothed=smoothed,
        model_params=None if params is None else (params[0] if p.squeeze else params),
        sigma_scale=sc(scale),
        has_signal=sv(signal),
        search_edge=sv(edge),
        adaptive=None if adaptive is None else sv(np.asarray(adaptive, dtype=bool)),
        q_scale_t=None if q_scale_t is None else sq(np.asarray(q_scale_t, dtype=float)),
        loglik_stationary=None if loglik_stationary is None else sc(loglik_stationary),
    )


def _report(res: EstimateResult) -> EstimateResult:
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


def _unreported(res: EstimateResult) -> EstimateResult:
    return res


def _filterpy_pass(p: _Prepared, F, Q1, choice: NoiseChoice, *, smoothed: bool):
    """Reference implementation with filterpy's KalmanFilter and RTS smoother."""
    from filterpy.kalman import KalmanFilter

    N, D = p.z.shape
    n = F.shape[-1]
    xs = np.empty((N, D, n))
    Ps = np.empty((N, D, n, n))
    ll = np.zeros(D)
    nis = np.zeros(D)
    R_all = p.w * choice.r_scale[None, :]
    x0, P0 = _prior_cols(p, choice.r_scale, np.arange(D), n)
    F = F.dense() if hasattr(F, "dense") else F
    Q1 = Q1.dense() if hasattr(Q1, "dense") else Q1
    H = np.zeros((1, n))
    H[0, 0] = 1.0
    n_diffuse = max(N_DIFFUSE, n)
    for d in range(D):
        kf = KalmanFilter(dim_x=n, dim_z=1)
        kf.x = x0[d].reshape(n, 1)
        kf.P = P0[d].copy()
        kf.H = H
        Qs = choice.q_psd[d] * Q1
        Xf = np.empty((N, n))
        Pf = np.empty((N, n, n))
        count = 0
        nsum, m = 0.0, 0
        for k in range(N):
            if k > 0:
                kf.predict(F=F[k], Q=Qs[k])
            if p.meas[k, d]:
                kf.update(np.array([[p.z[k, d]]]), R=np.array([[R_all[k, d]]]), H=H)
                if count >= n_diffuse:
                    S = float(kf.S[0, 0])
                    y = float(kf.y[0, 0])
                    ll[d] += -0.5 * (np.log(2 * np.pi * S) + y * y / S)
                    nsum += y * y / S
                    m += 1
                count += 1
            Xf[k] = kf.x[:, 0]
            Pf[k] = kf.P
        nis[d] = nsum / max(m, 1)
        if smoothed:
            Xs, Pss, _, _ = kf.rts_smoother(Xf[:, :, None], Pf, Fs=list(F), Qs=list(Qs))
            xs[:, d] = Xs[:, :, 0]
            Ps[:, d] = Pss
        else:
            xs[:, d] = Xf
            Ps[:, d] = Pf
    return xs, np.diagonal(Ps, axis1=-2, axis2=-1), ll, nis


# --------------------------------------------------------------------------- public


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
    p = _prepare(t_s, z_mm, sigma_mm, valid, sigma_scale)
    F, Q1 = _matrices(p, model, tau_s)
    return _tune(p, F, Q1, "auto", None)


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
    report : bool
        Log the noise fit's diagnostics (a WARNING per axis whose bandwidth hit the top of
        its search range). False when the caller reports them itself from
        :attr:`EstimateResult.search_edge`, e.g. once for many targets.

    Returns
    -------
    EstimateResult
    """
    return _estimate(
        t_s,
        z_mm,
        sigma_mm,
        valid,
        model=model,
        q=q,
        bandwidth_hz=bandwidth_hz,
        tau_s=tau_s,
        coast_s=coast_s,
        backend=backend,
        smoothed=True,
        model_params=model_params,
        sigma_scale=sigma_scale,
        adaptive=adaptive,
        report=report,
    )


def kalman_filter(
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
    adaptive: bool = False,
) -> EstimateResult:
    """Causal (filtered, not smoothed) estimate over a whole record; parameters as :func:`smooth`.

    Validity is one-sided here: invalid more than ``coast_s`` after the last measurement.
    ``adaptive`` is off by default: its local level is fitted from the whole record
    (past and future samples), so the estimate would no longer be causal.
    """
    return _estimate(
        t_s,
        z_mm,
        sigma_mm,
        valid,
        model=model,
        q=q,
        bandwidth_hz=bandwidth_hz,
        tau_s=tau_s,
        coast_s=coast_s,
        backend=backend,
        smoothed=False,
        model_params=model_params,
        sigma_scale=sigma_scale,
        adaptive=adaptive,
    )


def _estimate(
    t_s,
    z_mm,
    sigma_mm,
    valid,
    *,
    model,
    q,
    bandwidth_hz,
    tau_s,
    coast_s,
    backend,
    smoothed,
    model_params=None,
    sigma_scale="auto",
    adaptive=False,
    report=True,
) -> EstimateResult:
    _done = _report if report else _unreported
    if model not in (*MODELS, "auto"):
        raise ValueError(f"unknown model {model!r}; expected one of {(*MODELS, 'auto')}")
    p = _prepare(t_s, z_mm, sigma_mm, valid, sigma_scale)
    if not np.any(p.meas):
        raise ValueError("no valid measurement")
    auto_q = (q is None or (isinstance(q, str) and q == "auto")) and bandwidth_hz is None
    adaptive = bool(adaptive) and auto_q and backend == "numpy"
    if model == "car":
        if backend != "numpy":
            raise ValueError("the car model has the numpy backend only")
        if not auto_q and model_params is None:
            raise ValueError("a fixed q for the car model needs model_params")
        car = _estimate_car(
            p,
            params=None if auto_q else model_params,
            q=None if auto_q else q,
            coast_s=coast_s,
            smoothed=smoothed,
            adaptive=adaptive,
        )
        if car is None:
            raise ValueError("too few regularly spaced samples to fit the car model (need 32)")
        return _done(car)
    try_car = model == "auto" and auto_q and backend == "numpy"
    if model == "auto":
        model = "cj"
    F, Q1 = _matrices(p, model, tau_s)
    if try_car:  # cj's likelihood for the ranking below from the same pass
        choice, ll_rank = _tune(p, F, Q1, q, bandwidth_hz, rank_diffuse=N_DIFFUSE_CAR)
    else:
        choice = _tune(p, F, Q1, q, bandwidth_hz)
    if try_car:
        # axes where cj finds no motion above the noise: the car fit would only model the
        # noise's periodogram (sharp spurious factors); give them a quiet car model
        quiet = {
            d: float(choice.r_mm2[d])
            for d in range(p.z.shape[1])
            if choice.edge is not None and choice.edge[d] == "low"
        }
        car = _estimate_car(
            p,
            params=None,
            q=None,
            coast_s=coast_s,
            smoothed=smoothed,
            quiet=quiet,
            adaptive=adaptive,
        )
        if car is not None:  # rank both by the likelihood of the same samples (AIC)
            # both stationary (the adaptive noise, tried on the winner, is not ranked here)
            car_ll = car.loglik if car.loglik_stationary is None else car.loglik_stationary
            ll_cj = float(np.sum(ll_rank))
            ll_car = float(np.sum(car_ll))
            if quiet:  # quiet axes: nothing to rank, compare on the moving axes only
                moving = [d for d in range(p.z.shape[1]) if d not in quiet]
                ll_cj = float(np.sum(ll_rank[moving]))
                ll_car = float(np.sum(np.atleast_1d(car_ll)[moving]))
            extra = CAR_EXTRA_PARAMS * (p.z.shape[1] - len(quiet))
            log.debug(
                "auto model: loglik car %.2f (%d more parameters), cj %.2f", ll_car, extra, ll_cj
            )
            if ll_car - extra > ll_cj:
                return _done(car)
    log.debug("noise choice: %s", choice)
    return _done(
        _finish(
            p,
            F,
            Q1,
            choice,
            smoothed=smoothed,
            coast_s=coast_s,
            model=model,
            backend=backend,
            adaptive=adaptive,
            tau_s=tau_s,
        )
    )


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
) -> list[State]:
    """Turn plane points of many targets into states (one per input point, same order).

    Each target's points are estimated together (both axes), with the measurement
    standard deviations taken from the diagonal of ``cov_mm2`` (estimated from the data
    when they are NaN; the x-y correlation is ignored); ``sigma_scale`` as in
    :func:`smooth` (default: relative weights, scale fitted per axis). Points with
    ``valid=False`` or NaN coordinates are predicted through. A target with fewer than
    ``min_points`` valid points gets invalid NaN states. ``adaptive`` as in :func:`smooth`
    (default: on when ``smoothed``).
    """
    pts = list(points)
    out: list[State | None] = [None] * len(pts)
    groups: dict[str, list[int]] = {}
    for i, pt in enumerate(pts):
        groups.setdefault(pt.target, []).append(i)
    for target, idx in groups.items():
        idx = sorted(idx, key=lambda i: (pts[i].t_s, pts[i].frame))
        t = np.array([pts[i].t_s for i in idx], dtype=float)
        z = np.array([[pts[i].x_mm, pts[i].y_mm] for i in idx], dtype=float)
        ok = np.array([bool(pts[i].valid) for i in idx])
        cov = np.array([_diag2(pts[i].cov_mm2) for i in idx])
        meas = ok[:, None] & np.isfinite(z)
        if np.count_nonzero(meas.all(axis=1)) < min_points:
            log.warning(
                "target %r: %d valid points, too few to estimate",
                target,
                int(np.count_nonzero(meas.all(axis=1))),
            )
            for i in idx:
                out[i] = nan_state(pts[i].frame, pts[i].t_s, target)
            continue
        sig = np.sqrt(cov)
        sigma = sig if np.any(np.isfinite(sig) & meas) else None
        res = _estimate(
            t,
            z,
            sigma,
            meas,
            model=model,
            q=q,
            bandwidth_hz=bandwidth_hz,
            tau_s=tau_s,
            coast_s=coast_s,
            backend="numpy",
            smoothed=smoothed,
            sigma_scale=sigma_scale,
            adaptive=smoothed if adaptive is None else adaptive,
        )
        log.debug(
            "target %r: sigma scale %s, has signal %s", target, res.sigma_scale, res.has_signal
        )
        vv = res.valid.all(axis=1)
        for j, i in enumerate(idx):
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
            out[i] = State(
                frame=pts[i].frame,
                t_s=pts[i].t_s,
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
    return out  # type: ignore[return-value]


def _diag2(cov) -> tuple[float, float]:
    c = np.asarray(cov, dtype=float)
    if c.shape == (2, 2):
        return float(c[0, 0]), float(c[1, 1])
    return float("nan"), float("nan")


# --------------------------------------------------------------------------- car model


def car_bandwidth_hz(params: np.ndarray, q: float, r_mm2: float, dt_s: float) -> float:
    """Frequency at which the ``car`` model's position PSD meets the noise floor ``r dt``."""
    f = np.exp(np.linspace(np.log(0.01), np.log(0.5 / dt_s), 2000))
    above = car_psd(params, q, f) >= r_mm2 * dt_s
    if not np.any(above):
        return float(f[0])
    return float(f[np.flatnonzero(above)[-1]])


def _car_prior(P0: np.ndarray, params, qs) -> np.ndarray:
    """The ``car`` prior: acceleration and its derivatives at their stationary covariance.

    ``P0`` (B, 6, 6) is the diffuse prior of :func:`_prior_cols`; position and velocity
    keep it. The model's acceleration is stationary, so its own covariance is the exact
    prior (a diffuse one lets the first samples' noise into the first accelerations).
    """
    from stvision.estimate._models import car_stationary_cov

    P0 = P0.copy()
    P0[:, 2:, :] = 0.0
    P0[:, :, 2:] = 0.0
    for b, (pd, qd) in enumerate(zip(params, qs, strict=True)):
        P0[b, 2:, 2:] = car_stationary_cov(pd, float(qd))
    return P0


def _car_scaled(p: _Prepared, params):
    """``F, Q1`` of the ``car`` model in scaled coordinates (state i in mm / T^i) and ``g``
    (:class:`~stvision.estimate._kalman.StepTable` s)."""
    from stvision.estimate._models import car_steps

    F, Q1 = car_steps(p.dt, params)
    g = p.T ** np.arange(F.shape[-1])  # well-conditioned covariances
    Fg = F.with_table(F.table * (g[:, None] / g[None, :]))
    return Fg, Q1.with_table(Q1.table * np.outer(g, g)), g


def _stack_steps(tables) -> StepTable:
    """One :class:`StepTable` ``(N, B, n, n)`` of ``B`` of them on the same steps."""
    index = tables[0].index
    for t_ in tables[1:]:
        if t_.index is not index and not np.array_equal(t_.index, index):
            raise ValueError("step tables on different steps")
    return StepTable(np.stack([t_.table for t_ in tables], axis=1), index)


def _car_multi_pass(
    p: _Prepared, items, rho: np.ndarray, *, store: bool | str, smoothed: bool = True
):
    """Filter (and smooth) several ``car`` problems ``items = [(axis, params, q, rscale,
    FQg)]`` with levels ``rho (N, B)`` (column ``b`` for item ``b``) in one pass, in
    scaled coordinates (state ``i`` in mm / T^i).

    Returns the forward pass and, with ``store``, the smoothed (or filtered) means of
    position, velocity and acceleration ``(N, B, 3)`` and their variances ``(N, B, 3)``;
    with ``store="checkpoints"`` the :class:`~stvision.estimate._kalman.Checkpoints` of
    the pass (smooth the chosen problems with them, then divide by ``g``).
    """
    n = 6
    g = p.T ** np.arange(n)
    cols = np.array([it[0] for it in items], dtype=int)
    F = _stack_steps([it[4][0] for it in items])
    Q1 = _stack_steps([it[4][1] for it in items])
    qv = np.array([float(it[2]) for it in items])
    rv = np.array([float(it[3]) for it in items])
    rho = np.asarray(rho, dtype=float)
    x0, P0 = _prior_cols(p, rv, cols, n)
    P0 = _car_prior(P0, [it[1] for it in items], qv * rho[0])
    x0 = x0 * g
    P0 = P0 * np.outer(g, g)
    h = np.zeros(n)
    h[0] = 1.0
    args = (F, Q1, qv, h, Columns(p.z, cols), Columns(p.w, cols, rv), Columns(p.meas, cols))
    kw = dict(n_diffuse=N_DIFFUSE_CAR, qscale_t=None if np.all(rho == 1.0) else rho)
    if store == "checkpoints":
        return kalman_checkpoints(*args, x0, P0, **kw)
    if not store:
        return kalman_forward(*args, x0, P0, store=False, **kw), None, None
    fp, xs, Pd = kalman_smooth(*args, x0, P0, smoothed=smoothed, states=3, **kw)
    g3 = g[:3]
    return fp, xs / g3, Pd / (g3 * g3)


def _car_loglik_batch(p: _Prepared, items) -> np.ndarray:
    """Exact log-likelihoods of ``car`` models ``items = [(axis, params, q, rscale), ...]``.

    The same as :func:`_car_multi_pass` without levels and storage, in one filter pass
    over the batch (one transition matrix per problem and distinct step; memory per
    block of steps).
    """
    n = 6
    g = p.T ** np.arange(n)
    cols = np.array([it[0] for it in items], dtype=int)
    FQ = [_car_scaled(p, pd) for _, pd, _, _ in items]
    F = _stack_steps([f[0] for f in FQ])
    Q1 = _stack_steps([f[1] for f in FQ])
    qv = np.array([float(it[2]) for it in items])
    rv = np.array([float(it[3]) for it in items])
    z = Columns(p.z, cols)
    R = Columns(p.w, cols, rv)
    x0, P0 = _prior_cols(p, rv, cols, n)
    P0 = _car_prior(P0, [it[1] for it in items], qv)
    x0 = x0 * g
    P0 = P0 * np.outer(g, g)
    h = np.zeros(n)
    h[0] = 1.0
    fp = kalman_forward(
        F, Q1, qv, h, z, R, Columns(p.meas, cols), x0, P0, store=False, n_diffuse=N_DIFFUSE_CAR
    )
    return fp.loglik()


CAR_EXTRA_PARAMS = 4  # car has 4 more free parameters per axis than cj (AIC penalty)
CAR_LL_TIE = 2.0  # exact log-likelihood units within which candidates count as tied


def _car_select_axes(p: _Prepared, axes: list[int], zgs: list[np.ndarray], r_noms: np.ndarray):
    """Car parameters of each axis: Whittle local optima ranked by the exact likelihood.

    The Whittle fit weighs every periodogram bin alike, so a sharp, weakly damped factor
    near Nyquist fitted to the noise can win it; the exact (time-domain, prediction-error)
    likelihood on the real time stamps ranks the candidates instead, and among those
    within :data:`CAR_LL_TIE` of the best the one with the lowest equivalent bandwidth is
    kept (the data cannot tell them apart; the smoother one leaks less noise into the
    acceleration). All axes: one batched Whittle search, one scoring pass.
    """
    all_cands = _car_whittle_multi(
        p.T,
        [(zg, float(r), bool(p.trusted[d])) for d, zg, r in zip(axes, zgs, r_noms, strict=True)],
    )
    per_axis = []
    items = []
    for d, cands, r_nom in zip(axes, all_cands, r_noms, strict=True):
        scored = []
        seen: list[np.ndarray] = []
        for pd, qd, rd, _ in cands:
            key = np.log(np.r_[pd, qd, rd])
            if any(np.max(np.abs(key - k_)) < 1e-9 for k_ in seen):
                continue  # the same optimum from another start: same score
            seen.append(key)
            scored.append([0.0, car_bandwidth_hz(pd, qd, rd, p.T), pd, qd, rd])
            items.append((d, pd, qd, rd / float(r_nom)))
        per_axis.append(scored)
    # the exact likelihood of every distinct candidate of every axis: one filter pass
    lls = iter(_car_loglik_batch(p, items))
    out = []
    for d, scored in zip(axes, per_axis, strict=True):
        for s_ in scored:
            s_[0] = float(next(lls))
        best = max(s_[0] for s_ in scored)
        tied = [s_ for s_ in scored if s_[0] >= best - CAR_LL_TIE]
        ll, bw, pd, qd, rd = min(tied, key=lambda s_: s_[1])
        log.debug(
            "axis %d: car candidates (ll, bw) %s",
            d,
            [(round(a, 1), round(b, 1)) for a, b, *_ in scored],
        )
        out.append((pd, qd, rd))
    return out


def _estimate_car(
    p: _Prepared,
    *,
    params: np.ndarray | None,
    q: float | np.ndarray | None,
    coast_s: float,
    smoothed: bool,
    quiet: dict[int, float] | None = None,
    adaptive: bool = False,
) -> EstimateResult | None:
    """``car`` estimate of every axis (None when an axis has too few samples to fit).

    ``quiet`` maps axes without motion above the noise to their measurement variance
    (mm^2): they get critically damped factors at the record's frequency resolution and
    the ``q`` that puts the model's spectrum at the noise floor there (no fit).
    ``adaptive``: try the variance-adaptive process noise on the other axes
    (:func:`_adapt_axis`).
    """
    quiet = quiet or {}
    N, D = p.z.shape
    r_nom = _median_r(p)
    xs = np.empty((N, D, 3))
    Ps = np.empty((N, D, 3))  # variances
    pars = np.empty((D, 4))
    qs, rs, ll, nis, bw = (np.empty(D) for _ in range(5))
    used = np.zeros(D, dtype=bool)
    ll_stat = np.full(D, np.nan)
    rho_all = np.ones((N, D))
    fitted = {}
    if params is None:  # the axes to fit: all at once (one Whittle batch, one scoring pass)
        fit_axes = [d for d in range(D) if d not in quiet]
        zgs = [_regular(p, d) for d in fit_axes]
        if any(zg is None for zg in zgs):
            return None
        if fit_axes:
            sel = _car_select_axes(p, fit_axes, zgs, r_nom[fit_axes])
            fitted = dict(zip(fit_axes, sel, strict=True))
    setup = []
    for d in range(D):
        if params is None and d in quiet:
            tm = p.t[p.meas[:, d]]
            f_q = max(CAR_F_MIN_HZ, 1.0 / max(float(tm[-1] - tm[0]), p.T))
            pd = np.array([f_q, 1.0, f_q, 1.0])
            rd = quiet[d]
            qd = float(rd * p.T / _car_gain2(pd, np.array([2.0 * np.pi * f_q]))[0])
        elif params is None:
            pd, qd, rd = fitted[d]
        else:
            pp = np.asarray(params, dtype=float)
            pd = pp.reshape(-1, 4)[d if pp.size > 4 else 0]
            qd = float(np.broadcast_to(np.asarray(q, dtype=float).reshape(-1), (D,))[d])
            rd = float(r_nom[d])
        setup.append((d, pd, qd, rd / r_nom[d], _car_scaled(p, pd), rd))
    final = None  # the final pass when the candidates' pass gives it
    if adaptive:  # the adaptive candidates of every axis, scored in one pass
        ad = [d for d in range(D) if d not in quiet]
        cand = {}
        for d in ad:
            _, pd, qd, _, _, rd = setup[d]
            cand[d] = _adapt_candidates(
                p, d, _car_gain2_of(pd), 2, qd, rd, float(min(pd[0], pd[2]))
            )
        # the other axes' stationary models ride along: the pass then holds every axis'
        # final model, smoothed from its checkpoints without filtering again
        owner = [d for d in ad for _ in cand[d][0]]
        rhos = [c for d in ad for c in cand[d][0]]
        if smoothed:
            owner += [d for d in range(D) if d not in ad]
            rhos += [np.ones(N)] * (D - len(ad))
        items = [setup[d][:5] for d in owner]
        if smoothed:
            ck = _car_multi_pass(p, items, np.stack(rhos, axis=1), store="checkpoints")
            fp = ck.fp
        elif owner:
            fp = _car_multi_pass(p, items, np.stack(rhos, axis=1), store=False, smoothed=False)[0]
        lls = fp.loglik() if owner else np.zeros(0)
        col = np.array([owner.index(d) if d in owner else -1 for d in range(D)])
        for d in ad:
            rho_d, ll_stat[d] = _adapt_choose(d, *cand[d], lls[col[d] : col[d] + len(cand[d][0])])
            if rho_d is not None:
                rho_all[:, d], used[d] = rho_d, True
                col[d] += next(i for i, c in enumerate(cand[d][0]) if c is rho_d)
        if smoothed:
            g3 = p.T ** np.arange(3)
            x, P = ck.smooth(col, states=3)
            final = (fp.loglik()[col], fp.sum_nis[col], fp.m[col], x / g3, P / (g3 * g3))
    # the final pass of every axis (unless done above)
    groups = [] if final is not None else [list(range(D))]
    for grp in groups:
        fp, x, P = _car_multi_pass(
            p, [setup[d][:5] for d in grp], rho_all[:, grp], store=True, smoothed=smoothed
        )
        final = (fp.loglik(), fp.sum_nis, fp.m, x, P)
    llg, snis, mm, x, P = final
    for d in range(D):
        _, pd, qd, rscale, _, rd = setup[d]
        if adaptive and np.isnan(ll_stat[d]):
            ll_stat[d] = float(llg[d])
        xs[:, d], Ps[:, d] = x[:, d], P[:, d]
        pars[d], qs[d], rs[d] = pd, qd, rscale
        ll[d] = float(llg[d])
        nis[d] = float(snis[d] / max(mm[d], 1))
        bw[d] = car_bandwidth_hz(pd, qd, rd, p.T)
        log.debug("axis %d: car params %s, q %.4g, r %.4g, loglik %.2f", d, pd, qd, rd, ll[d])
    edge = np.where(bw >= 0.45 / p.T, "high", "").astype(object)
    edge[list(quiet)] = "low"
    choice = NoiseChoice(qs, rs, r_nom * rs, bw, ll, "Whittle ML (car)", edge)
    extra = {}
    if adaptive:
        extra = {"adaptive": used, "loglik_stationary": ll_stat}
        if used.any():
            extra["q_scale_t"] = rho_all
    return _result(
        p,
        xs,
        Ps,
        choice,
        ll,
        nis,
        smoothed=smoothed,
        coast_s=coast_s,
        model="car",
        params=pars,
        **extra,
    )


# --------------------------------------------------------------------------- adaptive q
