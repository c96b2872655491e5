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
   * specimen-force compensation at the valve, where the force is matched, as a
     *feedforward*: the frame is identified online (:mod:`controller.frame_id`: per-storey
     least squares of ``k_j, c_j`` from the storey shears ``sum_{i>=j} m_i_hat a_i``), the
     identified frame is driven by the known reference acceleration ``n_lead`` samples ahead
     (the design delay plus 1.5 periods), pulled slowly toward the measured relative floor
     motion (0.5 s, modes below 10 Hz only), and its base shear ``F_b_hat = sum_i m_i_hat
     a_i_pred`` goes through ``L~(s)``: ``u_ad = v_n L~ F_b_hat / gamma_hat`` (``v_n`` =
     volts that balance 1 N at DC; ``w_floor<i> = m_i_hat v_n / gamma_hat`` in V per mm/s^2
     compare with :meth:`controller.plant.ServoHydraulicTable.ideal_floor_weights`). ``L~``
     is a causal fit of ``L = P_n / (G_n v_n)`` (third-order numerator, 0.2-12 Hz, within
     ~5 %); it needs no lead and no noise penalty, its input being predicted. The
     compensation is used once two identifications 0.5 s apart agree on the first mode
     within 3 % (faded in over 0.5 s). A compensation fed back from the *measured* floor
     accelerations (the former design) closes a loop through the specimen's lightly damped
     modes and diverged on frames 1.5-2x stiffer than the built-in one or with 0.4 %
     damping; fed forward it cannot destabilise the loop (only the slow state correction is
     feedback);
   * gain compensation: the inner loop's output is scaled by ``1/gamma_hat``;
   * model-based displacement feedback for the inner loop (noise): ``d_fb = F_o d_meas +
     (1 - F_o)(gamma_hat G_n u - P_n F_b_hat)``, ``F_o`` a 5 Hz 2nd-order low-pass, with the
     predicted base shear. With an exact model ``d_fb = d + F_o noise``: the loop is
     unchanged, the 0.02 mm displacement noise no longer reaches the valve above 5 Hz.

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
without noise the weights converge to within a few per cent. The biased split limits the
predicted base shear of the higher modes (on a 3-storey frame at 5.7 Hz / 0.4 % damping,
two thirds of the remaining acceleration error is at its second mode); frames whose first
mode is above the inner loop's bandwidth (12-16 Hz) keep 6-14 % acceleration NRMSE (see the
controller benchmark).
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
from controller.compensation import SpecimenModel, fit_force_inverse
from controller.filters import butter50
from controller.frame_id import FrameIdentifier, FramePredictor
from controller.linsys import fanout, parallel, series, tf
from controller.loopshaping import LoopShaping, LoopShapingDesign
from controller.preview import (
    PreviewFeedforward,
    inner_loop_model,
    nominal_inner_loop_response,
    preview_feedforward,
)
from stvision.records import Feedback

__all__ = [
    "MRACDesign",
    "MRAC",
    "SpecimenModel",
    "floor_states",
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
    initial_masses_kg: tuple[float, ...] = ()  # start of the floor masses (missing: 0 kg)
    initial_gain: float = 1.0  # start of the valve-gain factor
    # --- use of the adapted weights
    gain_compensation: bool = True  # scale the inner loop by 1/gamma_hat
    force_compensation: bool = True  # add the specimen-force voltage w_hat^T phi
    comp_fit_hz: tuple[float, float] = (0.2, 12.0)  # band of the causal inverse fit
    comp_rolloff_hz: float = 30.0
    comp_order: int = 3  # numerator order of the force-inverse fit
    comp_noise_weight: float = 0.0  # noise penalty of the force-inverse fit (its input is
    # the predicted, noise-free base shear: 0, a pure fit)
    observer_hz: float | None = 5.0  # complementary-filter corner of the model-based feedback
    observer_floors: bool = True  # the model-based feedback includes the estimated base shear
    comp_lowpass_hz: float | None = None  # 2nd-order low-pass on the compensation (None: none)
    comp_lowpass_zeta: float = 0.7
    comp_fraction: float = 1.0  # share of the estimated base shear compensated
    frame_id: bool = True  # identify the frame online; compensate its predicted base shear
    frame_start_s: float = 1.0  # the identified frame is used from this time on
    frame_every_s: float = 0.5  # the predictor's model is refreshed this often
    frame_settle: float = 0.03  # ... and used once two refreshes agree on f1 within this
    frame_ramp_s: float = 0.5  # the compensation fades in over this time
    frame_forget_s: float = 30.0
    frame_sync_s: float | None = 0.5  # time constant pulling the predictor to the measured
    # relative floor motion (None: a pure feedforward)
    frame_sync_hz: float = 10.0  # ... through the identified modes below this only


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


def floor_states(feedback: Feedback) -> list[str]:
    """The floor targets of a feedback record, bottom to top: ``floor1``, ``floor2``, ...

    Only names ``floor<i>`` with consecutive ``i`` from 1 count (the controller learns the
    number of floors from what it measures).
    """
    names = []
    i = 1
    while f"floor{i}" in feedback.states:
        names.append(f"floor{i}")
        i += 1
    return names


class MRAC:
    """Adaptive controller: outer MRAC loop + 50 Hz Butterworth + loop-shaping inner loop.

    The number of floors (regressors) is taken from the first feedback record
    (:func:`floor_states`); the filter bank and the adaptation are sized then.
    """

    name = "mrac"

    def __init__(
        self,
        design: MRACDesign | None = None,
        inner: LoopShapingDesign | None = None,
        *,
        design_delay_s: float | None = None,
    ) -> None:
        d = design or MRACDesign()
        if design_delay_s is not None:
            d = _replace(d, design_delay_s=float(design_delay_s))
        self.design = d
        self.inner_design = inner or LoopShapingDesign()
        self._diag: dict[str, float] = {"gain_hat": 1.0, "u_ad_V": 0.0}
        self._model: SpecimenModel | None = None
        self._floors: list[str] | None = None
        self.theta: list[float] = [1.0]
        self._pred: FramePredictor | None = None
        self._fid: FrameIdentifier | None = None
        self._preset_frame: tuple[np.ndarray, np.ndarray] | None = None

    # --- design -------------------------------------------------------------------------

    def reset(self, dt_s: float) -> None:
        """Design for control period ``dt_s`` and clear every state (weights to their start)."""
        self._design_outer_loop(dt_s)
        if self._model is None:
            self._model = SpecimenModel()
        self._design_compensation(float(dt_s))
        self._floors = None  # sized at the first step
        self._u_hist: deque = deque([0.0] * 64, maxlen=64)
        self._a_ref: list[float] | None = None
        self._sat = False
        self._k = 0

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
        self._ff = (
            PreviewFeedforward(self.inner_design, d.design_delay_s, d.filter_hz, d.preview_cut_hz)
            if d.preview_cut_hz is not None
            else None
        )
        self.x_i = 0.0
        self.xr = None

    def _design_compensation(self, dt: float) -> None:
        """The identifier filters, the force-inverse fit and the per-input filter blocks."""
        d = self.design
        mdl = self._model
        self.v_per_n = mdl.v_per_n
        wh = 2 * math.pi * d.id_highpass_hz
        wl = 2 * math.pi * d.id_lowpass_hz
        lp = tf([wl**2], [1.0, math.sqrt(2) * wl, wl**2])
        f2 = series(tf([1.0], [1.0, wh]), lp)  # F(s) = s F2(s) applied to velocities
        fz = series(tf([1.0, 0.0], [1.0, wh]), lp)  # F(s) on the measured displacement
        # the compensated force is predicted ahead by the feedback delay (the reference is
        # known), so the force inverse needs no lead and sees no sensor noise
        self.n_lead = int(round((d.design_delay_s + 1.5 * dt) / dt))
        self.comp_sys, self.comp_fit_err = fit_force_inverse(
            mdl, 0.0, d.comp_fit_hz, d.comp_rolloff_hz, d.comp_noise_weight, order=d.comp_order
        )
        if d.comp_lowpass_hz is not None:
            wc = 2 * math.pi * d.comp_lowpass_hz
            zc = d.comp_lowpass_zeta
            self.comp_sys = series(self.comp_sys, tf([wc**2], [1.0, 2 * zc * wc, wc**2]))
        # one single-input multi-output block per input (obs_*: the model-based displacement
        # feedback, see the module doc):
        #   u(t - delay) -> [psi_u, obs_u];  a_i -> psi_i;  d -> [z, obs_d];
        #   F_b predicted now -> obs_f;  F_b predicted ahead -> comp
        # The valve voltage is piecewise constant (zero-order hold, exact); the measured
        # signals are samples of continuous ones (first-order hold).
        self._obs = d.observer_hz is not None
        wo = 2 * math.pi * (d.observer_hz or 1.0)
        obs_lo = tf([wo**2], [1.0, math.sqrt(2) * wo, wo**2])  # F_o
        obs_hi = tf([1.0, math.sqrt(2) * wo], [1.0, math.sqrt(2) * wo, wo**2])  # (1 - F_o)/s
        af, bf, cf, df = mdl.vel_f_min
        vel_floor = (af, -1e-3 * bf, cf, df)  # per kg: F_ext = -F_b = -m a 1e-3 (a in mm/s^2)
        self._blocks = {
            "u": (fanout(mdl.vel_u, [f2, obs_hi]), "zoh"),
            "floor": (series(vel_floor, f2), "foh"),
            "d": (parallel(fz, obs_lo), "foh"),
            "fb_now": (series(vel_floor, obs_hi), "foh"),
            "fb_ahead": (self.comp_sys, "foh"),
        }

    def _size_for(self, n: int) -> None:
        """Build the discrete filter bank and the adaptation for ``n`` floors."""
        d = self.design
        dt = self.dt
        b = self._blocks
        chans = [b["u"]] + [b["floor"]] * n + [b["d"], b["fb_now"], b["fb_ahead"]]
        n_in = len(chans)
        dsys = []
        for src, ((a_, b_, c_, d_), method) in enumerate(chans):
            ad_, bd_, cd_, dd_, _ = scipy.signal.cont2discrete((a_, b_, c_, d_), dt, method)
            route = np.zeros((1, n_in))
            route[0, src] = 1.0
            dsys.append((ad_, bd_ @ route, cd_, dd_ @ route))
        ad = scipy.linalg.block_diag(*[q[0] for q in dsys])
        bd = np.vstack([q[1] for q in dsys])
        cd = scipy.linalg.block_diag(*[q[2] for q in dsys])
        dd = np.vstack([q[3] for q in dsys])
        # outputs: 0 psi_u, 1 obs_u, 2 .. 1 + n psi_i, then z, obs_d, obs_f, comp
        nx = ad.shape[0]
        self._bank = np.ascontiguousarray(np.vstack([np.hstack([cd, dd]), np.hstack([ad, bd])]))
        self._bank_ucol = np.ascontiguousarray(bd[:, 0])
        self._nx = nx
        self._ny = cd.shape[0]
        self._bank_in = np.zeros(nx + n_in)
        self._n = n
        ms = d.mass_scale_kg
        m0 = list(d.initial_masses_kg)[:n] + [0.0] * max(0, n - len(d.initial_masses_kg))
        self.theta = [d.initial_gain] + [m / ms for m in m0]
        self._theta0 = list(self.theta)
        p0 = d.ls_initial
        npar = n + 1
        self._pls = [
            [(p0[0] if i == 0 else p0[1]) if i == j else 0.0 for j in range(npar)]
            for i in range(npar)
        ]
        self._p_max = 2.0 * (p0[0] + n * p0[1])
        self._lam = math.exp(-d.adapt_every * dt / d.ls_forget_s) if d.ls_forget_s else 1.0
        self._fid = (
            FrameIdentifier(n, dt, d.frame_forget_s, every=d.adapt_every)
            if n and d.adapt and d.frame_id
            else None
        )
        self._pred = FramePredictor(n, dt, d.frame_sync_hz) if n else None
        if self._pred is not None and self._preset_frame is not None:
            self._pred.set_model(*self._preset_frame)
        self._fb_hist: deque = deque([0.0] * (self.n_lead + 1), maxlen=self.n_lead + 1)
        self._sig = np.zeros(3 * n + 2)
        # predicted relative states, back to the feedback's time (lead + the design delay)
        back = self.n_lead + int(round(d.design_delay_s / dt)) + 1
        self._x_hist: deque = deque([np.zeros(2 * n)] * back, maxlen=back)
        self._f1_hat = math.nan
        self._t_on = 0.0
        self._diag = {"gain_hat": 1.0, "u_ad_V": 0.0, "f1_hat_hz": math.nan, "fb_hat_N": 0.0}
        for i in range(n):
            self._diag[f"w_floor{i + 1}"] = 0.0
            self._diag[f"m{i + 1}_hat_kg"] = 0.0
        log.info(
            "MRAC: %d floor(s); inner-loop model w_m = %.1f rad/s (%.2f Hz), z_m = %.2f; "
            "K_x = %s; A_ref poles %s; design delay %.1f ms; force-inverse fit error %.1f %% "
            "over %s Hz",
            n,
            self.wm,
            self.wm / 2 / math.pi,
            self.zm,
            np.round(self.kx, 4),
            np.round(np.linalg.eigvals(self.a_ref), 1),
            1e3 * d.design_delay_s,
            100 * self.comp_fit_err,
            d.comp_fit_hz,
        )

    def prepare(self, d_mm: np.ndarray) -> None:
        """Precompute the preview feedforward for the whole reference (call after reset)."""
        if self._ff is not None:
            self._ff.prepare(d_mm, self.dt)
        d_mm = np.asarray(d_mm, float)
        a = np.zeros(d_mm.size)
        if d_mm.size > 2:
            a[1:-1] = (d_mm[2:] - 2 * d_mm[1:-1] + d_mm[:-2]) / (self.dt * self.dt)
        self._a_ref = a.tolist()

    # --- adaptation ---------------------------------------------------------------------

    def _adapt(self, psi: list[float], z: float) -> None:
        """One update of the weights from the filtered regressors (see the module doc)."""
        d = self.design
        th = self.theta
        npar = len(th)
        eps = z - sum(th[i] * psi[i] for i in range(npar))
        m2 = 1.0 + sum(p * p for p in psi) / (d.psi_scale_mm * d.psi_scale_mm)
        if abs(eps) < d.dead_zone_mm * math.sqrt(m2):
            return
        m = math.sqrt(m2)
        q = [p / m for p in psi]
        en = eps / m
        h = d.adapt_every * self.dt
        if d.law == "ls":
            # Gamma(t) = P(t): least squares with forgetting, V = theta~^T P^-1 theta~
            pm = self._pls
            g = [sum(row[j] * q[j] for j in range(npar)) for row in pm]
            lam = self._lam
            den = lam + sum(q[i] * g[i] for i in range(npar))
            kk = [gi / den for gi in g]
            dth = [ki * en for ki in kk]
            tr = 0.0
            for i in range(npar):
                row = pm[i]
                ki = kk[i]
                for j in range(npar):
                    row[j] = (row[j] - ki * g[j]) / lam
                tr += row[i]
            if tr > self._p_max:  # covariance bound: stop forgetting
                sc = self._p_max / tr
                for row in pm:
                    for j in range(npar):
                        row[j] *= sc
        else:
            # constant Gamma: normalised gradient (the paper's eq. 14 form)
            gm = d.gamma
            dth = [
                h * (gm[0] if i == 0 else gm[min(i, len(gm) - 1)]) * q[i] * en for i in range(npar)
            ]
        sg = d.sigma * h
        t0 = self._theta0
        lo, hi = d.gain_bounds
        hb = 0.5 * d.mass_bound_kg / d.mass_scale_kg
        for i in range(npar):
            c, b = (0.5 * (hi + lo), 0.5 * (hi - lo)) if i == 0 else (hb, hb)
            step = dth[i] - sg * (th[i] - t0[i])
            th[i] += proj(th[i], step, b, d.proj_eps, c)
            th[i] = min(max(th[i], c - b), c + b)

    # --- one control period -------------------------------------------------------------

    def step(self, t_s: float, ref: Reference, feedback: Feedback) -> Command:
        d = self.design
        dt = self.dt
        if self._floors is None:
            self._floors = floor_states(feedback)
            self._size_for(len(self._floors))
        n = self._n
        st = feedback.states["table"]
        dm, vm = st.x_mm, st.vx_mm_s
        r, rv, ra = ref.d_mm, ref.v_mm_s, ref.a_mm_s2
        # reference model, started on the record: x_ref' = A_ref (x_ref - x*) + x*'
        xr = self.xr
        if xr is None:
            xr = self.xr = [0.0, r, rv]
        e0 = self.x_i - xr[0]
        e1 = dm - xr[1]
        e2 = vm - xr[2]
        kx = self._kx
        if self._ff is not None and self._ff.ready:
            u_ff = self._ff.at(int(t_s / dt + 0.5))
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
        states = feedback.states
        for i, name in enumerate(self._floors):
            fs = states.get(name)
            bi[nx + 1 + i] = fs.ax_mm_s2 if fs is not None and fs.valid else 0.0
        bi[nx + 1 + n] = dm
        th = self.theta
        ms = d.mass_scale_kg
        gain_hat = th[0]
        fb_ahead = self._frame_step(t_s, feedback, ref.a_mm_s2) if n else 0.0
        hist_f = self._fb_hist
        hist_f.append(fb_ahead)
        bi[nx + 2 + n] = hist_f[0]  # the prediction made n_lead samples ago: now
        bi[nx + 3 + n] = fb_ahead
        out = self._bank @ bi
        y = out[:ny].tolist()
        wk = ms * 1e-3 * self.v_per_n / gain_hat  # V per mm/s^2 per unit of theta_i
        u_ad = y[ny - 1] * 1e-3 * self.v_per_n / gain_hat
        u_ad = u_ad * d.comp_fraction if d.force_compensation else 0.0
        if self._obs:
            d_fb = y[ny - 3] + th[0] * y[1] + (y[ny - 2] if d.observer_floors else 0.0)
        else:
            d_fb = dm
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
            psi = [y[0]] + [y[2 + i] * ms for i in range(n)]
            self._adapt(psi, y[ny - 4])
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
        dg["gain_hat"] = gain_hat
        dg["u_ad_V"] = u_ad
        dg["f1_hat_hz"] = self._f1_hat
        dg["fb_hat_N"] = 1e-3 * hist_f[0]
        for i in range(n):
            dg[f"w_floor{i + 1}"] = th[i + 1] * wk
            dg[f"m{i + 1}_hat_kg"] = th[i + 1] * ms
        return Command(d_cmd, u_v, sat)

    def _frame_step(self, t_s: float, feedback: Feedback, a_now: float) -> float:
        """Identify the frame from this sample, refresh the predictor, and return the base
        shear ``sum_i m_i_hat a_i`` the identified frame predicts ``n_lead`` samples ahead
        (kg mm/s^2; 0 until the frame is identified)."""
        d = self.design
        n = self._n
        sig, ok = self._measured(feedback)
        fid = self._fid
        pred = self._pred
        if fid is not None:
            regress = self._k % d.adapt_every == 0
            every = max(1, int(round(d.frame_every_s / self.dt)))
            refresh = t_s >= d.frame_start_s and self._k % every == 0
            masses = np.asarray(self.theta[1:]) * d.mass_scale_kg if regress or refresh else None
            if ok:
                fid.update(sig, masses, regress=regress)
            if refresh:
                modes = fid.modes(masses)
                f1 = float(modes[0][0]) if modes is not None else math.nan
                # used once two refreshes in a row agree within frame_settle (converged)
                settled = abs(f1 - self._f1_hat) <= d.frame_settle * f1
                if pred.ready or settled:
                    if not pred.ready and ok:  # start on the measured relative state
                        pred.x = self._relative(sig)
                        self._t_on = t_s
                    if modes is not None:
                        pred.set_model(*fid.matrices(masses))
                self._f1_hat = f1
        if not pred.ready:
            return 0.0
        if d.frame_sync_s and ok and self._k % d.adapt_every == 0:
            # the prediction made for the measurement's time, against the measurement
            # (every adapt_every samples, the gain scaled to match)
            gain = d.adapt_every * self.dt / d.frame_sync_s
            pred.correct(self._relative(sig) - self._x_hist[0], gain)
        a_ref = self._a_ref
        k = int(t_s / self.dt + 0.5) + self.n_lead
        a = a_ref[min(k, len(a_ref) - 1)] if a_ref else a_now
        acc = pred.step(a)
        self._x_hist.append(pred.x)  # a new array each step (step and correct copy)
        ms = d.mass_scale_kg
        fb = float(sum(self.theta[i + 1] * ms * acc[i] for i in range(n)))
        x = (t_s - self._t_on) / d.frame_ramp_s if d.frame_ramp_s > 0 else 1.0
        if x < 1.0:  # faded in (smoothstep): no step into the force inverse
            fb *= max(x, 0.0) ** 2 * (3.0 - 2.0 * max(x, 0.0))
        return fb

    def _measured(self, feedback: Feedback) -> tuple[np.ndarray, bool]:
        """``[d_0 .. d_n, v_0 .. v_n, a_1 .. a_n]`` from the feedback (the table from its
        vision state when there is one: the same timing as the floors), and whether every
        floor was valid."""
        n = self._n
        st = feedback.states
        tab = st.get("table_vision") or st["table"]
        sig = self._sig
        sig[0], sig[n + 1] = tab.x_mm, tab.vx_mm_s
        for i, name in enumerate(self._floors):
            fs = st.get(name)
            if fs is None or not fs.valid:
                return sig, False
            sig[1 + i], sig[n + 2 + i], sig[2 * n + 2 + i] = fs.x_mm, fs.vx_mm_s, fs.ax_mm_s2
        return sig, True

    def _relative(self, sig: np.ndarray) -> np.ndarray:
        """Floor displacements and velocities relative to the table, ``[x, x']``."""
        n = self._n
        return np.concatenate([sig[1 : n + 1] - sig[0], sig[n + 2 : 2 * n + 2] - sig[n + 1]])

    def diagnostics(self) -> dict[str, float]:
        return dict(self._diag)

    def frozen(self) -> MRAC:
        """A copy of this controller's design with adaptation off, started on the current
        weights (valve gain and floor masses): the linear loop of this instant."""
        ms = self.design.mass_scale_kg
        d = _replace(
            self.design,
            adapt=False,
            initial_gain=self.theta[0],
            initial_masses_kg=tuple(t * ms for t in self.theta[1:]),
        )
        out = MRAC(d, self.inner_design)
        out.name = self.name
        if self._pred is not None and self._pred.ready:  # keep the identified frame
            out._preset_frame = self._pred.model
        return out


def _replace(design: MRACDesign, **changes: object) -> MRACDesign:
    import dataclasses

    return dataclasses.replace(design, **changes)
