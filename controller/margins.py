"""Stability margins of a closed loop, measured in simulation at the valve input.

The loop is broken where a lab would break it, at the servo-valve input: the plant input is
``p = u_c + e`` with ``u_c`` the controller's output and ``e`` an injected disturbance. With
the reference at zero, the controller's weights frozen (:meth:`controller.mrac.MRAC.frozen`)
and noise-free sensors that keep the feedback delay, the closed loop is linear; its
response to a one-sample pulse ``e`` gives the input sensitivity ``S_i(z) = P(z)/E(z) =
1/(1 + L(z))`` and so the loop transfer ``L = 1/S_i - 1`` at the valve, with every path of
the controller in it (inner loop, outer loop, specimen-force compensation, model-based
feedback) and the plant as simulated (specimen, mismatch, stroke and valve limits far away).

The pulse response is weighted by ``exp(-sigma t)`` before the FFT (``sigma`` =
``decay_per_s``), which evaluates ``L`` on the contour ``s = sigma + j w``: lightly damped
closed-loop modes that have not decayed within the record do not leak, and the margins are
those of a loop whose modes decay at least at ``sigma`` (slightly conservative).

From ``L(e^{j w T})``:

* **gain margin** ``GM``: the smallest factor by which the valve gain can be raised before
  ``L`` reaches -1 (``1/|L|`` where ``L`` crosses the negative real axis inside the unit
  circle), and the *lower* gain margin (a factor below 1, where it crosses outside);
* **phase margin** ``PM``: ``180 deg + arg L`` at each crossing of ``|L| = 1`` (the
  smallest);
* **delay margin**: the smallest ``PM / w_c`` over the crossings: extra delay at the valve
  that destabilises the loop.

If the pulse response grows, the loop is reported unstable (``stable = False``).

References
----------
K. J. Astrom, R. M. Murray, *Feedback Systems*, 2nd ed., Princeton University Press, 2021,
sec. 10.3 (stability margins); S. Skogestad, I. Postlethwaite, *Multivariable Feedback
Control*, 2nd ed., Wiley, 2005, sec. 2.4 (loop transfer at the plant input).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller.api import Controller
from controller.closed_loop import ClosedLoop, LoopDiverged
from controller.divergence import DivergenceLimits
from controller.motions import Motion
from controller.plant import Plant, PlantOutputs

__all__ = ["LoopMargins", "loop_margins_from_response", "measure_margins"]


@dataclass(frozen=True, slots=True)
class LoopMargins:
    """Margins of the loop at the valve input (see the module docstring).

    Attributes
    ----------
    stable : bool
        The closed loop's pulse response decayed.
    gain_margin_db, gain_margin_hz : float
        Upper gain margin and where it occurs (``inf``/NaN without a phase crossover).
    lower_gain_margin_db : float
        Lower gain margin (negative dB; ``-inf`` if none).
    phase_margin_deg, phase_margin_hz : float
        Smallest phase margin and its crossover.
    delay_margin_ms : float
        Smallest ``PM / w_c`` over the crossovers.
    """

    stable: bool
    gain_margin_db: float
    gain_margin_hz: float
    lower_gain_margin_db: float
    phase_margin_deg: float
    phase_margin_hz: float
    delay_margin_ms: float

    def text(self) -> str:
        """``GM x dB @ f Hz, PM y deg @ f Hz, DM z ms`` (or ``unstable``)."""
        if not self.stable:
            return "unstable"
        return (
            f"GM {self.gain_margin_db:.1f} dB @ {self.gain_margin_hz:.1f} Hz, PM "
            f"{self.phase_margin_deg:.0f} deg @ {self.phase_margin_hz:.1f} Hz, DM "
            f"{self.delay_margin_ms:.1f} ms"
        )


class _InjectedPlant:
    """The plant with a disturbance ``e[k]`` added to its input; logs the input."""

    def __init__(self, plant: Plant, e: np.ndarray) -> None:
        self.plant = plant
        self.e = e
        self.p = np.zeros(e.size)
        self.k = 0
        self.dt_s = plant.dt_s
        self.has_frame = plant.has_frame
        self.n_floors = getattr(plant, "n_floors", 0)

    def reset(self) -> None:
        self.plant.reset()
        self.k = 0

    def step(self, u_V: float) -> None:
        k = self.k
        p = u_V + self.e[k]
        self.p[k] = p
        self.plant.step(p)
        self.k = k + 1

    def outputs(self) -> PlantOutputs:
        return self.plant.outputs()


def loop_margins_from_response(
    l_resp: np.ndarray, f_hz: np.ndarray, stable: bool = True
) -> LoopMargins:
    """Margins of a loop transfer ``l_resp`` sampled at ``f_hz`` (ascending, > 0)."""
    lr = np.asarray(l_resp, complex)
    f = np.asarray(f_hz, float)
    im, re = lr.imag, lr.real
    gm_up, gm_up_f, gm_lo = math.inf, math.nan, -math.inf
    for i in np.where(np.sign(im[:-1]) * np.sign(im[1:]) < 0)[0]:
        t = im[i] / (im[i] - im[i + 1])
        x = re[i] + t * (re[i + 1] - re[i])
        if x >= 0:
            continue
        db = -20 * math.log10(-x)
        if -x < 1 and db < gm_up:
            gm_up, gm_up_f = db, float(f[i] + t * (f[i + 1] - f[i]))
        elif -x >= 1:
            gm_lo = max(gm_lo, db)
    mag = np.abs(lr)
    pm, pm_f, dm = math.inf, math.nan, math.inf
    for i in np.where(np.sign(mag[:-1] - 1) * np.sign(mag[1:] - 1) < 0)[0]:
        t = (1 - mag[i]) / (mag[i + 1] - mag[i])
        z = lr[i] + t * (lr[i + 1] - lr[i])
        fc = float(f[i] + t * (f[i + 1] - f[i]))
        p = math.degrees(math.atan2(z.imag, z.real))  # angle of L
        margin = 180.0 + p if p < 0 else 180.0 - p
        if margin < pm:
            pm, pm_f = margin, fc
        dm = min(dm, math.radians(margin) / (2 * math.pi * fc))
    return LoopMargins(stable, gm_up, gm_up_f, gm_lo, pm, pm_f, 1e3 * dm)


def measure_margins(
    controller: Controller,
    plant: Plant,
    feedback_factory: Callable[[], object],
    *,
    duration_s: float = 40.0,
    pulse_V: float = 0.05,
    decay_per_s: float = 0.15,
    f_max_hz: float = 100.0,
) -> tuple[LoopMargins, np.ndarray, np.ndarray]:
    """Measure the loop at the valve input in simulation (see the module docstring).

    Parameters
    ----------
    controller : Controller
        A controller whose loop is linear (adaptation off: e.g. ``MRAC.frozen()``).
    plant : Plant
        The plant of the case (with its specimen and mismatch).
    feedback_factory : callable
        Makes the feedback provider (noise-free, with the case's delay).
    duration_s, pulse_V, decay_per_s, f_max_hz : float
        Length of the pulse response, pulse height, exponential weighting, highest
        frequency reported.

    Returns
    -------
    margins : LoopMargins
    f_hz, l_resp : ndarray
        The frequencies and the loop transfer there.
    """
    dt = plant.dt_s
    n = int(round(duration_s / dt))
    k0 = int(round(0.5 / dt))
    e = np.zeros(n)
    e[k0] = pulse_V
    inj = _InjectedPlant(plant, e)
    z = np.zeros(n)
    motion = Motion("zero", dt, z, z.copy(), z.copy())
    loop = ClosedLoop(
        controller,
        inj,
        motion,
        feedback_factory(),
        stroke_mm=1e9,
        divergence=DivergenceLimits(enabled=False),
    )
    try:
        for _ in range(n):
            loop.step()
    except LoopDiverged:
        return (
            LoopMargins(False, -math.inf, math.nan, -math.inf, -math.inf, math.nan, 0.0),
            (np.zeros(0)),
            np.zeros(0),
        )
    p = inj.p[k0:]
    # growth check: the last quarter's envelope against the first's (after the pulse)
    q = max(1, p.size // 4)
    head = float(np.max(np.abs(p[1:q]))) if q > 1 else 0.0
    tail = float(np.max(np.abs(p[-q:])))
    stable = bool(np.all(np.isfinite(p)) and tail < max(0.5 * head, 1e-9 * pulse_V))
    t = np.arange(p.size) * dt
    w = np.exp(-decay_per_s * t)
    nfft = 1 << int(math.ceil(math.log2(4 * p.size)))
    sp = np.fft.rfft(p * w, nfft) / pulse_V
    f = np.fft.rfftfreq(nfft, dt)
    keep = (f > 0) & (f <= f_max_hz)
    lr = 1.0 / sp[keep] - 1.0
    return loop_margins_from_response(lr, f[keep], stable), f[keep], lr
