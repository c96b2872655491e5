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
        F_b = k_1 (d_t - d_1) + c_1 (v_t - v_1)     base shear of an n-storey shear frame
        m_i a_i = S_i - S_{i+1},  S_i = k_i (d_{i-1} - d_i) + c_i (v_{i-1} - v_i)
                                                    (storey shears, d_0 = d_t, S_{n+1} = 0)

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
in mm. The specimen is a :class:`controller.specimen.ShearFrame` (built in: ``two-storey``;
any n-storey frame from a specimen file). Model mismatch for benchmarks: ``mass_factor``,
``stiffness_factor`` and ``damping_factor`` scale the specimen's masses, storey stiffnesses
and storey dampings, ``gain_factor`` the valve gain ``K_q``; the controllers know none of
them (they are designed on the nominal eq. 15 and see the specimen only through the
floors' measured motion).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.linalg
import scipy.signal

from controller.specimen import ShearFrame, two_storey
from stvision.errors import UserError

__all__ = [
    "EQ15_NUM",
    "EQ15_DEN",
    "EQ16_NUM",
    "EQ16_DEN",
    "BUILTIN_SPECIMENS",
    "HydraulicParams",
    "Plant",
    "PlantOutputs",
    "ServoHydraulicTable",
    "TransferFunctionTable",
    "StrokeExceeded",
    "eq15_tf",
    "make_plant",
    "resolve_specimen",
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

    ``floors`` holds, floor by floor from the bottom, ``(d_i, v_i, a_i)`` flattened (empty
    for the bare table). ``force_N`` is the actuator force ``A P`` (NaN when the model has
    none). ``d1_mm`` ... ``a2_mm_s2`` are floors 1 and 2 (NaN when absent).
    """

    d_mm: float
    v_mm_s: float
    a_mm_s2: float
    floors: tuple[float, ...] = ()
    force_N: float = math.nan

    @property
    def n_floors(self) -> int:
        return len(self.floors) // 3

    def floor(self, i: int) -> tuple[float, float, float]:
        """``(d, v, a)`` of floor ``i`` (1 = bottom); NaNs if there is no such floor."""
        j = 3 * (i - 1)
        if i < 1 or j + 3 > len(self.floors):
            return (math.nan, math.nan, math.nan)
        f = self.floors
        return (f[j], f[j + 1], f[j + 2])

    d1_mm = property(lambda self: self.floor(1)[0])
    v1_mm_s = property(lambda self: self.floor(1)[1])
    a1_mm_s2 = property(lambda self: self.floor(1)[2])
    d2_mm = property(lambda self: self.floor(2)[0])
    v2_mm_s = property(lambda self: self.floor(2)[1])
    a2_mm_s2 = property(lambda self: self.floor(2)[2])

    def kinematics(self, min_floors: int = 2) -> tuple[float, ...]:
        """Table, then each floor's displacement, velocity and acceleration, padded with NaN
        to at least ``min_floors`` floors (the columns of
        :func:`controller.results.output_names`)."""
        pad = 3 * max(0, min_floors - self.n_floors)
        return (self.d_mm, self.v_mm_s, self.a_mm_s2, *self.floors) + (math.nan,) * pad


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
    """Servo-hydraulic table, optionally carrying an n-storey shear frame (see module doc).

    Parameters
    ----------
    dt_s : float
        Sample period in seconds.
    frame : ShearFrame or None
        The specimen (:mod:`controller.specimen`); None for the bare table.
    hydraulic : HydraulicParams
        Actuator and table constants.
    mass_factor, stiffness_factor, damping_factor : float
        Multiply the specimen's masses, storey stiffnesses and storey damping coefficients
        (the plant's specimen differs from the nominal one; unknown to the controllers).
    gain_factor : float
        Multiplies the valve gain ``K_q``.
    """

    def __init__(
        self,
        dt_s: float,
        frame: ShearFrame | None = None,
        hydraulic: HydraulicParams | None = None,
        mass_factor: float = 1.0,
        gain_factor: float = 1.0,
        stiffness_factor: float = 1.0,
        damping_factor: float = 1.0,
    ) -> None:
        hp = hydraulic or HydraulicParams()
        self.hydraulic = hp
        self.frame = (
            frame.scaled(mass_factor, stiffness_factor, damping_factor)
            if frame is not None
            else None
        )
        self.has_frame = frame is not None
        self.n_floors = self.frame.n_floors if self.frame is not None else 0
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
        nfl = self.n_floors
        # state: [x_h (nh), P, d_t, v_t, d_1 .. d_n, v_1 .. v_n]
        n = nh + 3 + 2 * nfl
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
        cy = np.zeros((4 + 3 * nfl, n))
        if self.frame is not None:
            acc_t = acc_t - self._frame_rows(a, cy, nh + 3, idt, ivt) / m
        a[ivt] = acc_t
        cy[0, idt], cy[1, ivt], cy[2] = 1e3, 1e3, 1e3 * acc_t
        cy[-1, ip] = area
        self._ivt, self._idt = ivt, idt
        self.a, self.b, self.cy = a, b, cy
        self._sys = _LinearZOH(a, b, cy, dt_s)

    def _frame_rows(self, a: np.ndarray, cy: np.ndarray, i0: int, idt: int, ivt: int) -> np.ndarray:
        """Fill the frame's rows of ``a`` and its output rows of ``cy``; returns the base-shear
        row ``F_b`` (N per state). Floor ``i``'s states: ``d_i = i0 + i``, ``v_i = i0 + n + i``.
        """
        fr = self.frame
        nfl = fr.n_floors
        n = a.shape[0]
        # storey j (below floor j) joins "node" j-1 (the table for j = 0) and floor j
        shear = []
        for j in range(nfl):
            row = np.zeros(n)
            lo_d, lo_v = (idt, ivt) if j == 0 else (i0 + j - 1, i0 + nfl + j - 1)
            row[lo_d] += fr.stiffness_N_m[j]
            row[i0 + j] -= fr.stiffness_N_m[j]
            row[lo_v] += fr.damping_N_s_m[j]
            row[i0 + nfl + j] -= fr.damping_N_s_m[j]
            shear.append(row)
        for j in range(nfl):
            above = shear[j + 1] if j + 1 < nfl else np.zeros(n)
            acc = (shear[j] - above) / fr.masses_kg[j]
            a[i0 + j, i0 + nfl + j] = 1.0
            a[i0 + nfl + j] = acc
            cy[3 + 3 * j, i0 + j] = 1e3
            cy[4 + 3 * j, i0 + nfl + j] = 1e3
            cy[5 + 3 * j] = 1e3 * acc
        return shear[0]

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
        y = self._sys.y.tolist()
        return PlantOutputs(y[0], y[1], y[2], tuple(y[3:-1]), y[-1])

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

    def ideal_floor_weights(self) -> tuple[float, ...]:
        """Voltage that cancels the specimen's base shear, per unit floor acceleration.

        At frequencies well below the valve block's dynamics, ``u = (K_ce/(A K_q)) F_b`` with
        ``F_b = sum_i m_i d''_i`` (eq. 1) restores the bare table's motion; returned in V per
        (mm/s^2) per floor, bottom to top (empty for the bare table).
        """
        if self.frame is None:
            return ()
        g = self.k_ce / (self.hydraulic.area_m2 * self.k_q) * 1e-3
        return tuple(g * m for m in self.frame.masses_kg)


#: The built-in specimens of ``--specimen``.
BUILTIN_SPECIMENS = ("bare", "two-storey")


def resolve_specimen(specimen: str | ShearFrame | None) -> ShearFrame | None:
    """The frame named by ``specimen``: ``'bare'`` (None), ``'two-storey'``, a specimen file
    (a path ending in ``.yaml``/``.yml`` or an existing file), or a :class:`ShearFrame`.

    Raises
    ------
    UserError
        For an unknown name or a bad specimen file (the message names the field).
    """
    from pathlib import Path

    from controller.specimen import load_specimen, two_storey

    if specimen is None or isinstance(specimen, ShearFrame):
        return specimen
    if specimen == "bare":
        return None
    if specimen == "two-storey":
        return two_storey()
    p = Path(specimen)
    if p.suffix.lower() in (".yaml", ".yml") or p.is_file():
        return load_specimen(p)
    raise UserError(
        f"unknown specimen {specimen!r} (choose 'bare', 'two-storey' or a specimen file .yaml)"
    )


def make_plant(
    specimen: str | ShearFrame | None,
    dt_s: float,
    mass_factor: float = 1.0,
    gain_factor: float = 1.0,
    stiffness_factor: float = 1.0,
    damping_factor: float = 1.0,
    hydraulic: HydraulicParams | None = None,
) -> ServoHydraulicTable:
    """Build the simulation plant for ``specimen`` (see :func:`resolve_specimen`)."""
    for name, v in (
        ("mass-factor", mass_factor),
        ("gain-factor", gain_factor),
        ("stiffness-factor", stiffness_factor),
        ("damping-factor", damping_factor),
    ):
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"--{name} must be a positive number, got {v}")
    return ServoHydraulicTable(
        dt_s,
        resolve_specimen(specimen),
        hydraulic,
        mass_factor=mass_factor,
        gain_factor=gain_factor,
        stiffness_factor=stiffness_factor,
        damping_factor=damping_factor,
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
    withf = ServoHydraulicTable(1e-3, two_storey()).frequency_response(f)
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
