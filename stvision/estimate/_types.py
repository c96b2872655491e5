"""The offline estimator's shared types: its results, its noise choice, the prepared record.

:class:`EstimateResult` and :class:`NoiseChoice` are public (re-exported by
:mod:`stvision.estimate`); :class:`Prepared` is the validated input record that every
step of the offline estimator (noise tuning, the ``car`` model, the adaptive noise, the
Whittle fit) reads. This module imports nothing else of the estimator, so that each of
those steps can import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from stvision.estimate._checks import AxisChecks

__all__ = [
    "N_DIFFUSE",
    "N_DIFFUSE_CAR",
    "Q_UNITS",
    "EstimateResult",
    "NoiseChoice",
    "NoiseModel",
    "Prepared",
    "bandwidth_from_q",
    "prepare",
    "q_from_bandwidth",
]

N_DIFFUSE = 3  # first measurements per axis left out of the likelihood (diffuse prior)
N_DIFFUSE_CAR = 6  # car model: measurements left out of its likelihood (and of cj's, to compare)

Q_UNITS = {"ca": "mm^2/s^5", "singer": "mm^2/s^5", "cj": "mm^2/s^7", "car": "mm^2/s^11"}
"""Units of the process-noise PSD ``q`` per model."""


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
        ``"car"``, ``"cj"``, ``"ca"`` or ``"singer"`` (``"cj+bias"`` etc. for fusion).
    q_psd : float or ndarray, shape (D,)
        Process-noise PSD used, in :attr:`q_units`: white jerk (mm^2/s^5) for ``ca``,
        white snap (mm^2/s^7) for ``cj``, the driving noise (mm^2/s^5) for ``singer``
        and (mm^2/s^11) for ``car``.
    sigma_mm : ndarray
        Measurement standard deviation used per sample (NaN where no measurement).
    bandwidth_hz : float or ndarray
        Equivalent bandwidth ``(q / (r T))**(1/(2m)) / (2 pi)``: the frequency at which
        the model's position spectrum meets the measurement-noise floor (the smoother's
        gain is 1/2 there), with ``r`` the median measurement variance and ``T`` the
        median step.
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
        and a warning is logged).
    adaptive : bool or ndarray or None
        Per axis: whether the variance-adaptive process noise is used (the process-noise
        PSD at sample ``k`` is ``q_psd * q_scale_t[k]``); None when it was not tried.
    q_scale_t : ndarray or None
        The adaptive process noise's local level per sample (``(N,)`` or ``(N, D)``;
        1 on axes that stay stationary), None when no axis is adaptive. :attr:`q_psd`
        stays the stationary maximum-likelihood level (the online filter's).
    loglik_stationary : float or ndarray or None
        Log-likelihood of the stationary model (one ``q`` for the whole record), beside
        :attr:`loglik` of the model used; None when the adaptive noise was not tried.
    checks : AxisChecks or None
        The self-checks per axis (innovation whiteness, NIS, residual, noise against the
        given sigma; arrays ``(D,)`` also for one axis), what failed and what the output
        of a failed axis is (:attr:`AxisChecks.fallback`); None when not run (the
        filterpy backend, fusion).
    noise : NoiseModel or None
        The measurement-noise model used when it is not white (an AR(1) part and/or a
        periodic, frame-type variance); None for white noise.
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
    checks: AxisChecks | None = None
    noise: NoiseModel | None = None

    @property
    def q_units(self) -> str:
        """Units of :attr:`q_psd`."""
        return Q_UNITS[self.model.split("+")[0]]


@dataclass(frozen=True)
class NoiseModel:
    """A measurement noise that is not white, per axis (``(D,)`` arrays).

    The noise of sample ``k`` is ``s_k (c_k + w_k)``: ``c`` a first-order autoregressive
    (AR(1)) sequence with coefficient ``ar1`` per median step (``ar1 ** (dt / T)`` over a
    step ``dt``), ``w`` white, ``white_share`` of the variance; ``s_k^2`` the given
    relative variance of the sample (the tracker's) times ``phase_scale[(k - phase0) %
    period]``, a variance pattern that repeats every ``period`` samples (a video codec's
    group of pictures: intra-coded frames have less error), 1 when ``period`` is 0.
    """

    ar1: np.ndarray
    white_share: np.ndarray
    period: int = 0
    phase_scale: np.ndarray | None = None

    def describe(self, d: int) -> str:
        """A short text for axis ``d``."""
        out = f"AR(1) {float(self.ar1[d]):.2f}, white {100 * float(self.white_share[d]):.0f} %"
        if self.period and self.phase_scale is not None:
            lo, hi = float(np.min(self.phase_scale)), float(np.max(self.phase_scale))
            out += f", variance pattern of period {self.period} (x{lo:.2f}-x{hi:.2f})"
        return out


@dataclass(frozen=True)
class NoiseChoice:
    """Noise levels chosen by :func:`~stvision.estimate.tune_noise` (per axis, ``(D,)``).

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
    smoother is then close to a low-pass ``1 / (1 + (w / w_c)**6)``. ``order`` is the
    model's number of states ``m`` (the spectrum ``q / w**(2m)``; 4 for ``cj``).
    """
    return float((2.0 * np.pi * bandwidth_hz) ** (2 * order) * sigma_mm**2 * dt_s)


def bandwidth_from_q(q: float, sigma_mm: float, dt_s: float, order: int = 3) -> float:
    """Inverse of :func:`q_from_bandwidth` (Hz)."""
    r = max(sigma_mm**2 * dt_s, 1e-300)
    return float((max(q, 0.0) / r) ** (1.0 / (2 * order)) / (2.0 * np.pi))


@dataclass(frozen=True)
class Prepared:
    """A record checked and arranged for the estimator: ``N`` samples of ``D`` axes.

    Attributes
    ----------
    t_s : ndarray, shape (N,)
        Sample times (s), non-decreasing.
    dt_s : ndarray, shape (N,)
        Steps to each sample (s); ``dt_s[0] = 0``.
    z_mm : ndarray, shape (N, D)
        Measured positions.
    measured : ndarray of bool, shape (N, D)
        Samples to use (finite and valid).
    var_mm2 : ndarray, shape (N, D)
        Measurement variance per sample: the given sigma squared (times the given
        factor), or, on an axis without sigma, a rough estimate from the data.
    sigma_given : ndarray of bool, shape (D,)
        Whether the axis' sigma was given.
    step_s : float
        Median step (s).
    one_axis : bool
        The positions were given as ``(N,)``: results are returned as ``(N,)``.
    scale_fitted : ndarray of bool, shape (D,)
        The given sigma is a relative weight only: its scale is fitted.
    sigma_factor : float
        Factor applied to the given sigmas (``sigma_scale`` a number; else 1).
    """

    t_s: np.ndarray
    dt_s: np.ndarray
    z_mm: np.ndarray
    measured: np.ndarray
    var_mm2: np.ndarray
    sigma_given: np.ndarray
    step_s: float
    one_axis: bool
    scale_fitted: np.ndarray
    sigma_factor: float = 1.0

    @property
    def n_axes(self) -> int:
        return self.z_mm.shape[1]

    @property
    def sigma_trusted(self) -> np.ndarray:
        """(D,) bool: sigma given and trusted in absolute terms."""
        return self.sigma_given & ~self.scale_fitted

    def median_var_mm2(self) -> np.ndarray:
        """(D,) median measurement variance of the measured samples (of all when none)."""
        out = np.empty(self.n_axes)
        for d in range(self.n_axes):
            m = self.measured[:, d]
            var = self.var_mm2[m, d] if np.any(m) else self.var_mm2[:, d]
            out[d] = float(np.median(var))
        return out


def _sigma_factor(sigma_scale) -> float | None:
    """None for ``"auto"``, else the positive factor."""
    if isinstance(sigma_scale, str):
        if sigma_scale != "auto":
            raise ValueError(f"sigma_scale must be 'auto' or a number > 0, got {sigma_scale!r}")
        return None
    f = float(sigma_scale)
    if not (f > 0 and np.isfinite(f)):
        raise ValueError(f"sigma_scale must be 'auto' or a number > 0, got {sigma_scale!r}")
    return f


def prepare(t_s, z_mm, sigma_mm, valid, sigma_scale="auto") -> Prepared:
    """Check and arrange the inputs of :func:`~stvision.estimate.smooth` (same meaning).

    Raises
    ------
    ValueError
        Shapes that do not match, no samples, times not finite or decreasing, a bad
        ``sigma_scale``.
    """
    factor = _sigma_factor(sigma_scale)
    t = np.asarray(t_s, dtype=float).reshape(-1)
    z = np.asarray(z_mm, dtype=float)
    one_axis = z.ndim == 1
    if one_axis:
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
    measured = np.isfinite(z)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.ndim == 1:
            v = v[:, None]
        measured &= np.broadcast_to(v, (N, D))
    pos = dt[dt > 0]
    step_s = float(np.median(pos)) if pos.size else 1.0
    var, given = _variances(t, z, measured, sigma_mm, factor)
    fitted = given & (factor is None)
    return Prepared(t, dt, z, measured, var, given, step_s, one_axis, fitted, factor or 1.0)


def _variances(t, z, measured, sigma_mm, factor: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Measurement variances ``(N, D)`` and whether each axis' sigma was given ``(D,)``.

    Non-finite or non-positive sigmas are filled with the median of the measured ones;
    an axis without any gets :func:`_rough_noise_var` of its data.
    """
    N, D = z.shape
    var = np.empty((N, D))
    given = np.zeros(D, dtype=bool)
    sig = None
    if sigma_mm is not None:
        s = np.asarray(sigma_mm, dtype=float)
        if s.ndim == 1 and s.size == N and (D > 1 or N > 1):
            s = s[:, None]
        sig = np.array(np.broadcast_to(s, (N, D)), dtype=float)
    for d in range(D):
        m = measured[:, d]
        if sig is not None:
            sd = sig[:, d]
            ok = np.isfinite(sd) & (sd > 0)
            if np.any(ok & m):
                fill = float(np.median(sd[ok & m]))
                sd = np.where(ok, sd, fill)
                var[:, d] = np.maximum(sd * (factor or 1.0), 1e-9) ** 2
                given[d] = True
                continue
        var[:, d] = _rough_noise_var(z[:, d], m)
    return var, given


def _rough_noise_var(z: np.ndarray, m: np.ndarray) -> float:
    """Rough white-noise variance from third differences (an upper bound for smooth motion)."""
    zz = z[m]
    if zz.size < 8:
        return 1e-4
    d3 = np.diff(zz, 3)
    mad = 1.4826 * np.median(np.abs(d3 - np.median(d3)))
    var = mad**2 / 20.0
    scale = float(np.ptp(zz)) if zz.size else 1.0
    return float(max(var, (1e-9 * max(scale, 1e-3)) ** 2, 1e-12))
