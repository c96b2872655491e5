"""Inner-loop loop-shaping displacement controller designed on eq. (15).

``u_V = K(s) (d_cmd - d_t)`` with ::

    K(s) = k_p (1 + w_i/s) * N(s) * 1/(1 + s/w_z)

* ``k_p = w_c / 66``: eq. (15) behaves as ``66/s`` mm/V below ~3 Hz, so ``k_p`` sets the
  crossover ``w_c`` (design value 5 Hz);
* ``w_i`` (1 Hz) adds integral action (zero steady-state error under a constant load);
* ``N(s) = (s^2 + 2 z_n w_n s + w_n^2)/(s^2 + 2 z_d w_n s + w_n^2)`` is a notch on the
  32.3 Hz, zeta = 0.061 pair of eq. (15) (numerator damping = the plant's, denominator 0.3);
* ``1/(1 + s/w_z)`` cancels eq. (15)'s real zero at 8.06 Hz, which otherwise lifts the loop
  gain by 4x at 20 Hz and erodes the gain margin.

Each factor is discretised by the bilinear transform (pre-warped at its own corner). Margins
are computed on the discrete controller with the continuous eq. (15), including the
zero-order hold (half a sample) and the feedback delay. Anti-windup: the integrator is frozen
while the valve command is saturated in the direction that would grow it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.signal

from controller.api import Command, Reference
from controller.filters import Biquad, tustin_biquad
from controller.plant import eq15_tf
from stvision.records import Feedback

__all__ = ["LoopShapingDesign", "LoopShaping", "freq_response", "loop_margins"]

log = logging.getLogger(__name__)

_EQ15_ZERO_RAD_S = 50.662  # the real LHP zero of eq. (15), 8.06 Hz
_MODE_HZ, _MODE_ZETA = 32.26, 0.0611  # the lightly damped pair of eq. (15)


@dataclass(frozen=True, slots=True)
class LoopShapingDesign:
    """Parameters of the inner loop (see module docstring)."""

    crossover_hz: float = 5.0
    integral_hz: float = 1.0
    notch_hz: float = _MODE_HZ
    notch_zeta_num: float = _MODE_ZETA
    notch_zeta_den: float = 0.3
    cancel_zero: bool = True
    u_max_V: float = 10.0

    @property
    def kp_V_mm(self) -> float:
        """Proportional gain in V/mm."""
        num, den = eq15_tf()
        return 2 * math.pi * self.crossover_hz / (num[-2] / den[-3])


def freq_response(design: LoopShapingDesign, f_hz: np.ndarray, dt_s: float) -> np.ndarray:
    """Frequency response (V/mm, complex) of the discrete controller ``design`` at ``f_hz``."""
    ctrl = LoopShaping(design)
    ctrl.reset(dt_s)
    h = ctrl.kp_V_mm * np.ones(f_hz.shape, complex)
    for sec in ctrl._sections:
        h = h * sec.freqz(f_hz, dt_s)
    # PI part (forward-Euler integrator of the implementation)
    z = np.exp(2j * np.pi * f_hz * dt_s)
    h = h * (1 + ctrl._wi * dt_s / (z - 1))
    return h


def loop_margins(
    design: LoopShapingDesign | None = None, dt_s: float = 1e-3, delay_s: float = 1e-3
) -> dict[str, float]:
    """Gain and phase margins and closed-loop bandwidth of the inner loop on eq. (15).

    Parameters
    ----------
    design : LoopShapingDesign
        Controller parameters (default design if None).
    dt_s : float
        Control period; the zero-order hold adds ``dt_s/2`` of delay.
    delay_s : float
        Feedback (sensor) delay included in the loop.

    Returns
    -------
    dict
        ``gain_margin_db``, ``phase_margin_deg``, ``crossover_hz``, ``bandwidth_hz`` (-3 dB of
        the closed loop), ``peak_sensitivity_db`` and ``peak_T_db``.
    """
    design = design or LoopShapingDesign()
    f = np.logspace(-2, np.log10(0.499 / dt_s), 6000)
    num, den = eq15_tf()
    _, g = scipy.signal.freqs(num, den, worN=2 * np.pi * f)
    lo = freq_response(design, f, dt_s) * g * np.exp(-2j * np.pi * f * (delay_s + dt_s / 2))
    mag = np.abs(lo)
    ph = np.unwrap(np.angle(lo))
    ic = np.where(np.diff(np.sign(mag - 1.0)) != 0)[0]
    pm = min(float(np.degrees(ph[i]) % 360.0 - 180.0) for i in ic) if ic.size else math.inf
    fc = float(f[ic[-1]]) if ic.size else math.nan
    # phase crossings of -180 deg (mod 360)
    wrapped = (ph + math.pi) % (2 * math.pi) - math.pi
    ig = np.where((np.diff(np.sign(wrapped)) != 0) & (np.abs(np.diff(wrapped)) < math.pi))[0]
    gm = min(float(-20 * np.log10(mag[i])) for i in ig) if ig.size else math.inf
    t = lo / (1 + lo)
    below = np.where(np.abs(t) < 10 ** (-3 / 20))[0]
    bw = float(f[below[0]]) if below.size else math.nan
    return {
        "gain_margin_db": gm,
        "phase_margin_deg": pm,
        "crossover_hz": fc,
        "bandwidth_hz": bw,
        "peak_sensitivity_db": float(20 * np.log10(np.max(np.abs(1 / (1 + lo))))),
        "peak_T_db": float(20 * np.log10(np.max(np.abs(t)))),
    }


class LoopShaping:
    """The inner loop alone: the displacement command is the reference itself.

    Also used as the inner loop of :class:`controller.mrac.MRAC` through :meth:`inner`.
    """

    name = "loopshaping"

    def __init__(self, design: LoopShapingDesign | None = None) -> None:
        self.design = design or LoopShapingDesign()
        self.kp_V_mm = self.design.kp_V_mm
        self._wi = 2 * math.pi * self.design.integral_hz
        self._sections: list[Biquad] = []
        self._i = 0.0
        self._dt = 1e-3
        self._last_sat = False

    def reset(self, dt_s: float) -> None:
        d = self.design
        self._dt = float(dt_s)
        wn = 2 * math.pi * d.notch_hz
        secs = [
            tustin_biquad(
                [1.0, 2 * d.notch_zeta_num * wn, wn**2],
                [1.0, 2 * d.notch_zeta_den * wn, wn**2],
                dt_s,
                d.notch_hz,
            )
        ]
        if d.cancel_zero:
            secs.append(
                tustin_biquad([1.0], [1 / _EQ15_ZERO_RAD_S, 1.0], dt_s, _EQ15_ZERO_RAD_S / 6.2832)
            )
        self._sections = secs
        self._i = 0.0
        self._last_sat = False

    def inner(
        self, d_cmd_mm: float, d_meas_mm: float, gain: float = 1.0, extra_V: float = 0.0
    ) -> tuple[float, bool]:
        """One step of the inner loop: valve voltage and saturation flag.

        ``u = gain * K(z) (d_cmd - d_meas) + extra_V``, limited to ``u_max_V``; ``gain`` and
        ``extra_V`` let an outer adaptive loop rescale the loop (estimated valve gain) and add
        a valve-level compensation (the MRAC's specimen-force term).
        """
        e = d_cmd_mm - d_meas_mm
        for s in self._sections:
            e = s.step(e)
        pe = self.kp_V_mm * e
        u = gain * (pe + self._i) + extra_V
        umax = self.design.u_max_V
        sat = abs(u) > umax
        if sat:
            u = math.copysign(umax, u)
        if not sat or (pe * u < 0):
            self._i += self._wi * pe * self._dt
        self._last_sat = sat
        return u, sat

    def step(self, t_s: float, ref: Reference, feedback: Feedback) -> Command:
        d = feedback.states["table"].x_mm
        u, sat = self.inner(ref.d_mm, d)
        return Command(ref.d_mm, u, sat)

    def diagnostics(self) -> dict[str, float]:
        return {}
