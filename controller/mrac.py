"""Model-reference adaptive control of the table, the paper's section 2.2 made correct.

Formulation (Lavretsky & Wise, *Robust and Adaptive Control*, 2013, ch. 9-11)
----------------------------------------------------------------------------
The MRAC is an *outer* loop: its control ``u`` [mm] is a displacement command which passes
the paper's 50 Hz 2nd-order Butterworth filter (section 2.3) and goes to the inner
loop-shaping controller (:mod:`controller.loopshaping`), which drives the servo valve.

Plant seen by the MRAC (``x_p = [d_t, v_t]``, the paper's ``X_p`` of eq. 2)::

    d_t'' = w_m^2 Lambda (u + Theta^T phi_s) - w_m^2 d_t - 2 z_m w_m d_t'

``w_m, z_m`` come from a least-squares fit of ``1/T(s) ~ 1 + a_1 s + a_2 s^2`` (0-8 Hz) to
the nominal inner closed loop ``T`` (Butterworth x loop-shaping on eq. 15, with the design
feedback delay), so the "plant" of eq. (2) is the inner loop, not the bare actuator.
``Lambda`` (unknown, > 0) is the paper's ``wedge`` (``1/m_t`` of eq. 3): a control-
effectiveness uncertainty (valve gain, oil column). ``Theta^T phi_s`` is the paper's
``W_p^T sigma_p`` (eq. 3): the specimen's inertial forces ``m_1 d_1'' + m_2 d_2''`` (eq. 1)
with unknown weights, ``phi_s = [d_1'', d_2'']`` from the feedback (vision).

Integral augmentation (replaces the paper's ``X_c`` of eq. 4, whose ``E_r = I`` makes the
augmented ``A`` of eq. 3 impossible to stabilise): ``x_I' = d_t - r``, state
``x = [x_I, d_t, v_t]`` (the paper's ``X`` of eq. 3), ``A``, ``B = [0, 0, w_m^2]^T``.

Baseline and reference model: ``K_x`` by LQR on ``(A, B)``; ``A_ref = A - B K_x`` is
Hurwitz (the paper's ``A_r = A - B K``, eq. 6). Reference feedforward
``u_ff = r + (2 z_m / w_m) r' + r'' / w_m^2`` makes ``x* = [0, r, r']`` an exact trajectory of
the nominal model, so the reference model ``x_ref' = A_ref (x_ref - x*) + x*'``, started at
``x*(0)``, follows the record with zero lag (the paper's eq. 8 with ``c(t)`` of eq. 5 carrying
``r`` and ``r'``). Baseline ``u_bl = u_ff - K_x (x - x_ref)``.

Adaptive law (the paper's eqs. 9-14 with the ``W``, ``phi`` of eq. 7)::

    u     = u_bl - W^T phi,      phi = [d_1''/a_s, d_2''/a_s, u_bl/d_s]    (normalised)
    W'    = Gamma Proj(W, phi e^T P B),     e = x - x_ref
    A_ref^T P + P A_ref = -Q                                  (eq. 13 with Q in place of I)

The third regressor, the baseline command itself, is the paper's ``-K X`` entry of
``phi`` (eq. 7): its weight absorbs ``Lambda^{-1} - 1``. ``Proj`` is the smooth convex
projection operator (L&W eq. 11.25) on a per-weight bound, which keeps ``W`` bounded under
noise and delay (the paper's eq. 14 is a pure integrator, which drifts). A dead zone on
``|e^T P B|`` stops adaptation on sensor noise alone.

Anti-windup: while the valve is saturated the integrator ``x_I`` and the adaptation are
frozen. The adapted weights are exposed by :meth:`MRAC.diagnostics` (``w_floor1``,
``w_floor2`` in mm of command per mm/s^2 of floor acceleration, ``w_u``), so one can watch
them converge toward values proportional to the specimen's masses.

Departures from the paper: integral state instead of ``E_r = I``; an outer displacement
loop on the inner loop's dynamics instead of force on a double integrator (the table is
driven through a servo valve, eq. 15); reference feedforward; projection, dead zone and
anti-windup; general ``Q`` in the Lyapunov equation.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from controller.api import Command, Reference
from controller.filters import butter50, tustin_biquad
from controller.loopshaping import LoopShaping, LoopShapingDesign, _freq_response
from controller.plant import eq15_tf
from stvision.records import Feedback

__all__ = ["MRACDesign", "MRAC", "proj", "inner_loop_model"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class MRACDesign:
    """Tuning of the outer MRAC loop."""

    q_int: float = 1.0  # LQR weight on the integral of the displacement error
    q_d: float = 0.01  # on displacement error
    q_v: float = 1e-6  # on velocity error
    r_u: float = 1.0  # on the command
    q_lyap: tuple[float, float, float] = (1.0, 1.0, 1e-4)
    # adaptation rates (normalised). Default 0: with this regressor the floor-weight
    # adaptation was found to diverge on RSN1006 (see docs/controller.md); opt in explicitly.
    gamma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    w_bound: tuple[float, float, float] = (0.03, 0.03, 0.3)  # projection bounds
    proj_eps: float = 0.1
    dead_zone: float = 0.0  # on |e^T P B|
    a_scale_mm_s2: float = 1000.0
    d_scale_mm: float = 10.0
    design_delay_s: float = 2e-3  # feedback delay assumed by the design
    fit_band_hz: float = 8.0
    filter_hz: float = 50.0
    preview_cut_hz: float = 30.0  # roll-off of the preview inverse (None: no preview)


def proj(theta: float, y: float, bound: float, eps: float = 0.1) -> float:
    """Scalar smooth projection operator ``Proj(theta, y)`` (L&W, eq. 11.25).

    With ``f(theta) = ((1 + eps) theta^2 - bound^2) / (eps bound^2)``, returns ``y`` inside
    the set ``f <= 0``; in the boundary layer ``0 < f <= 1`` the outward component is scaled
    by ``1 - f``; ``|theta|`` never exceeds ``bound`` under ``theta' = Proj(theta, y)``.
    """
    f = ((1 + eps) * theta * theta - bound * bound) / (eps * bound * bound)
    if f > 0 and y * theta > 0:
        return y * (1 - min(f, 1.0))
    return y


def inner_loop_model(
    inner: LoopShapingDesign, dt_s: float, delay_s: float, band_hz: float, filter_hz: float
) -> tuple[float, float]:
    """Fit ``1/T(s) = 1 + a1 s + a2 s^2`` to the nominal inner loop; returns ``(w_m, z_m)``."""
    f = np.linspace(0.1, band_hz, 200)
    num, den = eq15_tf()
    _, g = scipy.signal.freqs(num, den, worN=2 * np.pi * f)
    lo = _freq_response(inner, f, dt_s) * g * np.exp(-2j * np.pi * f * (delay_s + dt_s / 2))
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

    tab = TransferFunctionTable(dt_s)
    sysd = tab._sys
    f_hz = np.maximum(np.asarray(f_hz, float), 1e-4)  # the integrator: T(DC) = 1
    z = np.exp(2j * np.pi * f_hz * dt_s)
    lam, vec = np.linalg.eig(sysd.ad)
    cv = sysd.cy[0] @ vec
    vb = np.linalg.solve(vec, sysd.bd)
    p = ((cv * vb)[None, :] / (z[:, None] - lam[None, :])).sum(axis=1)
    k = _freq_response(inner, f_hz, dt_s)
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


class MRAC:
    """Adaptive outer loop + 50 Hz Butterworth + loop-shaping inner loop (see module doc)."""

    name = "mrac"

    def __init__(
        self, design: MRACDesign | None = None, inner: LoopShapingDesign | None = None
    ) -> None:
        self.design = design or MRACDesign()
        self.inner_design = inner or LoopShapingDesign()
        self.W = np.zeros(3)
        self._diag = {"w_floor1": 0.0, "w_floor2": 0.0, "w_u": 0.0, "u_ad_mm": 0.0}

    def reset(self, dt_s: float) -> None:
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
        self.pb = (self.P @ b).ravel()
        self.b = b.ravel()
        self.W = np.zeros(3)
        self.x_i = 0.0
        self.xr = None
        self._c1 = 2 * zm / wm
        self._c2 = 1 / wm**2
        self._sat = False
        self._uff = None
        wi = 2 * math.pi * self.inner_design.integral_hz
        kp = self.inner.kp_V_mm
        self._hp1 = tustin_biquad([1.0 / kp, 0.0], [1.0, wi], dt_s)
        self._hp2 = tustin_biquad([1.0 / kp, 0.0], [1.0, wi], dt_s)
        log.info(
            "MRAC: inner-loop model w_m = %.1f rad/s (%.2f Hz), z_m = %.2f; K_x = %s; "
            "A_ref poles %s",
            wm,
            wm / 2 / math.pi,
            zm,
            np.round(self.kx, 4),
            np.round(np.linalg.eigvals(self.a_ref), 1),
        )

    def prepare(self, d_mm: np.ndarray) -> None:
        """Precompute the preview feedforward for the whole reference (call after reset)."""
        d = self.design
        n = d_mm.size
        f = np.fft.rfftfreq(2 * n, self.dt)
        t = nominal_inner_loop_response(
            self.inner_design, self.dt, d.design_delay_s, d.filter_hz, f
        )
        self._uff = preview_feedforward(np.asarray(d_mm, float), t, f, d.preview_cut_hz)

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
        xs = (0.0, r, rv)
        if self.xr is None:
            self.xr = np.array(xs)
        er = self.xr - xs
        dxr = self.a_ref @ er
        # tracking error of the augmented state
        e0 = self.x_i - self.xr[0]
        e1 = dm - self.xr[1]
        e2 = vm - self.xr[2]
        kx = self.kx
        if self._uff is not None:
            k = min(int(round(t_s / dt)), self._uff.size - 1)
            u_ff = self._uff[k]
        else:
            u_ff = r + self._c1 * rv + self._c2 * ra
        u_bl = u_ff - (kx[0] * e0 + kx[1] * e1 + kx[2] * e2)
        # floor accelerations through 1/K(s) of the inner loop at low frequency (the
        # specimen's force enters at the valve, see plant.ideal_floor_weights)
        phi0 = self._hp1.step(a1) / d.a_scale_mm_s2
        phi1 = self._hp2.step(a2) / d.a_scale_mm_s2
        phi2 = u_bl / d.d_scale_mm
        W = self.W
        u_ad = -(W[0] * phi0 + W[1] * phi1 + W[2] * phi2) * d.d_scale_mm
        u = u_bl + u_ad
        d_cmd = self.filt.step(u)
        u_v, sat = self.inner.inner(d_cmd, dm)
        # updates (frozen while saturated: anti-windup)
        if not sat:
            self.x_i += (dm - r) * dt
            pb = self.pb
            s = e0 * pb[0] + e1 * pb[1] + e2 * pb[2]
            if abs(s) > d.dead_zone:
                g, bd, eps = d.gamma, d.w_bound, d.proj_eps
                W[0] += dt * g[0] * proj(W[0], phi0 * s, bd[0], eps)
                W[1] += dt * g[1] * proj(W[1], phi1 * s, bd[1], eps)
                W[2] += dt * g[2] * proj(W[2], phi2 * s, bd[2], eps)
        self.xr = self.xr + dt * (dxr + np.array((0.0, rv, ra)))
        self._sat = sat
        dg = self._diag
        dg["w_floor1"] = W[0] * d.d_scale_mm / d.a_scale_mm_s2
        dg["w_floor2"] = W[1] * d.d_scale_mm / d.a_scale_mm_s2
        dg["w_u"] = W[2]
        dg["u_ad_mm"] = u_ad
        return Command(d_cmd, u_v, sat)

    def diagnostics(self) -> dict[str, float]:
        return dict(self._diag)
