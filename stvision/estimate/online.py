"""Online (causal) state estimation for live feedback: constant cost per step.

One :class:`OnlineEstimator` per target runs the kinematic Kalman filter of
:mod:`stvision.estimate` on both axes at once (small numpy arrays ``(2, n)``), predicts
to an arbitrary later time without changing its state (latency compensation), flags its
output invalid after ``coast_s`` without measurement and re-initialises when a target
comes back after ``reinit_s``. :class:`OnlineBank` holds one estimator per target.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable
from math import factorial

import numpy as np

from stvision.estimate._models import ORDER, car_system, van_loan
from stvision.estimate._types import EstimateResult, q_from_bandwidth
from stvision.records import PlanePoint, State, nan_state

__all__ = ["OnlineEstimator", "OnlineBank"]

log = logging.getLogger(__name__)


_AX = np.array([0, 1, 0, 1, 0, 1])
_ST = np.array([0, 0, 1, 1, 2, 2])
SS_RTOL = 1e-13  # fixed-gain steady state: covariance change below this (relative) ...
SS_STEPS = 8  # ... for this many consecutive steps


class _Discretiser:
    """``F(dt)``, ``Q1(dt)`` for one model, with a small cache of recent steps."""

    def __init__(self, model: str, tau_s: float, params: np.ndarray | None = None):
        if model not in ORDER:
            raise ValueError(f"unknown model {model!r}; expected one of {tuple(ORDER)}")
        self.model = model
        self.tau_s = tau_s
        self.systems = None
        if model == "car":
            if params is None:
                raise ValueError("the car model needs model_params (f1_hz, zeta1, f2_hz, zeta2)")
            pp = np.broadcast_to(np.asarray(params, dtype=float).reshape(-1, 4), (2, 4))
            self.systems = [car_system(pp[a]) for a in range(2)]
            self._A = np.stack([A for A, _ in self.systems])
            self._G = np.stack([G for _, G in self.systems])
            self._gridc: dict[int, tuple[np.ndarray, np.ndarray]] = {}
            self._I = np.eye(self._A.shape[-1])
            # rows 0..2 of I, A, A^2, A^3 (third-order Taylor step correction)
            A2 = self._A @ self._A
            self._I3 = self._I[:3]
            self._A1, self._A2, self._A3 = self._A[:, :3], A2[:, :3], (A2 @ self._A)[:, :3]
        n = ORDER[model]
        self.n = n
        i, j = np.indices((n, n))
        self._ef = np.maximum(j - i, 0).astype(float)
        self._cf = np.where(j >= i, 1.0 / np.vectorize(factorial)(np.maximum(j - i, 0)), 0.0)
        e = 2 * n - 1 - i - j
        self._eq = e.astype(float)
        self._cq = 1.0 / (
            np.vectorize(factorial)(n - 1 - i) * np.vectorize(factorial)(n - 1 - j) * e
        )
        self._ef3, self._cf3 = self._ef[:3], self._cf[:3]
        self._eq3 = np.diagonal(self._eq)[:3].copy()
        self._cq3 = np.diagonal(self._cq)[:3].copy()
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _grid(self, dq: float) -> tuple[np.ndarray, np.ndarray]:
        """``F, Q1`` of a 0.1 ms prediction-grid step (car), cached."""
        key = round(dq * 1e9)
        hit = self._cache.get(key)
        if hit is not None:
            return hit[0], hit[1]
        hit = self._gridc.get(key)
        if hit is None:
            if len(self._gridc) > 4096:
                self._gridc.clear()
            hit = self._gridc[key] = _van_loan_fast(self._A, self._G, dq)
        return hit

    def rows3(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """First three rows of ``F`` (``(2, 3, n)``, or ``(3, n)`` when both axes share
        it) and the diagonal of ``Q1`` there (``(2, 3)`` or ``(3,)``) for a prediction
        step ``dt`` (x, v, a only: what a prediction outputs).
        The same approximation as ``__call__(dt, exact=False)``."""
        key = round(dt * 1e9)
        hit = self._rows.get(key)
        if hit is not None:
            return hit
        if self.systems is not None and dt > 0 and key not in self._cache:
            dq = round(dt * 1e4) * 1e-4
            delta = dt - dq
            if dq > 0 and abs(delta) > 1e-9:
                Fq, Qq = self._grid(dq)
                d2 = delta * delta
                E3 = self._I3 + delta * self._A1 + (0.5 * d2) * self._A2
                E3 = E3 + (d2 * delta / 6.0) * self._A3
                return E3 @ Fq, np.diagonal(Qq, axis1=-2, axis2=-1)[:, :3]
        if self.systems is None and self.model != "singer":  # polynomial: closed form
            # (3, n) and (3,): they broadcast against both axes' (2, n) states
            return dt**self._ef3 * self._cf3, dt**self._eq3 * self._cq3
        F, Q, _ = self(dt)
        F3 = np.broadcast_to(F, (2, *F.shape[-2:]))[:, :3, :].copy()
        Qd = np.broadcast_to(np.diagonal(Q, axis1=-2, axis2=-1), (2, Q.shape[-1]))[:, :3].copy()
        if len(self._rows) > 4096:
            self._rows.clear()
        self._rows[key] = (F3, Qd)
        return F3, Qd

    def __call__(self, dt: float, exact: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``F``, ``Q1`` and ``F.T`` (contiguous) for the step ``dt``.

        ``exact=False`` (predictions): for ``car``, an uncached step may use the nearest
        0.1 ms grid step's ``Q1`` and a corrected ``F`` (relative error < 1e-7).
        """
        key = round(dt * 1e9)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        if self.systems is not None and dt > 0 and not exact:
            # car: a matrix exponential per new step is ~ms; steps off the cached ones
            # (e.g. wall-clock prediction horizons) use the nearest 0.1 ms grid step and
            # an exact-to-1e-8 Taylor correction F(dt) = F(dt_q) expm(A delta)
            dq = round(dt * 1e4) * 1e-4
            delta = dt - dq
            if dq > 0 and abs(delta) > 1e-9:
                Fq, Qq, _ = self(dq)
                Ad = self._A * delta
                E = self._I + Ad @ (self._I + Ad @ (self._I + Ad / 3.0) / 2.0)
                F = E @ Fq
                return F, Qq, np.ascontiguousarray(np.swapaxes(F, -1, -2))
        if self.systems is not None:  # one system per axis: (2, n, n)
            FQ = [van_loan(A, G, np.array([dt])) for A, G in self.systems]
            F = np.stack([f[0][0] for f in FQ])
            Q = np.stack([f[1][0] for f in FQ])
            if len(self._cache) > 4096:
                self._cache.clear()
            out = (F, Q, np.ascontiguousarray(np.swapaxes(F, -1, -2)))
            self._cache[key] = out
            return out
        if self.model == "singer":
            A = np.zeros((3, 3))
            A[0, 1] = A[1, 2] = 1.0
            A[2, 2] = -1.0 / self.tau_s
            F, Q = van_loan(A, np.array([[0.0], [0.0], [1.0]]), np.array([dt]))
            F, Q = F[0], Q[0]
        else:
            F = dt**self._ef * self._cf
            Q = dt**self._eq * self._cq
        if len(self._cache) > 256:
            self._cache.clear()
        out = (F, Q, np.ascontiguousarray(F.T))
        self._cache[key] = out
        return out


def _expm_batch(M: np.ndarray) -> np.ndarray:
    """``expm`` of a stack of small matrices: Taylor series (order 14) with scaling and
    squaring, plain matrix products (no LAPACK call: predictable cost per prediction)."""
    norm = float(np.max(np.sum(np.abs(M), axis=-2)))
    sq = max(0, int(np.ceil(np.log2(max(norm, 1e-300) / 0.25))))
    A = M / (2.0**sq)
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    E = eye + A / 14.0
    for k in range(13, 0, -1):
        E = eye + (A @ E) / k
    for _ in range(sq):
        E = E @ E
    return E


def _van_loan_fast(A: np.ndarray, G: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Van Loan's ``F, Q1`` for one step of each system in ``A (S, n, n)``, ``G (S, n, 1)``."""
    S, n, _ = A.shape
    M = np.zeros((S, 2 * n, 2 * n))
    M[:, :n, :n] = -A
    M[:, :n, n:] = G @ np.swapaxes(G, -1, -2)
    M[:, n:, n:] = np.swapaxes(A, -1, -2)
    E = _expm_batch(M * dt)
    F = np.swapaxes(E[:, n:, n:], -1, -2)
    Q = F @ E[:, :n, n:]
    return F, 0.5 * (Q + np.swapaxes(Q, -1, -2))


def _apply(x: np.ndarray, FT: np.ndarray) -> np.ndarray:
    """``x_a <- F_a x_a`` for both axes (``FT`` one ``(n, n)`` or per axis ``(2, n, n)``)."""
    if FT.ndim == 2:
        return x @ FT
    return (x[:, None, :] @ FT)[:, 0, :]


class OnlineEstimator:
    """Causal Kalman filter for one target, both axes.

    Parameters
    ----------
    target : str
        Target name put in the output states.
    model : {"cj", "ca", "singer", "car"}
        Kinematic model (see :mod:`stvision.estimate`).
    q : float or (float, float), optional
        Process-noise PSD per axis (units of :attr:`EstimateResult.q_units`). Default:
        from ``bandwidth_hz`` via :func:`~stvision.estimate.q_from_bandwidth`.
    bandwidth_hz, sigma_mm, rate_hz : float
        Equivalent bandwidth, nominal measurement std and frame rate that set the default
        ``q``. ``sigma_mm`` is also the measurement std when a point's ``cov_mm2`` is NaN.
    coast_s : float
        Output invalid once the last measurement is older than this.
    reinit_s : float
        A measurement after a loss longer than this re-initialises the filter.
    gate_nis : float, optional
        Reject a measurement whose normalised innovation squared (either axis) exceeds it.
    init_std : tuple of float
        Prior std of velocity (mm/s), acceleration (mm/s^2) and jerk (mm/s^3) at
        (re-)initialisation (higher derivatives of ``car``: 2 pi 60 Hz times the previous).
    tau_s : float
        Singer correlation time.
    model_params : array_like, optional
        ``car`` model: ``(f1_hz, zeta1, f2_hz, zeta2)``, one row or one per axis ``(2, 4)``
        (:attr:`EstimateResult.model_params`; :meth:`from_result` passes them).
    lag_frames : int
        0 (default): :meth:`update` returns the filtered (causal) state at the point's
        time. ``k > 0``: fixed-lag smoother; :meth:`update` returns the state ``k``
        updates back (time ``t - k dt``) smoothed with the ``k`` later measurements
        (a Rauch-Tung-Striebel pass over the last ``k + 1`` steps, cost ``O(k)`` per step);
        :meth:`predict` still extrapolates the filtered state to any later time (the
        alternative: no lag, filter accuracy). :meth:`lagged` gives the last lagged state.

    Notes
    -----
    ``F`` and ``Q`` are cached per distinct step (1 ns resolution), so at a constant frame
    interval a step costs a few small matrix products. Once the covariance has converged
    (same step and measurement variances, change below :data:`SS_RTOL` for
    :data:`SS_STEPS` steps) the filter runs on the fixed gain (the Riccati recursion's
    fixed point, exact to rounding) until the step, the variances or the gating change.
    :meth:`predict` computes only the position, velocity and acceleration rows.
    """

    def __init__(
        self,
        target: str = "",
        *,
        model: str = "cj",
        q: float | tuple[float, float] | None = None,
        bandwidth_hz: float = 12.0,
        sigma_mm: float = 0.02,
        rate_hz: float = 120.0,
        coast_s: float = 0.1,
        reinit_s: float = 0.5,
        gate_nis: float | None = None,
        init_std: tuple[float, ...] = (500.0, 2.0e4, 2.0e6),
        tau_s: float = 0.1,
        model_params: np.ndarray | None = None,
        lag_frames: int = 0,
    ) -> None:
        if int(lag_frames) != lag_frames or lag_frames < 0:
            raise ValueError(f"lag_frames must be an integer >= 0, got {lag_frames!r}")
        self.lag_frames = int(lag_frames)
        self._hist: deque = deque(maxlen=self.lag_frames + 1)
        self.target = target
        self.model = model
        self._disc = _Discretiser(model, tau_s, model_params)
        n = self._disc.n
        if q is None and model == "car":
            raise ValueError("the car model needs q (e.g. OnlineEstimator.from_result)")
        if q is None:
            qq = q_from_bandwidth(bandwidth_hz, sigma_mm, 1.0 / rate_hz, n)
            q = (qq, qq)
        qa = np.broadcast_to(np.asarray(q, dtype=float).reshape(-1), (2,))
        self.q = qa.copy()
        self._qcol = self.q.reshape(2, 1, 1)
        self._qrow = self.q.reshape(2, 1)
        self.sigma_mm = float(sigma_mm)
        self.coast_s = float(coast_s)
        self.reinit_s = float(reinit_s)
        self.gate_nis = gate_nis
        stds = [0.0, *init_std]
        while len(stds) < n:  # higher derivatives: up to ~60 Hz content
            stds.append(stds[-1] * 2.0 * np.pi * 60.0)
        self._p0 = np.square(np.array(stds, dtype=float)[:n])
        self._x = np.zeros((2, n))
        self._P = np.zeros((2, n, n))
        self._t = math.nan
        self._t_meas = math.nan
        self._frame = -1
        self.initialised = False
        self.n_rejected = 0
        self._key = None  # step of the cached F, Q (ns)
        self._FQ = None
        self._ss = None  # steady state: (rx, ry, Pp, K, S, Pf)
        self._Pf_prev = None
        self._n_same = 0

    @classmethod
    def from_result(cls, result: EstimateResult, target: str = "", **kwargs) -> OnlineEstimator:
        """An estimator tuned on an offline result (its model, ``q`` and median sigma)."""
        q = np.broadcast_to(np.asarray(result.q_psd, dtype=float).reshape(-1), (2,))
        kwargs.setdefault("sigma_mm", float(np.nanmedian(result.sigma_mm)))
        kwargs.setdefault("model", result.model.split("+")[0])
        if kwargs["model"] == "car" and result.model_params is not None:
            kwargs.setdefault("model_params", np.asarray(result.model_params, dtype=float))
        return cls(target, q=(float(q[0]), float(q[1])), **kwargs)

    @property
    def t_s(self) -> float:
        """Time of the current estimate (NaN before initialisation)."""
        return self._t

    @property
    def t_last_measurement_s(self) -> float:
        """Time of the last accepted measurement."""
        return self._t_meas

    def reset(self) -> None:
        """Forget everything; the next valid point initialises."""
        self.initialised = False
        self._t = self._t_meas = math.nan
        self._hist.clear()

    def lagged(self) -> State:
        """Fixed-lag smoothed state ``lag_frames`` updates back (the filtered state while
        fewer updates are buffered, or with ``lag_frames=0``)."""
        h = self._hist
        if not h:
            return nan_state(self._frame, self._t, self.target)
        if len(h) == 1 or self.lag_frames == 0:
            t, fr, _, _, x, P, _ = h[-1]
            return self._state(fr, t, x, P)
        # RTS backward over the buffer: entries (t, frame, xp, Pp, xf, Pf, F) where F moves
        # the previous entry to this one
        xs, Ps = h[-1][4], h[-1][5]
        for j in range(len(h) - 2, -1, -1):
            _, _, _, _, xf, Pf, _ = h[j]
            _, _, xp1, Pp1, _, _, F1 = h[j + 1]
            A = F1 @ Pf  # (2, n, n): C^T = solve(Pp1, F1 Pf)
            Ct = np.linalg.solve(Pp1, A)
            C = Ct.transpose(0, 2, 1)
            xs = xf + (C @ (xs - xp1)[..., None])[..., 0]
            Ps = Pf + C @ (Ps - Pp1) @ Ct
        t, fr = h[0][0], h[0][1]
        return self._state(fr, t, xs, 0.5 * (Ps + Ps.transpose(0, 2, 1)))

    def _init(self, t: float, z: np.ndarray, r: np.ndarray, frame: int) -> None:
        n = self._disc.n
        self._x = np.zeros((2, n))
        self._x[:, 0] = z
        p0 = self._p0.copy()
        self._P = np.zeros((2, n, n))
        for a in range(2):
            p0[0] = r[a]
            self._P[a] = np.diag(p0)
        self._t = self._t_meas = t
        self._frame = frame
        self.initialised = True
        self._ss = None
        self._Pf_prev = None
        self._n_same = 0

    def _measurement(self, point: PlanePoint) -> tuple[np.ndarray, np.ndarray] | None:
        if not point.valid:
            return None
        x, y = point.x_mm, point.y_mm
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        c = point.cov_mm2
        s2 = self.sigma_mm * self.sigma_mm
        try:
            rx, ry = c[0, 0], c[1, 1]
        except (TypeError, IndexError):
            rx = ry = s2
        if not (rx > 0):  # NaN or non-positive
            rx = s2
        if not (ry > 0):
            ry = s2
        return np.array((x, y)), np.array((rx, ry), dtype=float)

    def update(self, point: PlanePoint, *, output: bool = True) -> State | None:
        """Advance to ``point.t_s``, use the point if valid, and return the filtered state.

        ``output=False`` returns None and, in the steady state, skips building the state
        (a caller that only publishes :meth:`predict` ions saves its cost).
        """
        st = self._update(point, output)
        return st if output else None

    def _update(self, point: PlanePoint, output: bool) -> State | None:
        t = float(point.t_s)
        meas = self._measurement(point)
        if self.initialised and t < self._t - 1e-9:
            log.debug(
                "%s: point at %.6f s older than the state (%.6f s), dropped",
                self.target,
                t,
                self._t,
            )
            return self.predict(self._t, point.frame)
        if meas is not None and (not self.initialised or t - self._t_meas > self.reinit_s):
            if self.initialised:
                log.info(
                    "%s: re-initialised after %.3f s without measurement",
                    self.target,
                    t - self._t_meas,
                )
            self._init(t, meas[0], meas[1], point.frame)
            self._hist.clear()
            return self._out(point.frame, t, None, None, None)
        if not self.initialised:
            return nan_state(point.frame, t, self.target)
        F, key = self._advance(t, meas)
        self._frame = point.frame
        xp, Pp = self._x, self._P
        if meas is not None:
            z, r = meas
            ss = self._ss
            if key is not None and ss is not None and ss[0] == r[0] and ss[1] == r[1]:
                K, S, Pf = ss[3], ss[4], ss[5]
                nu = z - self._x[:, 0]
                if self.gate_nis is not None and np.any(nu * nu / S > self.gate_nis):
                    self.n_rejected += 1
                    self._ss = None
                else:
                    self._x = self._x + K * nu[:, None]
                    self._P = Pf
                    self._t_meas = t
                return self._out(point.frame, t, xp, Pp, F) if output or self.lag_frames else None
            P = self._P
            Ph = P[:, :, 0].copy()
            S = Ph[:, 0] + r
            nu = z - self._x[:, 0]
            if self.gate_nis is not None and np.any(nu * nu / S > self.gate_nis):
                self.n_rejected += 1
                self._ss = None
                self._Pf_prev = None
            else:
                K = Ph / S[:, None]
                self._x = self._x + K * nu[:, None]
                P = P - K[:, :, None] * Ph[:, None, :]
                self._P = 0.5 * (P + P.transpose(0, 2, 1))
                self._t_meas = t
                if key is not None:
                    self._track_convergence(key, r, Pp, K, S)
        else:
            self._ss = None
            self._Pf_prev = None
        return self._out(point.frame, t, xp, Pp, F) if output or self.lag_frames else None

    def _advance(self, t: float, meas) -> tuple[np.ndarray | None, int | None]:
        """Predict the state to ``t`` (no change when ``t`` is not later). Returns the
        step's transition ``F`` and the step in ns (None, None without a step)."""
        dt = t - self._t
        if not dt > 0:
            return None, None
        key = round(dt * 1e9)
        if key == self._key:
            F, Q, FT = self._FQ
        else:
            F, Q, FT = self._FQ = self._disc(dt)
            self._key = key
            self._ss = None
        self._x = _apply(self._x, FT)
        ss = self._ss
        if ss is not None and meas is not None and ss[0] == meas[1][0] and ss[1] == meas[1][1]:
            # steady state (same step and measurement variances, converged
            # covariance): the Riccati recursion is at its fixed point
            self._P = ss[2]
        else:
            self._P = F @ self._P @ FT + self._qcol * Q
        self._t = t
        return F, key

    def _track_convergence(self, key: int, r: np.ndarray, Pp, K, S) -> None:
        """Enter the fixed-gain steady state once the filtered covariance stops changing
        (to 1e-13 relative over :data:`SS_STEPS` steps of the same length and variances)."""
        prev = self._Pf_prev
        P = self._P
        if prev is not None and prev[0] == key and prev[1] == r[0] and prev[2] == r[1]:
            d = np.abs(P - prev[3])
            scale = np.sqrt(np.einsum("aii,ajj->aij", np.abs(P), np.abs(P)))
            if np.all(d <= SS_RTOL * scale):
                self._n_same += 1
                if self._n_same >= SS_STEPS:
                    self._ss = (float(r[0]), float(r[1]), Pp, K, S, P)
            else:
                self._n_same = 0
        else:
            self._n_same = 0
        self._Pf_prev = (key, float(r[0]), float(r[1]), P)

    def _out(self, frame: int, t: float, xp, Pp, F) -> State:
        if self.lag_frames == 0:
            return self._state(frame, t, self._x, self._P)
        if F is None:  # first point or no time step: restart the buffer here
            F = np.broadcast_to(np.eye(self._disc.n), (2, self._disc.n, self._disc.n))
            if self._hist and self._hist[-1][0] == t:
                self._hist.pop()
            xp, Pp = self._x, self._P
        elif F.ndim == 2:
            F = np.broadcast_to(F, (2, *F.shape))
        self._hist.append((t, frame, xp, Pp, self._x, self._P, F))
        return self.lagged()

    def predict(self, t_s: float, frame: int | None = None) -> State:
        """State predicted to ``t_s`` (>= the current time), without changing the filter."""
        fr = self._frame if frame is None else frame
        if not self.initialised:
            return nan_state(fr, t_s, self.target)
        dt = t_s - self._t
        if dt <= 0:
            return self._state(fr, t_s, self._x, self._P)
        F3, Qd3 = self._disc.rows3(dt)
        # only position, velocity and acceleration are output: first three rows of F
        x3 = (F3 @ self._x[:, :, None])[:, :, 0]
        pd = ((F3 @ self._P) * F3).sum(axis=-1) + self._qrow * Qd3
        return State(
            fr,
            t_s,
            self.target,
            *x3.T.reshape(-1).tolist(),
            np.sqrt(np.abs(pd.T.reshape(-1))),
            (t_s - self._t_meas) <= self.coast_s + 1e-12,
        )

    def _state(self, frame: int, t: float, x: np.ndarray, P: np.ndarray) -> State:
        # (x, y, vx, vy, ax, ay) order: axis index _AX, state index _ST
        std = np.sqrt(np.abs(P[_AX, _ST, _ST]))
        xs = x[_AX, _ST].tolist()
        return State(
            frame,
            t,
            self.target,
            xs[0],
            xs[1],
            xs[2],
            xs[3],
            xs[4],
            xs[5],
            std,
            (t - self._t_meas) <= self.coast_s + 1e-12,
        )


class OnlineBank:
    """One :class:`OnlineEstimator` per target, created on first sight.

    ``kwargs`` are passed to each estimator; ``per_target`` overrides them by name.
    """

    def __init__(self, per_target: dict[str, dict] | None = None, **kwargs) -> None:
        self._kwargs = kwargs
        self._per = per_target or {}
        self.estimators: dict[str, OnlineEstimator] = {}

    def _get(self, target: str) -> OnlineEstimator:
        est = self.estimators.get(target)
        if est is None:
            kw = {**self._kwargs, **self._per.get(target, {})}
            est = self.estimators[target] = OnlineEstimator(target, **kw)
        return est

    def update(self, points: Iterable[PlanePoint]) -> dict[str, State]:
        """Update with one frame's points; returns the filtered state per target."""
        return {p.target: self._get(p.target).update(p) for p in points}

    def predict(self, t_s: float, frame: int | None = None) -> dict[str, State]:
        """Every target's state predicted to ``t_s``."""
        return {name: est.predict(t_s, frame) for name, est in self.estimators.items()}
