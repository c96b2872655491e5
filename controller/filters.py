"""Discrete filters used in the control loop (pure-Python scalar stepping, fast).

:class:`Biquad` is a second-order section in direct form II transposed;
:func:`butter50` builds the paper's 50 Hz, 2nd-order low-pass Butterworth (section 2.3)
discretised by the bilinear transform with pre-warping at the cut-off, so that the discrete
filter's -3 dB point is exactly 50 Hz.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

__all__ = ["Biquad", "SOSChain", "butter50", "tustin_biquad"]


class Biquad:
    """``y = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2) x`` (DF-II transposed).

    Parameters
    ----------
    b, a : sequence of float
        Numerator ``(b0, b1, b2)`` and denominator ``(1, a1, a2)`` (``a[0]`` normalises).
    """

    __slots__ = ("b0", "b1", "b2", "a1", "a2", "s1", "s2")

    def __init__(self, b, a) -> None:
        a0 = float(a[0])
        self.b0, self.b1, self.b2 = (float(v) / a0 for v in b)
        self.a1, self.a2 = float(a[1]) / a0, float(a[2]) / a0
        self.s1 = self.s2 = 0.0

    def reset(self, x0: float = 0.0) -> None:
        """Reset to the steady state for a constant input ``x0``."""
        if x0 == 0.0:
            self.s1 = self.s2 = 0.0
            return
        dc = (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2)
        y0 = dc * x0
        self.s2 = self.b2 * x0 - self.a2 * y0
        self.s1 = self.b1 * x0 - self.a1 * y0 + self.s2

    def step(self, x: float) -> float:
        """Filter one sample."""
        y = self.b0 * x + self.s1
        self.s1 = self.b1 * x - self.a1 * y + self.s2
        self.s2 = self.b2 * x - self.a2 * y
        return y

    def freqz(self, f_hz: np.ndarray, dt_s: float) -> np.ndarray:
        """Complex frequency response at ``f_hz`` for sample period ``dt_s``."""
        _, h = scipy.signal.freqz(
            [self.b0, self.b1, self.b2], [1.0, self.a1, self.a2], worN=np.asarray(f_hz), fs=1 / dt_s
        )
        return h


class SOSChain:
    """A cascade of :class:`Biquad` sections with an overall gain."""

    def __init__(self, sections: list[Biquad], gain: float = 1.0) -> None:
        self.sections = sections
        self.gain = float(gain)

    def reset(self) -> None:
        for s in self.sections:
            s.reset()

    def step(self, x: float) -> float:
        y = x * self.gain
        for s in self.sections:
            y = s.step(y)
        return y

    def freqz(self, f_hz: np.ndarray, dt_s: float) -> np.ndarray:
        h = np.full(np.asarray(f_hz).shape, self.gain, complex)
        for s in self.sections:
            h = h * s.freqz(f_hz, dt_s)
        return h


def tustin_biquad(num_s, den_s, dt_s: float, f_warp_hz: float | None = None) -> Biquad:
    """Bilinear discretisation of a continuous section of order <= 2 (optional pre-warp)."""
    num = np.atleast_1d(np.asarray(num_s, float))
    den = np.atleast_1d(np.asarray(den_s, float))
    fs = 1.0 / dt_s
    if f_warp_hz:
        w = 2 * math.pi * f_warp_hz
        fs = w / (2 * math.tan(w * dt_s / 2))
    bz, az = scipy.signal.bilinear(num, den, fs=fs)
    bz = np.concatenate([np.zeros(3 - bz.size), bz]) if bz.size < 3 else bz
    bz = np.pad(bz, (0, 3 - bz.size))
    az = np.pad(az, (0, 3 - az.size))
    return Biquad(bz, az)


def butter50(dt_s: float, fc_hz: float = 50.0) -> Biquad:
    """The 2nd-order low-pass Butterworth of the paper's framework (default 50 Hz).

    Parameters
    ----------
    dt_s : float
        Sample period; ``fc_hz`` must be below the Nyquist frequency.
    """
    if not 0 < fc_hz < 0.5 / dt_s:
        raise ValueError(f"cut-off {fc_hz} Hz must be below Nyquist ({0.5 / dt_s} Hz)")
    b, a = scipy.signal.butter(2, fc_hz, btype="low", fs=1.0 / dt_s)
    return Biquad(b, a)
