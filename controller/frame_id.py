"""Online identification of the specimen frame and its predicted base shear.

The MRAC compensates the force the specimen exerts on the table. Fed back from the measured
floor accelerations, that compensation closes a loop through the specimen's lightly damped
modes, and any phase error of the (causal, noise-penalised) force inverse at a mode the
inner loop cannot follow makes the loop unstable (a frame 1.5-2x stiffer than the built-in
one, or with 0.4 % damping, diverged). Here the compensation is a *feedforward* instead: the
frame is identified online from what the feedback measures, the identified frame is driven
by the known reference (ahead by the feedback delay), and its predicted base shear is what
is compensated. No measured floor signal then enters the loop, so the compensation cannot
destabilise it; its accuracy is that of the identified frame.

Identification (a shear frame, floors bottom to top, ``d_0`` the table): the shear of
storey ``j`` (below floor ``j``) carries every floor above it::

    s_j = sum_{i >= j} m_i a_i = k_j (d_{j-1} - d_j) + c_j (v_{j-1} - v_j)

linear in ``[k_j, c_j]``: one two-parameter recursive least-squares problem per storey
(:class:`FrameIdentifier`), the masses ``m_i`` those the MRAC's table identifier estimates
(:mod:`controller.mrac`). Per storey, the regressors (a relative displacement and its
velocity) are in quadrature and never collinear, unlike a per-floor regression on the storeys
below and above, whose relative displacements are nearly proportional when a stiff frame moves
almost rigidly. Every signal passes the same band-pass (0.3 Hz high-pass against offsets and
drift, 20 Hz low-pass against noise) before the regression; the relation is algebraic, so
filtering all its terms alike keeps it. Springs and dashpots are kept non-negative.

:class:`FramePredictor` integrates ``x'' = -M^-1 C x' - M^-1 K x - 1 a_ref`` (exact
zero-order hold) and gives the absolute floor accelerations ``a_i = -(M^-1 K x + M^-1 C
x')_i``. Driven by the reference alone it would keep any error of its state (a lightly damped
mode rings for tens of seconds); :meth:`FramePredictor.correct` pulls its state toward the
measured relative floor motion slowly (time constant ``frame_sync_s`` of the MRAC, 0.5 s),
through the identified modes below ``sync_hz`` only (10 Hz: higher modes move little against
the sensor noise, and correcting them closed an unstable loop on a stiff five-storey frame).

References
----------
L. Ljung, *System Identification: Theory for the User*, 2nd ed., Prentice Hall, 1999,
sec. 11.2 (recursive least squares with forgetting). A. K. Chopra, *Dynamics of
Structures*, 4th ed., 2012, ch. 9 (shear buildings).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
import scipy.signal

__all__ = ["FrameIdentifier", "FramePredictor"]


class _VectorFilter:
    """The same discrete SOS filter applied to each entry of a vector signal."""

    def __init__(self, sos: np.ndarray, width: int) -> None:
        self.sos = np.asarray(sos, float)
        self.z = np.zeros((self.sos.shape[0], 2, width))

    def step(self, x: np.ndarray) -> np.ndarray:
        y = x
        for i, (b0, b1, b2, _, a1, a2) in enumerate(self.sos):
            z = self.z[i]
            out = b0 * y + z[0]
            z[0] = b1 * y - a1 * out + z[1]
            z[1] = b2 * y - a2 * out
            y = out
        return y


class FrameIdentifier:
    """Recursive least squares of each storey's stiffness and damping from its shear.

    Parameters
    ----------
    n_floors : int
    dt_s : float
        Sample period of :meth:`update`.
    forget_s : float
        Forgetting time constant.
    band_hz : (float, float)
        The band-pass applied to every signal before the regression.
    every : int
        The regression is updated every ``every`` samples (the forgetting accounts for it).
    """

    def __init__(
        self,
        n_floors: int,
        dt_s: float,
        forget_s: float = 30.0,
        band_hz: tuple[float, float] = (0.3, 20.0),
        every: int = 1,
    ) -> None:
        self.n = int(n_floors)
        n = self.n
        hp = scipy.signal.butter(1, band_hz[0], "highpass", fs=1 / dt_s, output="sos")
        lp = scipy.signal.butter(2, band_hz[1], "lowpass", fs=1 / dt_s, output="sos")
        # signals: d_0..d_n, v_0..v_n, a_1..a_n
        self._filt = _VectorFilter(np.vstack([hp, lp]), 3 * n + 2)
        # per storey: theta = [k_j, c_j] (N/m per kg of the masses' unit, see update);
        # covariance in the normalised units of the regressors
        self.theta = np.zeros((n, 2))
        self._p = np.tile(np.diag([1e12, 1e8]), (n, 1, 1))
        self._lam = math.exp(-every * dt_s / forget_s)
        self._p_max = np.array([1e12, 1e8])
        self.n_updates = 0

    def update(self, signals: np.ndarray, masses: np.ndarray, regress: bool = True) -> None:
        """One sample of ``signals`` = ``[d_0 .. d_n, v_0 .. v_n, a_1 .. a_n]`` (mm, mm/s,
        mm/s^2; index 0 the table, the floors' accelerations absolute), filtered always;
        when ``regress``, one least-squares update per storey ``j``: its shear
        ``s_j = sum_{i >= j} m_i a_i`` (``masses`` the current estimates) against
        ``[d_{j-1} - d_j, v_{j-1} - v_j]``."""
        n = self.n
        y = self._filt.step(signals)
        if not regress:
            return
        d, v, a = y[: n + 1], y[n + 1 : 2 * n + 2], y[2 * n + 2 :]
        shear = np.cumsum((masses * a)[::-1])[::-1]  # s_j, j = 1 .. n
        lam = self._lam
        for j in range(n):
            phi = np.array([d[j] - d[j + 1], v[j] - v[j + 1]])
            p = self._p[j]
            g = p @ phi
            k = g / (lam + phi @ g)
            th = self.theta[j] + k * (shear[j] - phi @ self.theta[j])
            th[0] = max(th[0], 0.0)  # a storey spring and dashpot are never negative
            th[1] = max(th[1], 0.0)
            self.theta[j] = th
            p = (p - np.outer(k, g)) / lam
            dg = np.diag(p)
            if np.any(dg > self._p_max):  # no excitation: stop forgetting
                p *= float(np.min(self._p_max / np.maximum(dg, 1e-300)))
            self._p[j] = 0.5 * (p + p.T)
        self.n_updates += 1

    def matrices(self, masses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The identified ``M^-1 K`` and ``M^-1 C`` (n x n, 1/s^2 and 1/s) for ``masses``."""
        n = self.n
        k = np.zeros((n, n))
        c = np.zeros((n, n))
        for j in range(n):
            for mat, val in ((k, self.theta[j, 0]), (c, self.theta[j, 1])):
                mat[j, j] += val
                if j > 0:
                    mat[j - 1, j - 1] += val
                    mat[j - 1, j] -= val
                    mat[j, j - 1] -= val
        minv = 1.0 / np.asarray(masses, float)[:, None]
        return minv * k, minv * c

    def modes(self, masses: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Identified natural frequencies (Hz) and damping ratios, ascending; None unless the
        identified frame is a plausible one (every mass and storey stiffness positive)."""
        m = np.asarray(masses, float)
        if np.any(m <= 0) or np.any(self.theta[:, 0] <= 0):
            return None
        mk, mc = self.matrices(m)
        n = self.n
        a = np.zeros((2 * n, 2 * n))
        a[:n, n:] = np.eye(n)
        a[n:, :n] = -mk
        a[n:, n:] = -mc
        lam = np.linalg.eigvals(a)
        if np.any(lam.real >= 0):
            return None
        lam = lam[lam.imag >= 0]
        lam = lam[np.argsort(np.abs(lam))]
        return np.abs(lam) / (2 * math.pi), -lam.real / np.abs(lam)


class FramePredictor:
    """The identified frame driven by the reference table acceleration (module docstring).

    :meth:`set_model` swaps the matrices (the state is kept), :meth:`step` advances one
    sample and returns the absolute floor accelerations, mm/s^2.
    """

    def __init__(self, n_floors: int, dt_s: float, sync_hz: float = 20.0) -> None:
        self.n = int(n_floors)
        self.dt_s = float(dt_s)
        self.sync_hz = float(sync_hz)
        self._proj = np.eye(self.n)
        self.model: tuple[np.ndarray, np.ndarray] | None = None
        self.x = np.zeros(2 * self.n)
        self._ad: np.ndarray | None = None
        self._bd = np.zeros(2 * self.n)
        self._c = np.zeros((self.n, 2 * self.n))

    @property
    def ready(self) -> bool:
        return self._ad is not None

    def set_model(self, mk: np.ndarray, mc: np.ndarray) -> None:
        """Use ``M^-1 K`` and ``M^-1 C`` (kept as :attr:`model`) from now on."""
        n = self.n
        self.model = (np.array(mk, float), np.array(mc, float))
        a = np.zeros((2 * n, 2 * n))
        a[:n, n:] = np.eye(n)
        a[n:, :n] = -mk
        a[n:, n:] = -mc
        b = np.zeros((2 * n, 1))
        b[n:, 0] = -1.0
        m = np.zeros((2 * n + 1, 2 * n + 1))
        m[: 2 * n, : 2 * n] = a * self.dt_s
        m[: 2 * n, 2 * n :] = b * self.dt_s
        e = scipy.linalg.expm(m)
        self._ad = e[: 2 * n, : 2 * n]
        self._bd = e[: 2 * n, 2 * n]
        self._c = np.hstack([-mk, -mc])
        # projection on the modes below sync_hz (the state correction acts on them only)
        w2, phi = np.linalg.eig(mk)
        keep = np.sqrt(np.maximum(w2.real, 0.0)) / (2 * math.pi) <= self.sync_hz
        phi = phi.real
        inv = np.linalg.pinv(phi)
        self._proj = phi[:, keep] @ inv[keep, :]

    def step(self, a_ref_mm_s2: float) -> np.ndarray:
        """Floor accelerations at this sample, then advance with ``a_ref`` held."""
        if self._ad is None:
            return np.zeros(self.n)
        out = self._c @ self.x
        self.x = self._ad @ self.x + self._bd * a_ref_mm_s2
        return out

    def correct(self, error: np.ndarray, gain: float) -> None:
        """Nudge the state by ``gain`` times ``error`` (measured minus predicted relative
        floor displacements and velocities, ``[x_1 .. x_n, x'_1 .. x'_n]``), projected on
        the identified modes below ``sync_hz``: the higher modes, whose relative motion is
        small against the sensor noise, are left to the model."""
        if self._ad is not None:
            n = self.n
            p = self._proj
            self.x[:n] += gain * (p @ error[:n])
            self.x[n:] += gain * (p @ error[n:])
