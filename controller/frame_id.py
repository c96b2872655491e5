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

from controller.linsys import series

__all__ = ["FrameIdentifier", "FramePredictor"]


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
        # signals: d_0..d_n, v_0..v_n, a_1..a_n; filtered in blocks (the samples between
        # two regressions), with the filter state carried over
        self._every = max(1, int(every))
        self._block_filter(np.vstack([hp, lp]), self._every)
        self._x = np.zeros((self._am.shape[0], 3 * n + 2))
        self._buf: list = []
        # per storey: theta = [k_j, c_j] (N/m and N s/m: kg mm/s^2 per mm, per mm/s) and
        # the 2 x 2 covariance [p00, p01, p11]
        self.theta = np.zeros((n, 2))
        self._p = [[1e12, 0.0, 1e8] for _ in range(n)]
        self._lam = math.exp(-every * dt_s / forget_s)
        self._p_max = (1e12, 1e8)
        self.n_updates = 0

    def update(self, signals, masses, regress: bool = True) -> None:
        """One sample of ``signals`` = ``[d_0 .. d_n, v_0 .. v_n, a_1 .. a_n]`` (mm, mm/s,
        mm/s^2; index 0 the table, the floors' accelerations absolute), filtered always;
        when ``regress``, one least-squares update per storey ``j``: its shear
        ``s_j = sum_{i >= j} m_i a_i`` (``masses`` the current estimates) against
        ``[d_{j-1} - d_j, v_{j-1} - v_j]``."""
        self._buf.append(signals.tolist() if isinstance(signals, np.ndarray) else list(signals))
        if not regress and len(self._buf) < self._every:
            return
        u = np.array(self._buf)
        if u.shape[0] != self._every:  # an irregular block: the filter sample by sample
            for row in u:
                y_row = self._c @ self._x + self._d * row
                self._x = self._a @ self._x + np.outer(self._b, row)
            y_arr = y_row
        else:
            y_arr = self._cy @ self._x + self._hy @ u
            self._x = self._am @ self._x + self._gx @ u
        self._buf = []
        if not regress:
            return
        y = y_arr.tolist()
        n = self.n
        d, v, a = y[: n + 1], y[n + 1 : 2 * n + 2], y[2 * n + 2 :]
        shear = [0.0] * n
        acc = 0.0
        for j in range(n - 1, -1, -1):  # s_j = sum_{i >= j} m_i a_i
            acc += float(masses[j]) * a[j]
            shear[j] = acc
        lam = self._lam
        th_all = self.theta
        pmax0, pmax1 = self._p_max
        for j in range(n):
            x0, x1 = d[j] - d[j + 1], v[j] - v[j + 1]
            p00, p01, p11 = self._p[j]
            g0, g1 = p00 * x0 + p01 * x1, p01 * x0 + p11 * x1
            den = lam + x0 * g0 + x1 * g1
            k0, k1 = g0 / den, g1 / den
            t0, t1 = float(th_all[j, 0]), float(th_all[j, 1])
            e = shear[j] - x0 * t0 - x1 * t1
            # a storey spring and dashpot are never negative
            th_all[j, 0] = max(t0 + k0 * e, 0.0)
            th_all[j, 1] = max(t1 + k1 * e, 0.0)
            p00, p01, p11 = (p00 - k0 * g0) / lam, (p01 - k0 * g1) / lam, (p11 - k1 * g1) / lam
            if p00 > pmax0 or p11 > pmax1:  # no excitation: stop forgetting
                sc = min(pmax0 / max(p00, 1e-300), pmax1 / max(p11, 1e-300))
                p00, p01, p11 = p00 * sc, p01 * sc, p11 * sc
            self._p[j] = [p00, p01, p11]
        self.n_updates += 1

    def _block_filter(self, sos: np.ndarray, m: int) -> None:
        """State space of the SOS chain, and its ``m``-sample block form: the last output
        ``y_{m-1} = cy x_0 + hy u`` and the next state ``x_m = am x_0 + gx u`` of a block of
        inputs ``u`` (m rows)."""
        sys = None
        for sec in sos:
            a_, b_, c_, d_ = scipy.signal.tf2ss(sec[:3], sec[3:])
            blk = (a_, b_.reshape(-1, 1), c_.reshape(1, -1), np.atleast_2d(d_))
            sys = blk if sys is None else series(sys, blk)
        a, b, c, d = sys
        self._a, self._b, self._c, self._d = a, b[:, 0], c[0], float(d[0, 0])
        ns = a.shape[0]
        pw = [np.eye(ns)]
        for _ in range(m):
            pw.append(a @ pw[-1])
        self._cy = c[0] @ pw[m - 1]
        self._hy = np.array([c[0] @ pw[m - 2 - j] @ b[:, 0] for j in range(m - 1)] + [d[0, 0]])
        self._am = pw[m]
        self._gx = np.column_stack([pw[m - 1 - j] @ b[:, 0] for j in range(m)])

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
        """Use ``M^-1 K`` and ``M^-1 C`` (kept as :attr:`model`) from now on (a change below
        1e-4 of the largest entry keeps the present discretisation)."""
        n = self.n
        if self.model is not None:
            scale = max(float(np.max(np.abs(mk))), 1e-12)
            if np.max(np.abs(mk - self.model[0])) < 1e-4 * scale and np.max(
                np.abs(mc - self.model[1])
            ) < 1e-4 * max(float(np.max(np.abs(mc))), 1e-12):
                return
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
            self.x = self.x + gain * np.concatenate([p @ error[:n], p @ error[n:]])
