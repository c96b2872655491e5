"""The preview feedforward shared by the MRAC and ``loopshaping-ff``, and the inner-loop model.

The whole drive record is known before a shake-table test, so the displacement command that
makes the *nominal* inner loop (loop-shaping on eq. 15, the feedback delay, the paper's 50 Hz
Butterworth) follow the record can be computed offline: a stable, non-causal inversion of the
sampled closed loop by FFT (Devasia-style stable inversion), rolled off above ``f_cut_hz``.
:class:`PreviewFeedforward` holds it for a run; :func:`inner_loop_model` fits the nominal
inner loop by a second-order model (the MRAC's outer-loop plant).

References
----------
S. Devasia, D. Chen, B. Paden, "Nonlinear inversion-based output tracking", IEEE Trans.
Automatic Control 41(7), 1996, 930-942.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

from controller.filters import butter50
from controller.loopshaping import LoopShapingDesign, freq_response
from controller.plant import TransferFunctionTable, eq15_tf

__all__ = [
    "PreviewFeedforward",
    "inner_loop_model",
    "nominal_inner_loop_response",
    "preview_feedforward",
]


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


class PreviewFeedforward:
    """The preview command of one run: ``u_ff[k]`` for the record given to :meth:`prepare`.

    Parameters
    ----------
    inner : LoopShapingDesign
        The inner loop the command is inverted through.
    delay_s : float
        Feedback delay assumed by the inversion (the design delay).
    filter_hz : float
        The Butterworth between the command and the inner loop.
    cut_hz : float
        Roll-off of the inverse.
    """

    def __init__(
        self, inner: LoopShapingDesign, delay_s: float, filter_hz: float, cut_hz: float
    ) -> None:
        self.inner = inner
        self.delay_s = float(delay_s)
        self.filter_hz = float(filter_hz)
        self.cut_hz = float(cut_hz)
        self._u: list[float] | None = None

    def prepare(self, d_mm: np.ndarray, dt_s: float) -> None:
        """Compute the command for the whole reference ``d_mm`` sampled at ``dt_s``."""
        d_mm = np.asarray(d_mm, float)
        f = np.fft.rfftfreq(2 * max(d_mm.size, 1), dt_s)
        t = nominal_inner_loop_response(self.inner, dt_s, self.delay_s, self.filter_hz, f)
        self._u = preview_feedforward(d_mm, t, f, self.cut_hz).tolist()

    @property
    def ready(self) -> bool:
        return self._u is not None and len(self._u) > 0

    def at(self, k: int) -> float:
        """The command at sample ``k`` (the last one beyond the record)."""
        u = self._u
        return u[min(k, len(u) - 1)]
