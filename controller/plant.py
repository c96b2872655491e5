"""Plant models: the identified bare table (eq. 15/16) and a servo-hydraulic table with a frame.

Two models share one stepping interface (:class:`Plant`): ``reset()``, ``step(u_V)`` advancing
one sample with the valve voltage held constant (zero-order hold), and ``outputs()`` returning
the kinematic state of the table and of the floors in millimetres.

Bare table (:class:`TransferFunctionTable`)
    The identified transfer functions of the paper, servo-valve voltage to table displacement,
    eq. (15), and to acceleration, eq. (16) (``G_va = s^2 G_vd``), realised once (a
    frequency-scaled realisation of ``G_vv = s G_vd`` plus one integrator) and discretised
    exactly with a zero-order hold. Units: mm per volt (DC velocity gain 66 mm/s/V).

Servo-hydraulic table with a specimen (:class:`ServoHydraulicTable`)
    ::

        u [V] --H(s)--> Q_cmd = K_q H(s) u         valve flow command (valve + electronics)
        Q = Q_cmd - K_ce P                          flow-pressure coefficient (incl. leakage)
        Q = A v_t + C_h dP/dt                       oil-column compressibility, C_h = V/(4 beta)
        m_t a_t = A P - c_t v_t - F_b               table (piston + platen) mass, damping
        F_b = k_1 (d_t - d_1) + c_1 (v_t - v_1)     base shear of a two-storey shear frame
        m_1 a_1 = F_b - k_2 (d_1 - d_2) - c_2 (v_1 - v_2),   m_2 a_2 = k_2 (d_1 - d_2) + ...

    **Which mode of eq. (15) is the oil column.** Eq. (15) has an integrator, pole pairs at
    21.0 Hz (zeta 0.71), 32.3 Hz (zeta 0.061) and 46.0 Hz (zeta 0.17), a real zero at 8.1 Hz
    and right-half-plane zeros near 683 Hz. We take the **21 Hz, well-damped pair** as the
    oil column (table mass on the oil spring): (i) it is the lowest pair, and for a table
    the oil-column resonance is the lowest load-dependent mode (the valve's own dynamics and
    the platen/reaction-mass structural modes sit higher); (ii) its heavy damping is what a
    large flow-pressure coefficient ``K_ce`` produces, and a large ``K_ce`` is exactly what
    makes a hydraulic actuator back-drivable -- the "natural velocity feedback" through
    which the specimen's base shear changes the table's motion (Dyke et al., 1995), i.e. the
    control-structure interaction this work is about; (iii) a lightly damped oil column
    (the 32 Hz pair) would need a tiny ``K_ce``, an almost perfectly stiff velocity source,
    and the frame would barely disturb the table, contradicting the paper's premise. The
    other dynamics (32 Hz and 46 Hz pairs, the 8 Hz and 683 Hz zeros) are kept as a fixed,
    load-independent linear block ``H(s)`` in the valve path. With the default masses the
    bare physical model reproduces eq. (15) exactly (to rounding), well inside the 1 dB / 10
    degree requirement from 0.5 to 20 Hz (see :func:`bode_overlay`).

Internally the servo-hydraulic model works in SI units (m, kg, N, Pa); the public outputs are
in mm. Model mismatch for benchmarks: ``mass_factor`` scales the specimen masses and
``gain_factor`` the valve gain ``K_q``; controllers are designed on the nominal eq. (15).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
import scipy.linalg
import scipy.signal

from stvision.errors import UserError

__all__ = [
    "EQ15_NUM",
    "EQ15_DEN",
    "EQ16_NUM",
    "EQ16_DEN",
    "FrameParams",
    "HydraulicParams",
    "Plant",
    "PlantOutputs",
    "ServoHydraulicTable",
    "TransferFunctionTable",
    "StrokeExceeded",
    "eq15_tf",
    "make_plant",
    "split_eq15",
    "zoh",
    "bode_overlay",
]

log = logging.getLogger(__name__)

#: Eq. (15): servo-valve voltage [V] to table displacement [mm].
EQ15_NUM = (719.0, 3.13e6, 6.73e9, 7.83e13, 3.95e15, 0.0)
EQ15_DEN = (1.0, 309.0, 1.67e5, 3.2e7, 6.77e9, 7.5e11, 5.98e13, 0.0, 0.0)
#: Eq. (16): servo-valve voltage [V] to table acceleration [mm/s^2].
EQ16_NUM = EQ15_NUM
EQ16_DEN = (1.0, 309.0, 1.67e5, 3.2e7, 6.77e9, 7.5e11, 5.98e13)

_W_SCALE = 200.0  # rad/s, frequency scaling used for well-conditioned realisations


class StrokeExceeded(UserError):
    """The table left its stroke (or a diverging loop drove it there)."""


def eq15_tf() -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of eq. (15) in descending powers of ``s`` (mm/V)."""
    return np.array(EQ15_NUM), np.array(EQ15_DEN)


def _scaled_tf2ss(num: np.ndarray, den: np.ndarray, w0: float = _W_SCALE):
    """State-space realisation of ``num/den`` built in the scaled variable ``s' = s/w0``.

    The raw coefficients of eq. (15) span 15 decades; realising ``G(w0 s')`` and mapping
    back (``A = w0 A'``, ``B = w0 B'``) keeps the matrices well conditioned.
    """
    num = np.trim_zeros(np.asarray(num, float), "f")
    den = np.trim_zeros(np.asarray(den, float), "f")
    n2 = num * w0 ** np.arange(num.size - 1, -1, -1)
    d2 = den * w0 ** np.arange(den.size - 1, -1, -1)
    n2, d2 = n2 / d2[0], d2 / d2[0]
    a, b, c, d = scipy.signal.tf2ss(n2, d2)
    return w0 * a, w0 * b, c, d


def zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation ``(Ad, Bd)`` of ``x' = a x + b u``."""
    n, m = b.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a * dt_s
    big[:n, n:] = b * dt_s
    e = scipy.linalg.expm(big)
    return e[:n, :n], e[:n, n:]


@dataclass(frozen=True, slots=True)
class PlantOutputs:
    """Kinematic outputs of a plant at the current sample (mm, mm/s, mm/s^2).

    Floors are NaN for the bare table. ``force_N`` is the actuator force ``A P`` (NaN when
    the model has none).
    """

    d_mm: float
    v_mm_s: float
    a_mm_s2: float
    d1_mm: float = math.nan
    v1_mm_s: float = math.nan
    a1_mm_s2: float = math.nan
    d2_mm: float = math.nan
    v2_mm_s: float = math.nan
    a2_mm_s2: float = math.nan
    force_N: float = math.nan

    def kinematics(self) -> tuple[float, ...]:
        """Table, floor 1 and floor 2 displacement, velocity and acceleration, in the order
        of :data:`controller.results.OUTPUT_NAMES`."""
        return (
            self.d_mm,
            self.v_mm_s,
            self.a_mm_s2,
            self.d1_mm,
            self.v1_mm_s,
            self.a1_mm_s2,
            self.d2_mm,
            self.v2_mm_s,
            self.a2_mm_s2,
        )


class Plant(Protocol):
    """What the closed-loop runner needs from a plant."""

    dt_s: float
    has_frame: bool

    def reset(self) -> None:
        """Return to rest at zero."""

    def step(self, u_V: float) -> None:
        """Advance one sample with the valve voltage ``u_V`` held constant."""

    def outputs(self) -> PlantOutputs:
        """Kinematic outputs at the current sample."""


class _LinearZOH:
    """``x[k+1] = Ad x[k] + Bd u[k]``, ``y[k] = Cy x[k]`` (no direct feedthrough)."""

    def __init__(self, a: np.ndarray, b: np.ndarray, cy: np.ndarray, dt_s: float) -> None:
        self.dt_s = float(dt_s)
        self.ad, bd = zoh(a, b, self.dt_s)
        self.bd = bd[:, 0].copy()
        self.cy = np.ascontiguousarray(cy)
        n = a.shape[0]
        # one product per step: [x+; y+] = [[Ad, Bd], [Cy Ad, Cy Bd]] [x; u]
        top = np.hstack([self.ad, self.bd[:, None]])
        self._m = np.ascontiguousarray(np.vstack([top, self.cy @ top]))
        self._n = n
        self._z = np.zeros(n + 1)
        self.x = self._z[:n]
        self.y = self.cy @ self.x

    def reset(self) -> None:
        self._z[:] = 0.0
        self.y = self.cy @ self.x

    def step(self, u: float) -> None:
        z = self._z
        z[self._n] = u
        r = self._m @ z
        n = self._n
        z[:n] = r[:n]
        self.y = r[n:]


class TransferFunctionTable:
    """The bare table of eq. (15)/(16), discretised exactly (zero-order hold).

    Parameters
    ----------
    dt_s : float
        Sample period in seconds.
    gain_factor : float
        Multiplies the valve gain (eq. 15 scaled), for mismatch studies.
    u_max_V : float or None
        Valve saturation (symmetric), None for none.
    """

    has_frame = False

    def __init__(self, dt_s: float, gain_factor: float = 1.0, u_max_V: float | None = None):
        num, den = eq15_tf()
        # v = s G_vd u = (N/s) / D6 ... cancel the common s: N = s N4, den = s^2 D6.
        n4 = num[:-1] * gain_factor  # drop the trailing zero: N4 (degree 4)
        d6 = den[:-2]  # D6 (degree 6)
        a, b, c, d = _scaled_tf2ss(n4, d6)
        assert abs(d[0, 0]) < 1e-14
        n = a.shape[0]
        # states [x_v (6), d]; v = c x_v; a = c A x_v (relative degree 2 => c b = 0)
        aa = np.zeros((n + 1, n + 1))
        aa[:n, :n] = a
        aa[n, :n] = c[0]
        bb = np.zeros((n + 1, 1))
        bb[:n] = b
        cy = np.zeros((3, n + 1))
        cy[0, n] = 1.0
        cy[1, :n] = c[0]
        cy[2, :n] = c[0] @ a
        self._sys = _LinearZOH(aa, bb, cy, dt_s)
        self.dt_s = float(dt_s)
        self.u_max_V = u_max_V

    def reset(self) -> None:
        self._sys.reset()

    def step(self, u_V: float) -> None:
        if self.u_max_V is not None:
            u_V = min(max(u_V, -self.u_max_V), self.u_max_V)
        self._sys.step(u_V)

    def outputs(self) -> PlantOutputs:
        y = self._sys.y
        return PlantOutputs(float(y[0]), float(y[1]), float(y[2]))

    def displacement_response(self, f_hz: np.ndarray) -> np.ndarray:
        """Frequency response of the sampled table, valve voltage -> displacement (mm/V).

        The zero-order-hold discretisation evaluated on the unit circle at ``f_hz``
        (no saturation), complex.
        """
        sysd = self._sys
        z = np.exp(2j * np.pi * f_hz * self.dt_s)
        lam, vec = np.linalg.eig(sysd.ad)
        cv = sysd.cy[0] @ vec
        vb = np.linalg.solve(vec, sysd.bd)
        return ((cv * vb)[None, :] / (z[:, None] - lam[None, :])).sum(axis=1)


@dataclass(frozen=True, slots=True)
class HydraulicParams:
    """Servo-hydraulic actuator and table (SI units).

    The oil-column constants ``C_h`` and ``K_ce`` are derived so that the bare table's oil
    column is eq. (15)'s 21 Hz pair; ``K_q`` so that the DC velocity gain equals eq. (15)'s.
    """

    m_t_kg: float = 500.0  # moving mass of platen + piston
    area_m2: float = 2.0e-3  # piston area
    c_t_N_s_m: float = 1500.0  # viscous friction of bearings and seals
    u_max_V: float | None = 10.0  # valve saturation (command range)
    stroke_mm: float = 75.0  # +- stroke
    v_max_mm_s: float | None = None  # optional hard velocity limit (flow saturation)


@dataclass(frozen=True, slots=True)
class FrameParams:
    """Two-storey shear frame (SI units).

    Defaults: a small lab frame, 150 kg per floor, storey stiffness 139.5 kN/m, stiffness-
    proportional storey damping (2 % in the first mode, 5.2 % in the second): modes at
    3.00 Hz and 7.85 Hz.
    """

    m1_kg: float = 150.0
    m2_kg: float = 150.0
    k1_N_m: float = 139.5e3
    k2_N_m: float = 139.5e3
    c1_N_s_m: float = 296.0
    c2_N_s_m: float = 296.0

    def scaled(self, mass_factor: float) -> FrameParams:
        """Frame with both floor masses multiplied by ``mass_factor``."""
        return replace(self, m1_kg=self.m1_kg * mass_factor, m2_kg=self.m2_kg * mass_factor)

    def modes_hz(self) -> np.ndarray:
        """Undamped natural frequencies of the fixed-base frame in Hz."""
        m = np.diag([self.m1_kg, self.m2_kg])
        k = np.array([[self.k1_N_m + self.k2_N_m, -self.k2_N_m], [-self.k2_N_m, self.k2_N_m]])
        w2 = scipy.linalg.eigh(k, m, eigvals_only=True)
        return np.sqrt(w2) / (2 * np.pi)


def split_eq15() -> tuple[np.ndarray, np.ndarray, float, float]:
    """Factor eq. (15): ``(N4, rest of the denominator, w_oc rad/s, zeta_oc)``.

    ``w_oc`` and ``zeta_oc`` are the natural frequency and damping of the oil-column pair
    (the 21 Hz pair, the lowest of eq. 15).
    """
    num, den = eq15_tf()
    n4 = num[:-1]
    d6 = den[:-2]
    poles = np.roots(d6)
    f = np.abs(poles)
    oc = poles[np.argmin(f)]
    w_oc = abs(oc)
    z_oc = -oc.real / w_oc
    rest = [p for p in poles if abs(abs(p) - w_oc) > 1e-6 * w_oc]
    d_rest = np.real(np.poly(rest))
    return n4, d_rest, w_oc, z_oc


class ServoHydraulicTable:
    """Servo-hydraulic table, optionally carrying a two-storey shear frame (see module doc).

    Parameters
    ----------
    dt_s : float
        Sample period in seconds.
    frame : FrameParams or None
        The specimen; None for the bare table.
    hydraulic : HydraulicParams
        Actuator and table constants.
    mass_factor, gain_factor : float
        Multiply the specimen masses and the valve gain ``K_q`` (unknown to controllers).
    """

    def __init__(
        self,
        dt_s: float,
        frame: FrameParams | None = None,
        hydraulic: HydraulicParams | None = None,
        mass_factor: float = 1.0,
        gain_factor: float = 1.0,
    ) -> None:
        hp = hydraulic or HydraulicParams()
        self.hydraulic = hp
        self.frame = frame.scaled(mass_factor) if frame is not None else None
        self.has_frame = frame is not None
        self.dt_s = float(dt_s)
        n4, d_rest, w_oc, z_oc = split_eq15()
        m, area, ct = hp.m_t_kg, hp.area_m2, hp.c_t_N_s_m
        # oil column: C m s^2 + (C c_t + K_ce m) s + A^2 + K_ce c_t  ==  C m (s^2 + 2 z w s + w^2)
        c_h = area**2 / (w_oc**2 * m - ct * (2 * z_oc * w_oc * m - ct) / m)
        k_ce = c_h * (2 * z_oc * w_oc * m - ct) / m
        self.c_h, self.k_ce = c_h, k_ce
        # v/Q_cmd = A / (C m D_oc);  K_q H(s) = 1e-3 * N4 C m / (A D_rest)   [m^3/s per V]
        h_num = n4 * 1e-3 * c_h * m / area
        self.k_q = h_num[-1] / d_rest[-1] * gain_factor
        self.w_oc, self.z_oc = w_oc, z_oc
        a_h, b_h, c_hv, d_hv = _scaled_tf2ss(h_num * gain_factor, d_rest)
        nh = a_h.shape[0]
        # state: [x_h (nh), P, d_t, v_t, d1, v1, d2, v2]
        nf = 6 if self.frame is not None else 2
        n = nh + 1 + nf
        a = np.zeros((n, n))
        b = np.zeros((n, 1))
        a[:nh, :nh] = a_h
        b[:nh] = b_h
        ip, idt, ivt = nh, nh + 1, nh + 2
        # dP/dt = (Q_cmd - K_ce P - A v_t) / C_h,  Q_cmd = c_hv x_h + d_hv u
        a[ip, :nh] = c_hv[0] / c_h
        b[ip, 0] = d_hv[0, 0] / c_h
        a[ip, ip] = -k_ce / c_h
        a[ip, ivt] = -area / c_h
        a[idt, ivt] = 1.0
        # table: m a_t = A P - c_t v_t - F_b
        acc_t = np.zeros(n)
        acc_t[ip] = area / m
        acc_t[ivt] = -ct / m
        cy = np.zeros((10, n))
        if self.frame is not None:
            fp = self.frame
            i1, iv1, i2, iv2 = nh + 3, nh + 4, nh + 5, nh + 6
            fb = np.zeros(n)  # base shear row
            fb[idt], fb[i1] = fp.k1_N_m, -fp.k1_N_m
            fb[ivt], fb[iv1] = fp.c1_N_s_m, -fp.c1_N_s_m
            f2 = np.zeros(n)  # second-storey shear
            f2[i1], f2[i2] = fp.k2_N_m, -fp.k2_N_m
            f2[iv1], f2[iv2] = fp.c2_N_s_m, -fp.c2_N_s_m
            acc_t = acc_t - fb / m
            acc1 = (fb - f2) / fp.m1_kg
            acc2 = f2 / fp.m2_kg
            a[i1, iv1] = 1.0
            a[iv1] = acc1
            a[i2, iv2] = 1.0
            a[iv2] = acc2
            cy[3, i1], cy[4, iv1], cy[5] = 1e3, 1e3, 1e3 * acc1
            cy[6, i2], cy[7, iv2], cy[8] = 1e3, 1e3, 1e3 * acc2
        a[ivt] = acc_t
        cy[0, idt], cy[1, ivt], cy[2] = 1e3, 1e3, 1e3 * acc_t
        cy[9, ip] = area
        self._ivt, self._idt = ivt, idt
        self.a, self.b, self.cy = a, b, cy
        self._sys = _LinearZOH(a, b, cy, dt_s)

    def reset(self) -> None:
        self._sys.reset()

    def step(self, u_V: float) -> None:
        hp = self.hydraulic
        if hp.u_max_V is not None:
            u_V = min(max(u_V, -hp.u_max_V), hp.u_max_V)
        if hp.v_max_mm_s is not None:
            u_max = hp.v_max_mm_s / (1e3 * self.k_q / hp.area_m2)
            u_V = min(max(u_V, -u_max), u_max)
        self._sys.step(u_V)

    def outputs(self) -> PlantOutputs:
        y = self._sys.y
        if self.has_frame:
            return PlantOutputs(*y.tolist())
        return PlantOutputs(float(y[0]), float(y[1]), float(y[2]), force_N=float(y[9]))

    def frequency_response(self, f_hz: np.ndarray) -> np.ndarray:
        """Complex response voltage -> table displacement [mm/V] at ``f_hz``."""
        s = 2j * np.pi * np.asarray(f_hz, float)
        n = self.a.shape[0]
        out = np.empty(s.size, complex)
        for i, si in enumerate(s):
            out[i] = (self.cy[0] @ np.linalg.solve(si * np.eye(n) - self.a, self.b[:, 0])).item()
        return out

    def external_force_input(self) -> np.ndarray:
        """Continuous input column of an external force on the table [state rate per N].

        ``x' = a x + b u + external_force_input() F_ext`` with ``F_ext`` in newtons, positive
        along ``+d``; the specimen's base shear is ``F_ext = -F_b``.
        """
        col = np.zeros(self.a.shape[0])
        col[self._ivt] = 1.0 / self.hydraulic.m_t_kg
        return col

    def velocity_model(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Bare-table model without the displacement integrator: ``(a, b_u, b_F, c_v)``.

        Inputs valve voltage [V] and external table force [N]; output table velocity [mm/s].
        Only for the bare table (raises ``ValueError`` with a frame attached).
        """
        if self.frame is not None:
            raise ValueError("velocity_model() is defined for the bare table")
        keep = [i for i in range(self.a.shape[0]) if i != self._idt]
        a = self.a[np.ix_(keep, keep)]
        return a, self.b[keep, 0], self.external_force_input()[keep], self.cy[1, keep]

    def volts_per_newton(self) -> float:
        """Low-frequency valve voltage that balances a steady force on the table [V/N]."""
        return self.k_ce / (self.hydraulic.area_m2 * self.k_q)

    def ideal_floor_weights(self) -> tuple[float, float]:
        """Voltage that cancels the specimen's base shear, per unit floor acceleration.

        At frequencies well below the valve block's dynamics, ``u = (K_ce/(A K_q)) F_b`` with
        ``F_b = m_1 d''_1 + m_2 d''_2`` (eq. 1) restores the bare table's motion; returned in
        V per (mm/s^2) for floors 1 and 2 (0 for the bare table).
        """
        if self.frame is None:
            return 0.0, 0.0
        g = self.k_ce / (self.hydraulic.area_m2 * self.k_q) * 1e-3
        return g * self.frame.m1_kg, g * self.frame.m2_kg


def make_plant(
    specimen: str,
    dt_s: float,
    mass_factor: float = 1.0,
    gain_factor: float = 1.0,
    frame: FrameParams | None = None,
    hydraulic: HydraulicParams | None = None,
) -> ServoHydraulicTable:
    """Build the simulation plant for ``specimen`` ``'bare'`` or ``'two-storey'``."""
    if specimen not in ("bare", "two-storey"):
        raise UserError(f"unknown specimen {specimen!r} (choose 'bare' or 'two-storey')")
    fr = (frame or FrameParams()) if specimen == "two-storey" else None
    return ServoHydraulicTable(
        dt_s, fr, hydraulic, mass_factor=mass_factor, gain_factor=gain_factor
    )


def bode_overlay(path: str, f_hz: np.ndarray | None = None) -> dict[str, float]:
    """Plot eq. (15) against the bare servo-hydraulic model and the model with the frame.

    Returns the maximum magnitude (dB) and phase (deg) differences between eq. (15) and the
    bare physical model over 0.5-20 Hz.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = np.logspace(np.log10(0.3), np.log10(100), 400) if f_hz is None else f_hz
    num, den = eq15_tf()
    _, g15 = scipy.signal.freqs(num, den, worN=2 * np.pi * f)
    bare = ServoHydraulicTable(1e-3).frequency_response(f)
    withf = ServoHydraulicTable(1e-3, FrameParams()).frequency_response(f)
    band = (f >= 0.5) & (f <= 20)
    dmag = np.max(np.abs(20 * np.log10(np.abs(bare[band]) / np.abs(g15[band]))))
    dph = np.max(np.abs(np.degrees(np.angle(bare[band] / g15[band]))))
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for g, lab, st in (
        (g15, "eq. (15)", "-"),
        (bare, "servo-hydraulic, bare", "--"),
        (withf, "servo-hydraulic + two-storey frame", ":"),
    ):
        ax1.semilogx(f, 20 * np.log10(np.abs(g)), st, label=lab)
        ax2.semilogx(f, np.degrees(np.unwrap(np.angle(g))), st, label=lab)
    ax1.set_ylabel("|G| [dB re 1 mm/V]")
    ax2.set_ylabel("phase [deg]")
    ax2.set_xlabel("frequency [Hz]")
    ax1.legend(fontsize=8)
    ax1.set_title(f"valve voltage to table displacement (0.5-20 Hz: {dmag:.2g} dB, {dph:.2g} deg)")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"max_mag_diff_db": float(dmag), "max_phase_diff_deg": float(dph)}
