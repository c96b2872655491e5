"""What the MRAC knows of the table, and the causal inverse of its force path.

:class:`SpecimenModel` is the nominal bare servo-hydraulic table of :mod:`controller.plant`
(eq. 15 with its 21 Hz pair as the oil column): besides the voltage path ``G_n(s)`` (= eq.
15) it gives the path of a force on the table, ``P_n(s)``: ``d = gamma G_n u - P_n F_b``
with ``F_b = sum_i m_i d_i''`` (eq. 1). :func:`fit_force_inverse` fits a causal, stable
``L~(s)`` to the voltage that cancels a force, ``L(s) = P_n / (G_n v_n)``, times the lead of
the feedback delay, traded against the noise it injects.

References
----------
S. J. Dyke, B. F. Spencer, P. Quast, M. K. Sain, "Role of control-structure interaction in
protective system design", J. Engineering Mechanics 121(2), 1995, 322-338.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

from controller.linsys import freq, ss, tf
from controller.plant import EQ16_DEN, EQ16_NUM, ServoHydraulicTable, eq15_tf, split_eq15

__all__ = ["SpecimenModel", "fit_force_inverse"]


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


def fit_force_inverse(
    model: SpecimenModel,
    lead_s: float,
    band_hz: tuple[float, float],
    rolloff_hz: float,
    noise_weight: float,
    noise_V: float = 7e-3,
    notch_zeta: float = 0.5,
    order: int = 2,
):
    """Causal, stable approximation ``L~(s)`` of ``L(s) e^{s lead}``, traded against noise.

    ``L~(s) = N32(s)/D32(s) (1 + b1 s + ... + b_order s^order) / ((1 + s/w_a) B2(s))``
    (``order`` 2 or 3): ``N32`` is eq. (15)'s
    lightly damped 32 Hz pair (a zero pair of ``L``: a notch, which also keeps noise away from
    that mode), ``D32`` the same frequency with damping ``notch_zeta``, ``w_a`` the 8.06 Hz
    zero of eq. (15) (a pole of ``L``), ``B2`` a 2nd-order Butterworth at ``rolloff_hz``.
    ``b1 .. b_order`` by linear least squares minimising the relative error over ``band_hz`` plus
    ``noise_weight`` times the table-acceleration noise (through eq. 16) that white floor-
    acceleration noise (``noise_V`` volts RMS after the weights) would cause over 15-500 Hz.
    Returns the state-space block and the largest relative error over the band.
    """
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
    pw = range(1, order + 1)
    a1 = np.stack([nnv * s**p / den for p in pw], 1) / target[:, None] / math.sqrt(f.size)
    r1 = (1.0 - nnv / den / target) / math.sqrt(f.size)
    fh = np.linspace(15.0, 499.0, 400)
    sh = 2j * np.pi * fh
    _, gh = scipy.signal.freqs(EQ16_NUM, EQ16_DEN, worN=2 * np.pi * fh)
    dh, nh = np.polyval(dpoly, sh), np.polyval(nn, sh)
    sc = noise_V * math.sqrt((fh[1] - fh[0]) / 500.0 * noise_weight) / 1000.0  # per m/s^2
    a2 = np.stack([gh * nh * sh**p / dh for p in pw], 1) * sc
    r2 = -gh * nh / dh * sc
    aa = np.concatenate([a1, a2])
    rr = np.concatenate([r1, r2])
    coef, *_ = np.linalg.lstsq(
        np.concatenate([aa.real, aa.imag]), np.concatenate([rr.real, rr.imag]), rcond=None
    )
    sys = tf(np.polymul(nn, [*coef[::-1], 1.0]), dpoly)
    err = float(np.max(np.abs(freq(sys, f) / target - 1)))
    return sys, err
