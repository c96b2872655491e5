"""Motion of the synthetic scene: table (base) displacement and a two-storey shear frame.

Everything here is a continuous function of time with exact derivatives, so the truth
written for a render (position, velocity, acceleration at any mid-exposure time) is exact
and never a finite difference of sampled positions.

- :func:`synthetic_ground_motion` makes a seeded, band-limited, earthquake-like table
  displacement: band-passed Gaussian noise times a smooth envelope (rest at both ends,
  C2-smooth so velocity and acceleration start and end at zero), scaled to a peak.
- :func:`load_motion_csv` reads a ``time_s,disp_mm`` CSV file.
- :class:`BaseMotion` holds a displacement history as a quintic spline: displacement,
  velocity and acceleration are the spline and its exact derivatives.
- :class:`ShearFrame` is a two-storey shear frame on the moving base. Its absolute floor
  displacements obey ``M xdd + C (xd - T xgd) + K (x - T xg) = 0`` (classical damping from
  the modal ratio), written in state space ``s' = A s + B u`` with ``s = (x1, x2, v1, v2)``
  and ``u = (xg, vg)``; it is integrated with a high-order dense-output solver, and the
  floor accelerations are ``A s + B u`` evaluated at the state (exact given the state).
- :class:`StructureMotion` ties them together: per target name (``ground``, ``table``,
  ``floor1``, ``floor2``), in-plane ``(x, y)`` displacement, velocity and acceleration.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stvision.errors import InputError, UserError

__all__ = [
    "BaseMotion",
    "ShearFrame",
    "StructureMotion",
    "Kinematics",
    "synthetic_ground_motion",
    "load_motion_csv",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Kinematics:
    """In-plane kinematics of one target at a set of times.

    Attributes
    ----------
    pos_mm, vel_mm_s, acc_mm_s2 : ndarray
        ``(N, 2)`` arrays of ``(x, y)`` in the world frame (x toward image-right, y up).
    """

    pos_mm: np.ndarray
    vel_mm_s: np.ndarray
    acc_mm_s2: np.ndarray


class BaseMotion:
    """A displacement history with exact derivatives (quintic interpolating spline).

    Parameters
    ----------
    t_s, disp_mm : array_like
        Strictly increasing sample times and displacements. Outside ``[t_s[0], t_s[-1]]``
        the motion holds its end values (velocity and acceleration zero).
    """

    def __init__(self, t_s: Sequence[float] | np.ndarray, disp_mm: Sequence[float] | np.ndarray):
        from scipy.interpolate import make_interp_spline

        t = np.asarray(t_s, dtype=np.float64).ravel()
        d = np.asarray(disp_mm, dtype=np.float64).ravel()
        if t.size != d.size or t.size < 6:
            raise InputError("a motion needs at least 6 (time, displacement) samples")
        if not np.all(np.isfinite(t)) or not np.all(np.isfinite(d)):
            raise InputError("motion samples must be finite numbers")
        if np.any(np.diff(t) <= 0):
            raise InputError("motion times must be strictly increasing")
        self.t_s = t
        self.disp_mm = d
        self._spl = make_interp_spline(t, d, k=5)
        self._d1 = self._spl.derivative(1)
        self._d2 = self._spl.derivative(2)

    @property
    def t_end_s(self) -> float:
        return float(self.t_s[-1])

    def _eval(self, spl: object, t_s: np.ndarray, outside: str) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64)
        out = spl(np.clip(t, self.t_s[0], self.t_s[-1]))  # type: ignore[operator]
        if outside == "zero":
            out = np.where((t < self.t_s[0]) | (t > self.t_s[-1]), 0.0, out)
        return np.asarray(out, dtype=np.float64)

    def position(self, t_s: np.ndarray | float) -> np.ndarray:
        """Displacement in mm at times ``t_s``."""
        return self._eval(self._spl, np.asarray(t_s), "hold")

    def velocity(self, t_s: np.ndarray | float) -> np.ndarray:
        """Velocity in mm/s (exact derivative of :meth:`position`)."""
        return self._eval(self._d1, np.asarray(t_s), "zero")

    def acceleration(self, t_s: np.ndarray | float) -> np.ndarray:
        """Acceleration in mm/s^2 (exact second derivative)."""
        return self._eval(self._d2, np.asarray(t_s), "zero")


def _smooth_envelope(
    t: np.ndarray, t0: float, rise: float, hold: float, decay: float
) -> np.ndarray:
    """C2-smooth envelope: sin^3 rise over ``rise`` s, 1 for ``hold`` s, sin^3 decay."""
    env = np.zeros_like(t)
    a = (t - t0) / rise
    m = (a >= 0) & (a < 1)
    env[m] = np.sin(0.5 * np.pi * a[m]) ** 3
    m = (t >= t0 + rise) & (t <= t0 + rise + hold)
    env[m] = 1.0
    b = (t - (t0 + rise + hold)) / decay
    m = (b > 0) & (b < 1)
    env[m] = np.cos(0.5 * np.pi * b[m]) ** 3
    return env


def synthetic_ground_motion(
    duration_s: float,
    seed: int = 0,
    peak_mm: float = 30.0,
    band_hz: tuple[float, float] = (0.3, 8.0),
    rest_s: float = 0.3,
    dt_s: float = 0.002,
) -> BaseMotion:
    """A seeded band-limited earthquake-like table displacement.

    Gaussian white noise is shaped in the frequency domain (acceleration roughly flat in
    ``band_hz``, steep roll-offs outside) and multiplied by
    a smooth envelope (rise 20 %, strong phase 35 %, decay 45 % of the shaking time) that is
    zero for ``rest_s`` at both ends, so displacement, velocity and acceleration start and
    end at exactly zero. The result is scaled so that ``max |disp| = peak_mm``.

    Parameters
    ----------
    duration_s : float
        Length of the record in s (the motion holds zero afterwards).
    seed : int
        Random seed (same seed, same record).
    peak_mm : float
        Peak absolute displacement in mm (0 gives a still table).
    band_hz : (float, float)
        Band in Hz of the motion (corner frequencies of the shaping filter).
    rest_s : float
        Time at rest at the start and at the end, in s.
    dt_s : float
        Sample interval of the underlying record (it is then splined).

    Returns
    -------
    BaseMotion
    """
    if not duration_s > 0:
        raise UserError(f"motion duration must be > 0 s, got {duration_s}")
    if peak_mm < 0:
        raise UserError(f"peak displacement must be >= 0 mm, got {peak_mm}")
    lo, hi = band_hz
    if not 0 < lo < hi:
        raise UserError(f"bad motion band {band_hz} Hz (need 0 < low < high)")
    n = int(np.ceil(duration_s / dt_s)) + 1
    t = np.arange(n) * dt_s
    rng = np.random.default_rng([int(seed), 0x5EED])
    # shape white noise in the frequency domain: acceleration roughly flat between the
    # corner frequencies (displacement ~ 1/f^2 above `corner`), steep roll-offs outside
    nfft = 1 << int(np.ceil(np.log2(n + int(8.0 / dt_s))))
    f = np.fft.rfftfreq(nfft, dt_s)
    corner = np.sqrt(lo * hi) / 2
    with np.errstate(divide="ignore"):
        hp = (f / lo) ** 4 / (1 + (f / lo) ** 4)
    shape = hp / (1 + (f / corner) ** 2) / np.sqrt(1 + (f / hi) ** 8)
    spec = (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size)) * shape
    filt = np.fft.irfft(spec, nfft)[:n]
    rest = min(rest_s, 0.25 * duration_s)
    shake = max(duration_s - 2 * rest, 1e-6)
    env = _smooth_envelope(t, rest, 0.2 * shake, 0.35 * shake, 0.45 * shake)
    d = filt * env
    m = np.max(np.abs(d))
    d = d * (peak_mm / m) if m > 0 else d
    return BaseMotion(t, d)


def load_motion_csv(path: str | Path) -> BaseMotion:
    """Read a ``time_s,disp_mm`` CSV file (header line required, ``#`` comments allowed).

    Raises
    ------
    InputError
        If the file is missing, lacks the columns, or has non-numeric, non-finite or
        non-increasing values (the message names the file and the line).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"motion file not found: {path}")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read motion file {path}: {exc}") from None
    rows = [
        (i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not rows:
        raise InputError(f"motion file {path} is empty")
    header = [h.strip() for h in rows[0][1].split(",")]
    if "time_s" not in header or "disp_mm" not in header:
        raise InputError(
            f"motion file {path}: header must name columns 'time_s' and 'disp_mm', got "
            f"{rows[0][1].strip()!r}"
        )
    it, idd = header.index("time_s"), header.index("disp_mm")
    t, d = [], []
    for lineno, ln in rows[1:]:
        cells = ln.split(",")
        try:
            t.append(float(cells[it]))
            d.append(float(cells[idd]))
        except (IndexError, ValueError):
            raise InputError(
                f"motion file {path}, line {lineno}: not two numbers: {ln!r}"
            ) from None
    t_arr, d_arr = np.asarray(t), np.asarray(d)
    if t_arr.size < 6:
        raise InputError(f"motion file {path}: needs at least 6 samples, has {t_arr.size}")
    if not (np.all(np.isfinite(t_arr)) and np.all(np.isfinite(d_arr))):
        raise InputError(f"motion file {path}: contains non-finite values")
    bad = np.flatnonzero(np.diff(t_arr) <= 0)
    if bad.size:
        raise InputError(
            f"motion file {path}: time_s must increase strictly (sample {bad[0] + 2} "
            f"t={t_arr[bad[0] + 1]} after t={t_arr[bad[0]]})"
        )
    return BaseMotion(t_arr, d_arr)


class ShearFrame:
    """A two-storey shear frame on a moving base (absolute floor coordinates).

    Give either masses and stiffnesses (and damping coefficients, or a modal damping ratio),
    or first-mode frequency, frequency ratio and damping ratio with unit-ratio masses.

    Parameters
    ----------
    m_kg : (m1, m2)
        Floor masses in kg.
    k_n_mm : (k1, k2)
        Storey stiffnesses in N/mm (storey 1 between base and floor 1).
    c_n_s_mm : (c1, c2), optional
        Storey damping in N s/mm. If None, classical (modal) damping with ``zeta`` in
        both modes is used.
    zeta : float
        Modal damping ratio (when ``c_n_s_mm`` is None).
    """

    def __init__(
        self,
        m_kg: tuple[float, float] = (20.0, 20.0),
        k_n_mm: tuple[float, float] | None = None,
        c_n_s_mm: tuple[float, float] | None = None,
        zeta: float = 0.02,
    ):
        m1, m2 = (float(v) for v in m_kg)
        if k_n_mm is None:
            k_n_mm = self._stiffness_for((m1, m2), 3.0)
        k1, k2 = (float(v) for v in k_n_mm)
        if min(m1, m2, k1, k2) <= 0:
            raise UserError("shear frame masses and stiffnesses must be > 0")
        # N/mm with mm displacement and kg mass: force N = kg m/s^2 = kg mm/s^2 / 1000
        M = np.diag([m1, m2])
        Kmm = 1000.0 * np.array([[k1 + k2, -k2], [-k2, k2]])  # kg/s^2
        if c_n_s_mm is None:
            if zeta < 0:
                raise UserError("damping ratio must be >= 0")
            w2, phi = np.linalg.eigh(
                np.linalg.solve(np.sqrt(M), np.linalg.solve(np.sqrt(M), Kmm).T)
            )
            w = np.sqrt(w2)
            # classical damping C = M^1/2 Phi diag(2 zeta w) Phi^T M^1/2
            Cmm = np.sqrt(M) @ phi @ np.diag(2 * zeta * w) @ phi.T @ np.sqrt(M)
        else:
            c1, c2 = (float(v) for v in c_n_s_mm)
            if min(c1, c2) < 0:
                raise UserError("shear frame damping must be >= 0")
            Cmm = 1000.0 * np.array([[c1 + c2, -c2], [-c2, c2]])
        self.M, self.K, self.C = M, Kmm, Cmm
        Minv = np.linalg.inv(M)
        # base coupling: storey 1 spring/dashpot attach floor 1 to the base
        kb = np.array([Kmm[0, 0] + Kmm[0, 1], 0.0])  # = k1 (kg/s^2)
        cb = np.array([Cmm[0, 0] + Cmm[0, 1], Cmm[1, 0] + Cmm[1, 1]])
        A = np.zeros((4, 4))
        A[:2, 2:] = np.eye(2)
        A[2:, :2] = -Minv @ Kmm
        A[2:, 2:] = -Minv @ Cmm
        B = np.zeros((4, 2))
        B[2:, 0] = Minv @ kb
        B[2:, 1] = Minv @ cb
        self.A, self.B = A, B

    @staticmethod
    def _stiffness_for(
        m_kg: tuple[float, float], f1_hz: float, ratio: float = 1.0
    ) -> tuple[float, float]:
        """Storey stiffnesses (k1 = k2 * ratio) giving first-mode frequency ``f1_hz``."""
        m1, m2 = m_kg
        # eigenvalues of M^-1 K for k2 = 1 N/mm, then scale
        Kt = 1000.0 * np.array([[ratio + 1.0, -1.0], [-1.0, 1.0]])
        w2 = np.sort(np.linalg.eigvals(np.linalg.solve(np.diag([m1, m2]), Kt)).real)
        s = (2 * np.pi * f1_hz) ** 2 / w2[0]
        return (ratio * s, s)

    @classmethod
    def from_frequencies(
        cls,
        f1_hz: float = 3.0,
        zeta: float = 0.02,
        m_kg: tuple[float, float] = (20.0, 20.0),
        stiffness_ratio: float = 1.0,
    ) -> ShearFrame:
        """Frame with first-mode frequency ``f1_hz`` (equal-ish storeys, ``k1 = ratio k2``)."""
        if not f1_hz > 0:
            raise UserError(f"first-mode frequency must be > 0 Hz, got {f1_hz}")
        return cls(m_kg, cls._stiffness_for(m_kg, f1_hz, stiffness_ratio), None, zeta)

    @property
    def frequencies_hz(self) -> np.ndarray:
        """Undamped natural frequencies in Hz (ascending)."""
        w2 = np.sort(np.linalg.eigvals(np.linalg.solve(self.M, self.K)).real)
        return np.sqrt(w2) / (2 * np.pi)

    def respond(self, base: BaseMotion, t_end_s: float | None = None) -> _FrameResponse:
        """Integrate the floors' absolute response to the base motion (at rest at t=0)."""
        from scipy.integrate import solve_ivp

        t0 = float(base.t_s[0])
        t1 = float(max(base.t_end_s, t_end_s or 0.0)) + 1e-9
        A, B = self.A, self.B
        x0 = float(base.position(t0))
        s0 = np.array([x0, x0, 0.0, 0.0])

        def rhs(t: float, s: np.ndarray) -> np.ndarray:
            u = np.array([float(base.position(t)), float(base.velocity(t))])
            return A @ s + B @ u

        f_max = float(self.frequencies_hz.max())
        sol = solve_ivp(
            rhs,
            (t0, t1),
            s0,
            method="DOP853",
            dense_output=True,
            rtol=1e-10,
            atol=1e-10,
            max_step=0.05 / f_max,
        )
        if not sol.success:  # pragma: no cover - defensive
            raise RuntimeError(f"shear-frame integration failed: {sol.message}")
        return _FrameResponse(self, base, sol.sol, t0, t1)


class _FrameResponse:
    """Dense floor response: absolute positions, velocities, accelerations (mm, s)."""

    def __init__(self, frame: ShearFrame, base: BaseMotion, dense: object, t0: float, t1: float):
        self.frame, self.base, self._dense, self.t0, self.t1 = frame, base, dense, t0, t1

    def state(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """State ``(N, 4)`` and its exact derivative ``A s + B u`` at times ``t_s``.

        Times outside the integrated span are clipped to it (at rest before the start).
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        tc = np.clip(t, self.t0, self.t1)
        s = np.asarray(self._dense(tc)).T  # type: ignore[operator]
        u = np.stack([self.base.position(tc), self.base.velocity(tc)], axis=1)
        sd = s @ self.frame.A.T + u @ self.frame.B.T
        return s, sd


class StructureMotion:
    """Kinematics of the scene's targets: ``ground`` (fixed), ``table``, ``floor1``, ``floor2``.

    Parameters
    ----------
    base : BaseMotion
        The table displacement (x, in the plane, toward image-right).
    frame : ShearFrame or None
        Floors' structure; None makes the floors move rigidly with the table.
    vertical : BaseMotion or None
        Optional vertical (y) table motion; the floors follow it rigidly (axially stiff).
    t_end_s : float or None
        Integrate the frame at least up to this time.
    """

    def __init__(
        self,
        base: BaseMotion,
        frame: ShearFrame | None = None,
        vertical: BaseMotion | None = None,
        t_end_s: float | None = None,
    ):
        self.base = base
        self.frame = frame
        self.vertical = vertical
        self._resp = frame.respond(base, t_end_s) if frame is not None else None

    names = ("ground", "table", "floor1", "floor2")

    def kinematics(self, name: str, t_s: np.ndarray | float) -> Kinematics:
        """Absolute in-plane kinematics of target ``name`` at times ``t_s`` (not re-zeroed)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        n = t.size
        pos, vel, acc = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2))
        if name == "ground":
            return Kinematics(pos, vel, acc)
        if name == "table" or self._resp is None:
            pos[:, 0] = self.base.position(t)
            vel[:, 0] = self.base.velocity(t)
            acc[:, 0] = self.base.acceleration(t)
        elif name in ("floor1", "floor2"):
            i = 0 if name == "floor1" else 1
            s, sd = self._resp.state(t)
            pos[:, 0], vel[:, 0], acc[:, 0] = s[:, i], s[:, 2 + i], sd[:, 2 + i]
        else:
            raise KeyError(f"unknown target {name!r} (ground, table, floor1, floor2)")
        if self.vertical is not None:
            pos[:, 1] = self.vertical.position(t)
            vel[:, 1] = self.vertical.velocity(t)
            acc[:, 1] = self.vertical.acceleration(t)
        return Kinematics(pos, vel, acc)
