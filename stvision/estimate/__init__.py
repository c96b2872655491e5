"""State estimation: Kalman filter, RTS smoother, online filter, accelerometer fusion.

Model
-----
Each axis of each target is an independent linear Gaussian state-space model sampled
at the measurement times (irregular steps and gaps are fine: the matrices are built for
each step, so the covariance grows through a gap):

``auto`` (default)
    ``car`` or ``cj``, whichever gives the innovations the higher likelihood (same samples);
``car``
    continuous-time autoregressive model of order 6: a double integrator times two damped
    second-order (resonant) factors, ``s^2 (s^2 + 2 z1 w1 s + w1^2)(s^2 + 2 z2 w2 s + w2^2)
    p = w``. One factor sits on a structural mode, the other shapes the roll-off. Its five
    parameters (``f1, z1, f2, z2, q``; and ``r`` when sigma is unknown) are fitted by Whittle
    maximum likelihood on the periodogram of the Hann-tapered second difference of the data
    (interpolated to the median step for the fit only), then the exact Kalman smoother runs
    on the real time stamps (gaps, irregular steps). This is a Kalman smoother with a
    spectral prior learned from the data's own PSD; ``EstimateResult.model_params`` holds
    ``(f1_hz, zeta1, f2_hz, zeta2)`` per axis and :meth:`OnlineEstimator.from_result` uses it.
``cj``
    constant jerk driven by white snap: state ``(p, v, a, j)``, process-noise PSD ``q``
    in mm^2/s^7 (an integrated random walk of order 4);
``ca``
    constant acceleration driven by white jerk: state ``(p, v, a)``, ``q`` in mm^2/s^5;
``singer``
    acceleration a first-order Gauss-Markov process of time constant ``tau_s``
    (Singer 1970), driving-noise PSD ``q`` in mm^2/s^5.

Measurements ``z_k = p(t_k) + e_k`` with ``var(e_k) = sigma_k**2`` from the tracker (the
diagonal of ``PlanePoint.cov_mm2``), or ``r`` estimated from the data.

Process noise with a physical meaning
-------------------------------------
The model's position spectrum ``q / w**(2m)`` (``m`` = 3 for ``ca``, 4 for ``cj``)
meets the white measurement-noise floor ``sigma**2 T`` at ``w_c``: the *equivalent
bandwidth* ``f_c = (q / (sigma**2 T))**(1/(2m)) / (2 pi)`` in Hz. The steady-state
smoother is then close to the low-pass ``1 / (1 + (f/f_c)**(2m))``. ``bandwidth_hz``
is accepted in place of ``q`` everywhere, and reported in every result.

Automatic choice (default)
--------------------------
Maximum likelihood over the innovation sequence of the forward filter (prediction-error
decomposition, Harvey 1989 ch. 3; Schweppe 1965):
``log L = -1/2 sum_k (log 2 pi S_k + nu_k**2 / S_k)`` over all measurements but the first
``n`` (the prior is diffuse). The search is one-dimensional in ``log f_c``: a coarse grid
from 0.05 Hz to Nyquist (20 points), a fine grid (9 points) around the best, and a
parabola through the best three. All candidates and both axes run in one vectorised
filter pass. When ``sigma_mm`` is not given, ``R = c r0``, ``Q = c lambda Q1`` and the
scale ``c`` is concentrated out of the likelihood (``c = mean(nu**2 / S)``), so the search
stays one-dimensional over the ratio ``lambda = q / r`` and yields both ``q`` and ``r``.
Likelihood also ranks models: on shake-table motions ``cj`` beats ``ca`` (the white-jerk
model cannot predict the jerk of an oscillation and its ML bandwidth comes out too high).

The ``car`` model's acceleration is stationary, so its filter starts from the model's
stationary acceleration covariance (position and velocity diffuse). Its Whittle fit
(:mod:`stvision.estimate._whittle`) runs batched Fisher scoring with the analytic gradient
from several starts; the local optima are ranked by the exact likelihood.

Non-stationary motion (default with a fitted ``q``)
---------------------------------------------------
An earthquake record rises, holds and decays; one ``q`` over-smooths its strong phase or
under-smooths the rest and its ends. After the stationary fit, the process noise becomes
``q rho(t)``, the motion's local level fitted frame by frame with the model's shape held
(:mod:`stvision.estimate._adaptive`), kept only when the exact likelihood beats the
stationary model's by more than one unit per frame (AIC). ``smooth(adaptive=False)`` keeps
one ``q``; ``EstimateResult.adaptive``, ``q_scale_t`` and ``loglik_stationary`` report it.

Offline
-------
:func:`smooth` (forward filter + Rauch-Tung-Striebel smoother, zero lag; ``backend=
"filterpy"`` runs the same with filterpy's ``KalmanFilter`` and ``rts_smoother`` as a
reference), :func:`kalman_filter` (causal over a record), :func:`estimate_states`
(``PlanePoint`` -> ``State`` for many targets).

Online
------
:class:`OnlineEstimator`, :class:`OnlineBank`: constant cost per step, ``predict(t_s)``
ahead for latency compensation, coast and re-initialisation.

Accelerometer fusion
--------------------
:func:`fuse`: multi-rate filter + smoother in the spirit of Smyth & Wu (2007) with an
accelerometer bias state and clock offset (given or estimated by cross-correlation),
output at the accelerometer's rate.
"""

from stvision.estimate.fusion import accel_noise_std, estimate_clock_offset, fuse
from stvision.estimate.offline import (
    Q_UNITS,
    EstimateResult,
    NoiseChoice,
    bandwidth_from_q,
    coast_mask,
    estimate_states,
    kalman_filter,
    q_from_bandwidth,
    smooth,
    tune_noise,
)
from stvision.estimate.online import OnlineBank, OnlineEstimator

__all__ = [
    "Q_UNITS",
    "EstimateResult",
    "NoiseChoice",
    "OnlineBank",
    "OnlineEstimator",
    "accel_noise_std",
    "bandwidth_from_q",
    "coast_mask",
    "estimate_clock_offset",
    "estimate_states",
    "fuse",
    "kalman_filter",
    "q_from_bandwidth",
    "smooth",
    "tune_noise",
]
