"""PID baseline acting directly on the servo valve.

``u_V = K_p e + K_i int(e) + K_d de/dt`` (derivative on a 1st-order filtered error, 100 Hz),
``e = r - d_t``, no notch and no feedforward: the controller a lab would tune by hand.

Tuning rule (stated, applied on the nominal eq. 15 with the 2 ms design feedback delay):
the largest proportional gain for which the loop keeps the same robustness as the loop-
shaping design, gain margin >= 6 dB and phase margin >= 40 deg, with a single gain crossover
(the lightly damped 32 Hz mode of eq. 15 stays below 0 dB), ``T_i = 1/(2 pi 1 Hz)`` and
``T_d = 0`` (any derivative action lifts the loop gain at the 32 Hz mode and costs more
gain margin than it gains phase). ``K_p = 0.13 V/mm`` is the result (gain margin 8.5 dB,
phase margin 61 deg, crossover 1.6 Hz; at 0.14 V/mm the 32 Hz mode crosses 0 dB);
:func:`pid_margins` reproduces the check (see the tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal

from controller.api import Command, Reference
from controller.plant import eq15_tf
from stvision.records import Feedback

__all__ = ["PID", "PIDGains", "pid_margins"]


@dataclass(frozen=True, slots=True)
class PIDGains:
    kp_V_mm: float = 0.13
    ki_V_mm_s: float = 0.13 * 2 * math.pi * 1.0
    kd_V_s_mm: float = 0.0
    deriv_filter_hz: float = 100.0
    u_max_V: float = 10.0


def pid_margins(gains: PIDGains | None = None, delay_s: float = 2e-3) -> dict[str, float]:
    """Gain margin (dB), phase margin (deg) and crossover (Hz) of the PID on eq. (15)."""
    g = gains or PIDGains()
    f = np.logspace(-2, np.log10(499), 8000)
    s = 2j * np.pi * f
    num, den = eq15_tf()
    _, gp = scipy.signal.freqs(num, den, worN=2 * np.pi * f)
    wf = 2 * math.pi * g.deriv_filter_hz
    k = g.kp_V_mm + g.ki_V_mm_s / s + g.kd_V_s_mm * s * wf / (s + wf)
    lo = k * gp * np.exp(-s * (delay_s + 0.5e-3))
    from controller.margins import loop_margins_from_response

    m = loop_margins_from_response(lo, f)
    gm, pm = m.gain_margin_db, m.phase_margin_deg
    ic = np.where(np.diff(np.sign(np.abs(lo) - 1)) != 0)[0]
    return {"gain_margin_db": gm, "phase_margin_deg": pm, "crossover_hz": float(f[ic[-1]])}


class PID:
    """Discrete PID (forward-Euler integral with anti-windup, filtered derivative)."""

    name = "pid"

    def __init__(self, gains: PIDGains | None = None) -> None:
        self.gains = gains or PIDGains()
        self.reset(1e-3)

    def reset(self, dt_s: float) -> None:
        self.dt = float(dt_s)
        self._i = 0.0
        self._ef = 0.0
        self._eprev = 0.0
        wf = 2 * math.pi * self.gains.deriv_filter_hz
        self._alpha = wf * dt_s / (1 + wf * dt_s)

    def step(self, t_s: float, ref: Reference, feedback: Feedback) -> Command:
        g = self.gains
        e = ref.d_mm - feedback.states["table"].x_mm
        de = (e - self._eprev) / self.dt
        self._eprev = e
        self._ef += self._alpha * (de - self._ef)
        u = g.kp_V_mm * e + self._i + g.kd_V_s_mm * self._ef
        sat = abs(u) > g.u_max_V
        if sat:
            u = math.copysign(g.u_max_V, u)
        if not sat or e * u < 0:
            self._i += g.ki_V_mm_s * e * self.dt
        return Command(ref.d_mm, u, sat)

    def diagnostics(self) -> dict[str, float]:
        return {}
