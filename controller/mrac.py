"""Model-reference adaptive control of the table: the paper's section 2.2, made correct.

What is implemented
-------------------
Three parts, all active by default (``MRACDesign`` switches each off for ablations):

1. **Baseline outer loop and reference model** (unchanged design). The "plant" of the outer
   loop is the table closed by the inner loop-shaping controller (nominal eq. 15), fitted as
   ``d'' = w_m^2 (u - d) - 2 z_m w_m d'``. Integral-augmented state ``x = [x_I, d, d']``
   (``x_I' = d - r``), LQR gain ``K_x``, Hurwitz ``A_ref = A - B K_x`` and the reference model
   ``x_ref' = A_ref (x_ref - x*) + x*'`` with ``x* = [0, r, r']``, started on the record (zero
   lag). Reference feedforward: the stable (offline, FFT) inverse of the nominal inner loop on
   the known drive record (``prepare``), or ``r + 2 z_m r'/w_m + r''/w_m^2`` without preview.
   ``u_bl = u_ff - K_x (x - x_ref)`` goes through the paper's 50 Hz Butterworth as the
   displacement command of the inner loop.

2. **Adaptive law** (the paper's eqs. 9-14 on the error model that the plant really has).
   With the specimen, the table obeys (eq. 1 with the servo-valve of eq. 15; the oil column
   is eq. 15's 21 Hz pair, see :mod:`controller.plant`) ::

       d = gamma G_n(s) u  -  P_n(s) F_b,      F_b = m_1 d1'' + m_2 d2''

   ``G_n`` = eq. (15), ``P_n`` = force -> displacement of the nominal table, ``gamma`` the
   unknown valve-gain factor (the paper's control effectiveness ``wedge = 1/m_t``), ``m_1,
   m_2`` the unknown floor masses, ``d1'', d2''`` the floor accelerations measured by vision.
   Filtering both sides by a stable ``F(s)`` (0.3 Hz high-pass x 20 Hz low-pass; it removes
   the integrator) gives a linear-in-the-weights error model ::

       z = F d_meas = theta^T psi,   theta = [gamma, m_1, m_2],
       psi = [F G_n u(t - tau), -F P_n d1''(t), -F P_n d2''(t)]

   (``u`` delayed by the feedback's own latency ``tau = t - feedback.t_s``; exact zero-/first-
   order-hold discretisation). The estimation error ``eps = z - theta_hat^T psi`` plays the
   role of ``e^T P B`` of eq. (14) and ``psi`` (the filtered regressor) that of ``phi``::

       theta_hat' = Gamma Proj(theta_hat, psi eps / m^2),   m^2 = 1 + |psi|^2 / psi_0^2

   with ``Gamma(t)`` the least-squares covariance (``law="ls"``, default; Lyapunov function
   ``V = theta~^T Gamma^-1 theta~``, ``V' <= -eps^2/m^2`` without forgetting) or a constant
   ``Gamma`` (``law="gradient"``: ``V = theta~^T Gamma^-1 theta~`` as eq. 11 without the
   ``e`` term). Least squares is the default because the two floor regressors are ~98 %
   correlated (the frame moves almost rigidly below its first mode): a constant gain converges
   only along their sum. Robustness: smooth projection on ``gamma in [0.5, 2]`` and ``m_i in
   [0, 2000] kg``, normalisation, forgetting with a covariance bound, optional dead zone and
   sigma-modification, adaptation frozen while the valve saturates (anti-windup).

3. **Use of the weights (certainty equivalence).**
   * specimen-force compensation at the valve, where the force is matched:
     ``u_ad = w_1 L~(s) d1'' + w_2 L~(s) d2''`` with ``w_i = m_i_hat v_n / gamma_hat`` in V per
     mm/s^2 (``v_n`` = volts that balance 1 N at DC; the true values are
     :meth:`controller.plant.ServoHydraulicTable.ideal_floor_weights`), and ``L~`` a causal
     approximation of ``L = P_n / (G_n v_n)`` times the feedback delay's lead, fitted with a
     penalty on the table-acceleration noise it would inject (``comp_noise_weight``);
   * gain compensation: the inner loop's output is scaled by ``1/gamma_hat``;
   * model-based displacement feedback for the inner loop (noise): ``d_fb = F_o d_meas +
     (1 - F_o)(gamma_hat G_n u - P_n F_b_hat)``, ``F_o`` a 5 Hz 2nd-order low-pass. With an
     exact model ``d_fb = d + F_o noise``: the loop is unchanged, the 0.02 mm displacement
     noise no longer reaches the valve above 5 Hz.

Symbols (paper -> here): ``X_p = [d_t, d_t']`` -> ``[d, v]``; ``X`` (eq. 3) -> ``[x_I, d,
v]``; ``E_r = I`` (eq. 4) -> integral state ``x_I`` (the paper's ``A`` cannot be made
Hurwitz); ``A_r``, ``K`` (eq. 6) -> ``A_ref``, ``K_x`` (LQR); ``c(t)`` (eq. 5) -> ``x*``
and the preview; ``wedge = 1/m_t`` -> ``gamma`` (valve gain); ``W_p = [-m_1/m_t, -m_2/m_t]``,
``sigma_p = [d1'', d2'']`` -> ``m_1, m_2`` (diagnostics ``m1_hat_kg``, ``w_floor1`` ...),
regressor ``psi``; ``W^T phi`` with ``phi = [sigma_p, -K X]`` -> ``u_ad`` plus the
``1/gamma_hat`` scaling of the baseline (inner-loop) command; ``e^T P B`` (eq. 14) -> the
normalised estimation error ``eps/m^2``; ``gamma`` (eq. 11) -> ``Gamma``; the Lyapunov
equation ``A_r^T P + P A_r = -I`` (eq. 13) is kept for the reference model (``self.P``, with a
general ``Q``) but the adaptive law's Lyapunov function is the one above.

Departures from the paper and why: (i) the specimen force enters the actuator's flow
equation, the MRAC's command the inner loop's displacement set-point: the paper's error
equation (10) does not hold for this plant (the adaptation based on ``e^T P B`` of the
tracking error diverged), so the adaptive law runs on the identifier error model above (an
indirect / certainty-equivalence MRAC) and the compensation is injected at the valve, not
through the 50 Hz filter; (ii) a valve-gain estimate instead of ``wedge = 1/m_t``; (iii)
integral state, preview feedforward, projection, normalisation, least squares, anti-windup;
(iv) the model-based displacement feedback. What is known to the controller: eq. (15), the
choice of its 21 Hz pair as the oil column and the nominal table mass (500 kg); not the
specimen's masses, stiffnesses or damping, nor the valve gain.

Known limits: with the white 100 mm/s^2 acceleration noise of the vision model the split
between ``m_1`` and ``m_2`` is biased (errors in variables on strongly correlated
regressors: typically ``w_1`` 10-25 % low, ``w_2`` 0-12 % high, their sum within ~7 %);
without noise the weights converge to within a few per cent. ``L~`` trades in-band accuracy
(phase error ~15 deg at 2.5 Hz, ~40 deg at 6.4 Hz, ~50 deg at 8 Hz) for noise.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from controller.api import Command, Reference
from controller.filters import butter50
from controller.linsys import fanout, freq, parallel, series, ss, tf
from controller.loopshaping import LoopShaping, LoopShapingDesign, freq_response
from controller.plant import ServoHydraulicTable, eq15_tf
from stvision.records import Feedback

__all__ = [
    "MRACDesign",
    "MRAC",
    "SpecimenModel",
    "proj",
    "inner_loop_model",
    "nominal_inner_loop_response",
    "preview_feedforward",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class MRACDesign:
    """Tuning of the MRAC (outer loop, reference model, adaptation, compensation)."""

    # --- baseline outer loop and reference model (LQR on the inner-loop model)
    q_int: float = 1.0  # LQR weight on the integral of the displacement error
    q_d: float = 0.01  # on displacement error
    q_v: float = 1e-6  # on velocity error
    r_u: float = 1.0  # on the command
    q_lyap: tuple[float, float, float] = (1.0, 1.0, 1e-4)
    design_delay_s: float = 2e-3  # feedback delay assumed by the design
    fit_band_hz: float = 8.0
    filter_hz: float = 50.0
    preview_cut_hz: float | None = 30.0  # roll-off of the preview inverse (None: no preview)
    # --- adaptation (weights theta = [gamma, m1, m2]: valve-gain factor, floor masses)
    adapt: bool = True
    law: str = "ls"  # "ls": Gamma(t) = least-squares covariance; "gradient": constant Gamma
    gamma: tuple[float, float, float] = (20.0, 20.0, 20.0)  # gradient rates (normalised)
    ls_initial: tuple[float, float, float] = (1.0, 1e4, 1e4)  # P(0) (normalised units)
    ls_forget_s: float | None = 30.0  # forgetting time constant of the least squares
    adapt_every: int = 4  # adaptation period in control periods
    mass_scale_kg: float = 100.0  # normalisation of the mass weights (a unit, not a prior)
    psi_scale_mm: float = 0.05  # regressor normalisation m^2 = 1 + |psi|^2 / psi_scale^2
    gain_bounds: tuple[float, float] = (0.5, 2.0)  # projection set of the valve-gain factor
    mass_bound_kg: float = 2000.0  # projection set of each floor mass: [0, bound]
    proj_eps: float = 0.1
    sigma: float = 0.0  # sigma-modification toward the initial weights (1/s)
    dead_zone_mm: float = 0.0  # no adaptation while |epsilon| * m is below this
    id_highpass_hz: float = 0.3  # identifier filter F(s): high-pass ...
    id_lowpass_hz: float = 20.0  # ... and 2nd-order low-pass
    initial_masses_kg: tuple[float, float] = (0.0, 0.0)
    # --- use of the adapted weights
    gain_compensation: bool = True  # scale the inner loop by 1/gamma_hat
    force_compensation: bool = True  # add the specimen-force voltage w_hat^T phi
    comp_fit_hz: tuple[float, float] = (0.2, 12.0)  # band of the causal inverse fit
    comp_rolloff_hz: float = 30.0
    comp_noise_weight: float = 1000.0  # noise penalty of the causal inverse fit (0: pure fit)
    observer_hz: float | None = 5.0  # complementary-filter corner of the model-based feedback


def proj(theta: float, y: float, bound: float, eps: float = 0.1, centre: float = 0.0) -> float:
    """Scalar smooth projection operator ``Proj(theta, y)`` (L&W, eq. 11.25).

    With ``f = ((1 + eps) (theta - c)^2 - bound^2) / (eps bound^2)``, returns ``y`` inside
    the set ``f <= 0``; in the boundary layer ``0 < f <= 1`` the outward component is scaled
    by ``1 - f``; ``|theta - c|`` never exceeds ``bound`` under ``theta' = Proj(theta, y)``.
    """
    t = theta - centre
    f = ((1 + eps) * t * t - bound * bound) / (eps * bound * bound)
    if f > 0 and y * t > 0:
        return y * (1 - min(f, 1.0))
    return y


def inner_loop_model(
    inner: LoopShapingDesign, dt_s: float, delay_s: float, band_hz: float, filter_hz: float
) -> tuple[float, float]:
    """Fit ``1/T(s) = 1 + a1 s + a2 s^2`` to the nominal inner loop; returns ``(w_m, z_m)``."""
    f = np.linspace(0.1, band_hz, 200)
    num, den = eq15_tf()
    _, g = scipy.signal.freqs(num, den, worN=2 * np.pi * f)
    lo = freq_response(inner, f, dt_s) * g * np.exp(-2j * np.pi * f * (delay_s + dt_s / 2))
    b50 = butter50(dt_s, filter_hz).freqz(f, dt_s)
    t = lo / (1 + lo) * b50
    s = 2j * np.pi * f
    y = 1 / t - 1
    m = np.concatenate([np.stack([s.real, (s**2).real], 1), np.stack([s.imag, (s**2).imag], 1)])
    rhs = np.concatenate([y.real, y.imag])
    (a1, a2), *_ = np.linalg.lstsq(m, rhs, rcond=None)
    w = 1 / math.sqrt(a2)
    return w, a1 * w / 2


def nominal_inner_loop_response(
    inner: LoopShapingDesign, dt_s: float, delay_s: float, filter_hz: float, f_hz: np.ndarray
) -> np.ndarray:
    """Discrete closed-loop response, command ``u`` -> table displacement, on nominal eq. (15).

    Exactly the sampled loop of the runner: Butterworth ``B(z)``, loop-shaping ``K(z)``,
    zero-order-hold eq. (15) ``P(z)``, feedback delay ``delay_s``:
    ``B K P / (1 + K P e^{-j w delay})``.
    """
    from controller.plant import TransferFunctionTable

    f_hz = np.maximum(np.asarray(f_hz, float), 1e-4)  # the integrator: T(DC) = 1
    p = TransferFunctionTable(dt_s).displacement_response(f_hz)
    k = freq_response(inner, f_hz, dt_s)
    b = butter50(dt_s, filter_hz).freqz(f_hz, dt_s)
    lo = k * p
    return b * lo / (1 + lo * np.exp(-2j * np.pi * f_hz * delay_s))


def preview_feedforward(
    r_mm: np.ndarray, t_response: np.ndarray, f_hz: np.ndarray, f_cut_hz: float
) -> np.ndarray:
    """Stable (non-causal) inversion of the nominal loop: ``U = R / T`` below ``f_cut_hz``.

    The whole drive record is known before a shake-table test, so the feedforward command is
    computed offline (Devasia-style stable inversion, by FFT with zero padding); above
    ``f_cut_hz`` the inverse is rolled off with a raised cosine to keep the command smooth.
    """
    n = r_mm.size
    rf = np.fft.rfft(r_mm, 2 * n)
    roll = np.where(
        f_hz <= f_cut_hz,
        1.0,
        np.where(f_hz < 1.5 * f_cut_hz, 0.5 * (1 + np.cos(np.pi * (f_hz / f_cut_hz - 1) / 0.5)), 0),
    )
    u = np.fft.irfft(rf / t_response * roll, 2 * n)[:n]
    return u


class SpecimenModel:
    """What the MRAC knows of the table: the nominal bare servo-hydraulic model.

    Eq. (15) with the oil column taken as its 21 Hz pair (see :mod:`controller.plant`)
    gives, besides the voltage path ``G_n(s)`` (= eq. 15), the path of a force acting on the
    table, ``P_n(s)``: ``d = gamma G_n u - P_n F_b`` with ``F_b = m_1 d1'' + m_2 d2''`` (eq. 1).
    Only the nominal table (eq. 15 and the nominal moving mass) is used; the specimen's masses,
    stiffnesses and damping and the valve-gain factor ``gamma`` are unknown.
    """

    def __init__(self) -> None:
        tab = ServoHydraulicTable(1e-3)
        a, bu, bf, cv = tab.velocity_model()
        self.vel_u = ss(a, bu, cv)  # V -> mm/s
        self.vel_f = ss(a, bf, cv)  # N (external, +d) -> mm/s
        # a force does not reach the valve states (they do not depend on P, v_t): the force
        # path is exactly the last two states [P, v_t]
        keep = np.arange(a.shape[0] - 2, a.shape[0])
        self.vel_f_min = ss(a[np.ix_(keep, keep)], bf[keep], cv[keep])
        f0 = np.array([1e-4])
        # volts per newton that cancel a force at DC (ratio of the two paths)
        self.v_per_n = float(np.real(freq(self.vel_f, f0)[0] / freq(self.vel_u, f0)[0]))

    def force_inverse_response(self, f_hz: np.ndarray) -> np.ndarray:
        """``L(jw) = P_n / (G_n v_per_n)``: voltage per newton that cancels a force, DC = 1."""
        return freq(self.vel_f, f_hz) / freq(self.vel_u, f_hz) / self.v_per_n


def _fit_force_inverse(
    model: SpecimenModel,
    lead_s: float,
    band_hz: tuple[float, float],
    rolloff_hz: float,
    noise_weight: float,
    noise_V: float = 7e-3,
    notch_zeta: float = 0.5,
):
    """Causal, stable approximation ``L~(s)`` of ``L(s) e^{s lead}``, traded against noise.

    ``L~(s) = N32(s)/D32(s) (1 + b1 s + b2 s^2) / ((1 + s/w_a) B2(s))``: ``N32`` is eq. (15)'s
    lightly damped 32 Hz pair (a zero pair of ``L``: a notch, which also keeps noise away from
    that mode), ``D32`` the same frequency with damping ``notch_zeta``, ``w_a`` the 8.06 Hz
    zero of eq. (15) (a pole of ``L``), ``B2`` a 2nd-order Butterworth at ``rolloff_hz``.
    ``b1, b2`` by linear least squares minimising the relative error over ``band_hz`` plus
    ``noise_weight`` times the table-acceleration noise (through eq. 16) that white floor-
    acceleration noise (``noise_V`` volts RMS after the weights) would cause over 15-500 Hz.
    Returns the state-space block and the largest relative error over the band.
    """
    from controller.plant import EQ16_DEN, EQ16_NUM, split_eq15

    num, _ = eq15_tf()
    z = np.roots(np.trim_zeros(num, "b"))
    wa = float(np.min(np.abs(z[z.real < 0])))
    _, d_rest, _, _ = split_eq15()
    p = np.roots(d_rest)
    p32 = p[np.argmin(np.abs(p))]
    w32 = abs(p32)
    z32 = -p32.real / w32
    nn = np.array([1 / w32**2, 2 * z32 / w32, 1.0])
    dn = np.array([1 / w32**2, 2 * notch_zeta / w32, 1.0])
    _, az = scipy.signal.butter(2, 2 * np.pi * rolloff_hz, analog=True)
    dpoly = np.polymul(np.polymul([1 / wa, 1.0], dn), az / az[-1])
    f = np.linspace(band_hz[0], band_hz[1], 300)
    s = 2j * np.pi * f
    target = model.force_inverse_response(f) * np.exp(s * lead_s)
    den, nnv = np.polyval(dpoly, s), np.polyval(nn, s)
    a1 = np.stack([nnv * s / den, nnv * s**2 / den], 1) / target[:, None] / math.sqrt(f.size)
    r1 = (1.0 - nnv / den / target) / math.sqrt(f.size)
    fh = np.linspace(15.0, 499.0, 400)
    sh = 2j * np.pi * fh
    _, gh = scipy.signal.freqs(EQ16_NUM, EQ16_DEN, worN=2 * np.pi * fh)
    dh, nh = np.polyval(dpoly, sh), np.polyval(nn, sh)
    sc = noise_V * math.sqrt((fh[1] - fh[0]) / 500.0 * noise_weight) / 1000.0  # per m/s^2
    a2 = np.stack([gh * nh * sh / dh, gh * nh * sh**2 / dh], 1) * sc
    r2 = -gh * nh / dh * sc
    aa = np.concatenate([a1, a2])
    rr = np.concatenate([r1, r2])
    (b1, b2), *_ = np.linalg.lstsq(
        np.concatenate([aa.real, aa.imag]), np.concatenate([rr.real, rr.imag]), rcond=None
    )
    sys = tf(np.polymul(nn, [b2, b1, 1.0]), dpoly)
    err = float(np.max(np.abs(freq(sys, f) / target - 1)))
    return sys, err


class MRAC:
    """Adaptive controller: outer MRAC loop + 50 Hz Butterworth + loop-shaping inner loop."""

    name = "mrac"

    def __init__(
        self, design: MRACDesign | None = None, inner: LoopShapingDesign | None = None
    ) -> None:
        self.design = design or MRACDesign()
        self.inner_design = inner or LoopShapingDesign()
        self._diag = {
            "w_floor1": 0.0,
            "w_floor2": 0.0,
            "gain_hat": 1.0,
            "m1_hat_kg": 0.0,
            "m2_hat_kg": 0.0,
            "u_ad_V": 0.0,
        }
        self._model: SpecimenModel | None = None

    def reset(self, dt_s: float) -> None:
        """Design for control period ``dt_s`` and clear every state (weights to their start)."""
        self._design_outer_loop(dt_s)
        if self._model is None:
            self._model = SpecimenModel()
        self._design_filter_bank(float(dt_s))
        self._reset_adaptation()

    def _design_outer_loop(self, dt_s: float) -> None:
        """Inner loop, 50 Hz filter, inner-loop model, LQR gains and the reference model."""
        d = self.design
        self.dt = float(dt_s)
        self.inner = LoopShaping(self.inner_design)
        self.inner.reset(dt_s)
        self.filt = butter50(dt_s, d.filter_hz)
        wm, zm = inner_loop_model(
            self.inner_design, dt_s, d.design_delay_s, d.fit_band_hz, d.filter_hz
        )
        self.wm, self.zm = wm, zm
        a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -(wm**2), -2 * zm * wm]])
        b = np.array([[0.0], [0.0], [wm**2]])
        q = np.diag([d.q_int, d.q_d, d.q_v])
        p_are = scipy.linalg.solve_continuous_are(a, b, q, np.array([[d.r_u]]))
        self.kx = (b.T @ p_are / d.r_u).ravel()
        self.a_ref = a - b @ self.kx[None, :]
        self.P = scipy.linalg.solve_continuous_lyapunov(self.a_ref.T, -np.diag(d.q_lyap))
        self._kx = self.kx.tolist()
        self._aref = self.a_ref.ravel().tolist()
        self._c1 = 2 * zm / wm
        self._c2 = 1 / wm**2
        self._uff = None
        self.x_i = 0.0
        self.xr = None

    def _design_filter_bank(self, dt: float) -> None:
        """The identifier filters, the force-inverse fit and the discrete filter bank."""
        d = self.design
        mdl = self._model
        self.v_per_n = mdl.v_per_n
        wh = 2 * math.pi * d.id_highpass_hz
        wl = 2 * math.pi * d.id_lowpass_hz
        lp = tf([wl**2], [1.0, math.sqrt(2) * wl, wl**2])
        f2 = series(tf([1.0], [1.0, wh]), lp)  # F(s) = s F2(s) applied to velocities
        fz = series(tf([1.0, 0.0], [1.0, wh]), lp)  # F(s) on the measured displacement
        lead = d.design_delay_s + 1.5 * dt
        self.comp_sys, self.comp_fit_err = _fit_force_inverse(
            mdl, lead, d.comp_fit_hz, d.comp_rolloff_hz, d.comp_noise_weight
        )
        # Filter bank, one single-input multi-output block per input:
        #   u(t - delay) -> [psi_u, obs_u];  a_i -> [psi_i, obs_i, phi_i];  d -> [z, obs_d]
        # (obs_*: the model-based displacement feedback, see the module doc). The valve voltage
        # is piecewise constant (zero-order hold, exact); the measured signals are samples of
        # continuous ones (first-order hold).
        self._obs = d.observer_hz is not None
        wo = 2 * math.pi * (d.observer_hz or 1.0)
        obs_lo = tf([wo**2], [1.0, math.sqrt(2) * wo, wo**2])  # F_o
        obs_hi = tf([1.0, math.sqrt(2) * wo], [1.0, math.sqrt(2) * wo, wo**2])  # (1 - F_o)/s
        af, bf, cf, df = mdl.vel_f_min
        vel_floor = (af, -1e-3 * bf, cf, df)  # per kg: F_ext = -F_b = -m a 1e-3 (a in mm/s^2)
        chans = [
            (fanout(mdl.vel_u, [f2, obs_hi]), "zoh"),
            (parallel(fanout(vel_floor, [f2, obs_hi]), self.comp_sys), "foh"),
            (parallel(fanout(vel_floor, [f2, obs_hi]), self.comp_sys), "foh"),
            (parallel(fz, obs_lo), "foh"),
        ]
        dsys = []
        for src, ((a_, b_, c_, d_), method) in enumerate(chans):
            ad_, bd_, cd_, dd_, _ = scipy.signal.cont2discrete((a_, b_, c_, d_), dt, method)
            route = np.zeros((1, 4))
            route[0, src] = 1.0
            dsys.append((ad_, bd_ @ route, cd_, dd_ @ route))
        ad = scipy.linalg.block_diag(*[q[0] for q in dsys])
        bd = np.vstack([q[1] for q in dsys])
        cd = scipy.linalg.block_diag(*[q[2] for q in dsys])
        dd = np.vstack([q[3] for q in dsys])
        # output order: 0 psi_u, 1 obs_u, 2 psi_1, 3 obs_1, 4 phi_1, 5 psi_2, 6 obs_2, 7 phi_2,
        # 8 z, 9 obs_d
        nx = ad.shape[0]
        self._bank = np.ascontiguousarray(np.vstack([np.hstack([cd, dd]), np.hstack([ad, bd])]))
        self._bank_ucol = np.ascontiguousarray(bd[:, 0])
        self._nx = nx
        self._ny = cd.shape[0]
        self._bank_in = np.zeros(nx + 4)

    def _reset_adaptation(self) -> None:
        """Adapted weights to their start, least-squares covariance, and the design log line."""
        d = self.design
        dt = self.dt
        wm, zm = self.wm, self.zm
        self._u_hist: deque = deque([0.0] * 64, maxlen=64)
        ms = d.mass_scale_kg
        self.theta = [1.0, d.initial_masses_kg[0] / ms, d.initial_masses_kg[1] / ms]
        self._theta0 = list(self.theta)
        self._sat = False
        self._k = 0
        p0 = d.ls_initial
        self._pls = [p0[0], 0.0, 0.0, 0.0, p0[1], 0.0, 0.0, 0.0, p0[2]]
        self._p_max = 2.0 * sum(p0)
        self._lam = math.exp(-d.adapt_every * dt / d.ls_forget_s) if d.ls_forget_s else 1.0
        log.info(
            "MRAC: inner-loop model w_m = %.1f rad/s (%.2f Hz), z_m = %.2f; K_x = %s; "
            "A_ref poles %s; force-inverse fit error %.1f %% over %s Hz",
            wm,
            wm / 2 / math.pi,
            zm,
            np.round(self.kx, 4),
            np.round(np.linalg.eigvals(self.a_ref), 1),
            100 * self.comp_fit_err,
            d.comp_fit_hz,
        )

    def prepare(self, d_mm: np.ndarray) -> None:
        """Precompute the preview feedforward for the whole reference (call after reset)."""
        d = self.design
        if d.preview_cut_hz is None:
            return
        n = d_mm.size
        f = np.fft.rfftfreq(2 * n, self.dt)
        t = nominal_inner_loop_response(
            self.inner_design, self.dt, d.design_delay_s, d.filter_hz, f
        )
        uff = preview_feedforward(np.asarray(d_mm, float), t, f, d.preview_cut_hz)
        self._uff = uff.tolist()
        self._nff = len(self._uff)

    def _adapt(self, p0: float, p1: float, p2: float, z: float) -> None:
        """One update of the weights from the filtered regressors (see the module doc)."""
        d = self.design
        th = self.theta
        eps = z - (th[0] * p0 + th[1] * p1 + th[2] * p2)
        m2 = 1.0 + (p0 * p0 + p1 * p1 + p2 * p2) / (d.psi_scale_mm * d.psi_scale_mm)
        if abs(eps) < d.dead_zone_mm * math.sqrt(m2):
            return
        m = math.sqrt(m2)
        q0, q1, q2, en = p0 / m, p1 / m, p2 / m, eps / m
        h = d.adapt_every * self.dt
        if d.law == "ls":
            # Gamma(t) = P(t): least squares with forgetting, V = theta~^T P^-1 theta~
            pm = self._pls
            g0 = pm[0] * q0 + pm[1] * q1 + pm[2] * q2
            g1 = pm[3] * q0 + pm[4] * q1 + pm[5] * q2
            g2 = pm[6] * q0 + pm[7] * q1 + pm[8] * q2
            lam = self._lam
            den = lam + q0 * g0 + q1 * g1 + q2 * g2
            k0, k1, k2 = g0 / den, g1 / den, g2 / den
            dth = (k0 * en, k1 * en, k2 * en)
            g = (g0, g1, g2)
            kk = (k0, k1, k2)
            tr = 0.0
            for i in range(3):
                for j in range(3):
                    pm[3 * i + j] = (pm[3 * i + j] - kk[i] * g[j]) / lam
                tr += pm[4 * i]
            if tr > self._p_max:  # covariance bound: stop forgetting
                sc = self._p_max / tr
                for i in range(9):
                    pm[i] *= sc
        else:
            # constant Gamma: normalised gradient (the paper's eq. 14 form)
            g = d.gamma
            dth = (h * g[0] * q0 * en, h * g[1] * q1 * en, h * g[2] * q2 * en)
        sg = d.sigma * h
        t0 = self._theta0
        lo, hi = d.gain_bounds
        hb = 0.5 * d.mass_bound_kg / d.mass_scale_kg
        c = (0.5 * (hi + lo), hb, hb)
        b = (0.5 * (hi - lo), hb, hb)
        for i in range(3):
            step = dth[i] - sg * (th[i] - t0[i])
            th[i] += proj(th[i], step, b[i], d.proj_eps, c[i])
            th[i] = min(max(th[i], c[i] - b[i]), c[i] + b[i])

    def step(self, t_s: float, ref: Reference, feedback: Feedback) -> Command:
        d = self.design
        dt = self.dt
        st = feedback.states["table"]
        dm, vm = st.x_mm, st.vx_mm_s
        f1 = feedback.states.get("floor1")
        f2 = feedback.states.get("floor2")
        a1 = f1.ax_mm_s2 if f1 is not None and f1.valid else 0.0
        a2 = f2.ax_mm_s2 if f2 is not None and f2.valid else 0.0
        r, rv, ra = ref.d_mm, ref.v_mm_s, ref.a_mm_s2
        # reference model, started on the record: x_ref' = A_ref (x_ref - x*) + x*'
        xr = self.xr
        if xr is None:
            xr = self.xr = [0.0, r, rv]
        e0 = self.x_i - xr[0]
        e1 = dm - xr[1]
        e2 = vm - xr[2]
        kx = self._kx
        if self._uff is not None:
            k = min(int(t_s / dt + 0.5), self._nff - 1)
            u_ff = self._uff[k]
        else:
            u_ff = r + self._c1 * rv + self._c2 * ra
        u_bl = u_ff - (kx[0] * e0 + kx[1] * e1 + kx[2] * e2)
        d_cmd = self.filt.step(u_bl)
        # adaptive part: filter bank outputs at this sample (regressors, identifier signals)
        delay = max(t_s - feedback.t_s, 0.0)
        hist = self._u_hist
        nd = min(int(round(delay / dt)), hist.maxlen - 1)
        bi = self._bank_in
        nx = self._nx
        ny = self._ny
        bi[nx] = hist[-nd] if nd > 0 else 0.0
        bi[nx + 1] = a1
        bi[nx + 2] = a2
        bi[nx + 3] = dm
        th = self.theta
        out = self._bank @ bi
        y = out[:ny].tolist()
        if self._obs:
            d_fb = y[9] + th[0] * y[1] + (th[1] * y[3] + th[2] * y[6]) * d.mass_scale_kg
        else:
            d_fb = dm
        ms = d.mass_scale_kg
        gain_hat = th[0]
        w1 = th[1] * ms * 1e-3 * self.v_per_n / gain_hat  # V per mm/s^2
        w2 = th[2] * ms * 1e-3 * self.v_per_n / gain_hat
        u_ad = (w1 * y[4] + w2 * y[7]) if d.force_compensation else 0.0
        g_in = 1.0 / gain_hat if d.gain_compensation else 1.0
        u_v, sat = self.inner.inner(d_cmd, d_fb, g_in, u_ad)
        hist.append(u_v)
        xn = out[ny:]
        if nd == 0:
            xn += self._bank_ucol * u_v
        bi[:nx] = xn
        # adaptation: epsilon = z - theta^T psi, normalised, with projection
        self._k += 1
        if d.adapt and not sat and self._k % d.adapt_every == 0:
            self._adapt(y[0], y[2] * ms, y[5] * ms, y[8])
        # integral state and reference model
        if not sat:
            self.x_i += (dm - r) * dt
        er0, er1, er2 = xr[0], xr[1] - r, xr[2] - rv
        ar = self._aref
        xr[0] += dt * (ar[0] * er0 + ar[1] * er1 + ar[2] * er2)
        xr[1] += dt * (ar[3] * er0 + ar[4] * er1 + ar[5] * er2 + rv)
        xr[2] += dt * (ar[6] * er0 + ar[7] * er1 + ar[8] * er2 + ra)
        self._sat = sat
        dg = self._diag
        dg["w_floor1"] = w1
        dg["w_floor2"] = w2
        dg["gain_hat"] = gain_hat
        dg["m1_hat_kg"] = th[1] * ms
        dg["m2_hat_kg"] = th[2] * ms
        dg["u_ad_V"] = u_ad
        return Command(d_cmd, u_v, sat)

    def diagnostics(self) -> dict[str, float]:
        return dict(self._diag)
