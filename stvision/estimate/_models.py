"""Kinematic state-space models: discrete transition and process-noise matrices.

All builders are vectorised over an array of time steps ``dt_s`` (shape ``(N,)``) and
return ``(N, n, n)`` arrays. Process noise is returned for unit intensity: the caller
multiplies by the white-noise power spectral density ``q`` (mm^2/s^5 for jerk).

Models
------
``ca``
    Constant acceleration driven by white jerk of PSD ``q`` (the "white-noise jerk"
    model, Bar-Shalom et al. 2001, sec. 6.2.3). State ``(p, v, a)``.
``car``
    A continuous-time autoregressive model of order 6 whose acceleration is a stationary
    process with two damped second-order (resonant) factors: the position obeys
    ``s^2 (s^2 + 2 z1 w1 s + w1^2)(s^2 + 2 z2 w2 s + w2^2) p = w``, ``w`` white of PSD ``q``
    (mm^2/s^11). State: ``p`` and its first five derivatives (companion form), so position,
    velocity and acceleration stay the first three states. One pair can sit on a structural
    mode and the other shape the roll-off (a 4th-order Butterworth acceleration spectrum is
    the case ``w1 = w2``, ``z = 0.38, 0.92``).
``singer``
    Singer (1970): acceleration is a first-order Gauss-Markov process
    ``da/dt = -a/tau + w`` with ``w`` white of PSD ``q``; the acceleration's stationary
    variance is ``q * tau / 2``. State ``(p, v, a)``. Discretised with Van Loan's method.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from stvision.estimate._kalman import StepTable

__all__ = [
    "MODELS",
    "ORDER",
    "poly_matrices",
    "ca_matrices",
    "singer_matrices",
    "model_matrices",
    "fusion_matrices",
    "fusion_steps",
    "van_loan",
    "car_polynomial",
    "car_system",
    "car_matrices",
    "car_stationary_cov",
    "model_steps",
    "car_steps",
]

MODELS = ("ca", "cj", "singer", "car")
ORDER = {"ca": 3, "cj": 4, "singer": 3, "car": 6}
"""Number of kinematic states (the driving noise enters the derivative of that order)."""


def poly_matrices(dt_s: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Integrated white noise of order ``m`` (``m`` states, noise on the ``m``-th derivative).

    ``F[i, j] = T**(j-i) / (j-i)!`` and, for unit PSD,
    ``Q[i, j] = T**(2m-1-i-j) / ((m-1-i)! (m-1-j)! (2m-1-i-j))``.
    """
    from math import factorial

    dt = np.asarray(dt_s, dtype=float).reshape(-1)
    F = np.zeros((dt.size, m, m))
    Q = np.zeros((dt.size, m, m))
    for i in range(m):
        for j in range(m):
            if j >= i:
                F[:, i, j] = dt ** (j - i) / factorial(j - i)
            e = 2 * m - 1 - i - j
            Q[:, i, j] = dt**e / (factorial(m - 1 - i) * factorial(m - 1 - j) * e)
    return F, Q


def ca_matrices(dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Constant-acceleration (white jerk) model, closed form.

    Parameters
    ----------
    dt_s : ndarray, shape (N,)
        Time steps in seconds (may be zero).

    Returns
    -------
    F : ndarray, shape (N, 3, 3)
        Transition matrices.
    Q1 : ndarray, shape (N, 3, 3)
        Process noise for unit jerk PSD (multiply by ``q_mm2_s5``).
    """
    dt = np.asarray(dt_s, dtype=float).reshape(-1)
    n = dt.size
    one = np.ones(n)
    zero = np.zeros(n)
    F = np.stack(
        [
            np.stack([one, dt, 0.5 * dt**2], axis=-1),
            np.stack([zero, one, dt], axis=-1),
            np.stack([zero, zero, one], axis=-1),
        ],
        axis=-2,
    )
    d2, d3, d4, d5 = dt**2, dt**3, dt**4, dt**5
    Q = np.stack(
        [
            np.stack([d5 / 20.0, d4 / 8.0, d3 / 6.0], axis=-1),
            np.stack([d4 / 8.0, d3 / 3.0, d2 / 2.0], axis=-1),
            np.stack([d3 / 6.0, d2 / 2.0, dt], axis=-1),
        ],
        axis=-2,
    )
    return F, Q


def van_loan(A: np.ndarray, G: np.ndarray, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Discretise ``dx/dt = A x + G w`` (``w`` white, unit PSD) by Van Loan's method.

    Unique time steps are computed once (rounded to 1 ns), so regularly sampled data cost
    a handful of matrix exponentials.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    G : ndarray, shape (n, m)
    dt_s : ndarray, shape (N,)

    Returns
    -------
    F, Q1 : ndarray, shape (N, n, n)
    """
    F, Q = van_loan_steps(A, G, dt_s)
    return F.dense(), Q.dense()


def van_loan_steps(A: np.ndarray, G: np.ndarray, dt_s: np.ndarray) -> tuple[StepTable, StepTable]:
    """:func:`van_loan` as :class:`StepTable` s (one matrix per distinct step)."""
    dt = np.asarray(dt_s, dtype=float).reshape(-1)
    n = A.shape[0]
    key = np.round(dt * 1e9).astype(np.int64)
    uniq, inv = np.unique(key, return_inverse=True)
    du = np.zeros(uniq.size)  # a representative (exact) step for each unique key
    du[inv] = dt
    M = np.zeros((uniq.size, 2 * n, 2 * n))
    M[:, :n, :n] = -A
    M[:, :n, n:] = G @ G.T
    M[:, n:, n:] = A.T
    E = expm(M * du[:, None, None])
    Fu = np.swapaxes(E[:, n:, n:], -1, -2)
    Qu = Fu @ E[:, :n, n:]
    Qu = 0.5 * (Qu + np.swapaxes(Qu, -1, -2))
    return StepTable(Fu, inv), StepTable(Qu, inv)


def singer_matrices(dt_s: np.ndarray, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Singer model (acceleration as first-order Gauss-Markov with time constant ``tau_s``).

    Returns ``F, Q1`` as :func:`ca_matrices`; ``Q1`` is for unit PSD of the driving noise.
    """
    return van_loan(*_singer_system(tau_s), dt_s)


def _singer_system(tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    if not tau_s > 0:
        raise ValueError(f"singer tau_s must be > 0, got {tau_s}")
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau_s]])
    G = np.array([[0.0], [0.0], [1.0]])
    return A, G


def car_polynomial(params: np.ndarray) -> np.ndarray:
    """Coefficients (highest power first, monic, degree 6) of the ``car`` model's polynomial.

    ``params = (f1_hz, zeta1, f2_hz, zeta2)``.
    """
    f1, z1, f2, z2 = (float(v) for v in np.asarray(params, dtype=float).reshape(4))
    w1, w2 = 2.0 * np.pi * f1, 2.0 * np.pi * f2
    pairs = np.polymul([1.0, 2.0 * z1 * w1, w1 * w1], [1.0, 2.0 * z2 * w2, w2 * w2])
    return np.polymul([1.0, 0.0, 0.0], pairs)


def car_system(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(A, G)`` of the ``car`` model in companion form (state = derivatives of p)."""
    c = car_polynomial(params)
    n = c.size - 1
    A = np.zeros((n, n))
    A[np.arange(n - 1), np.arange(1, n)] = 1.0
    A[-1, :] = -c[1:][::-1]
    G = np.zeros((n, 1))
    G[-1, 0] = 1.0
    return A, G


def car_matrices(dt_s: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``F, Q1`` of the ``car`` model (``Q1`` for unit PSD of the driving noise)."""
    A, G = car_system(params)
    return van_loan(A, G, dt_s)


def car_stationary_cov(params: np.ndarray, q: float) -> np.ndarray:
    """Stationary covariance of acceleration and its next three derivatives in ``car``.

    The acceleration obeys the stable fourth-order part of the model,
    ``(s^2 + 2 z1 w1 s + w1^2)(s^2 + 2 z2 w2 s + w2^2) a = w`` with ``w`` white of PSD
    ``q``, so it has a finite stationary covariance: the solution of the Lyapunov equation
    ``A P + P A^T + q e e^T = 0`` (``A``: companion matrix of that factor). Position and
    velocity, its integrals, have none. Entry ``(i, j)`` is in mm^2 / s^(4 + i + j).
    """
    from scipy.linalg import solve_continuous_lyapunov

    A, G = car_system(params)
    A4 = A[2:, 2:]
    G4 = G[2:]
    P = solve_continuous_lyapunov(A4, -float(q) * (G4 @ G4.T))
    return 0.5 * (P + P.T)


def car_steps(dt_s: np.ndarray, params: np.ndarray) -> tuple[StepTable, StepTable]:
    """:func:`car_matrices` as :class:`StepTable` s (one matrix per distinct step)."""
    A, G = car_system(params)
    return van_loan_steps(A, G, dt_s)


def model_matrices(
    model: str, dt_s: np.ndarray, *, tau_s: float = 0.1, params: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Dispatch on ``model`` (``"ca"``, ``"cj"``, ``"singer"``, ``"car"`` with ``params``)."""
    if model == "car":
        if params is None:
            raise ValueError("the car model needs params (f1_hz, zeta1, f2_hz, zeta2)")
        return car_matrices(dt_s, params)
    if model == "ca":
        return ca_matrices(dt_s)
    if model == "cj":
        return poly_matrices(dt_s, 4)
    if model == "singer":
        return singer_matrices(dt_s, tau_s)
    raise ValueError(f"unknown model {model!r}; expected one of {MODELS}")


def model_steps(
    model: str, dt_s: np.ndarray, *, tau_s: float = 0.1, params: np.ndarray | None = None
) -> tuple[StepTable, StepTable]:
    """:func:`model_matrices` as :class:`StepTable` s: the same matrices per step, each
    computed once per distinct step (memory that does not grow with the record)."""
    if model == "car":
        if params is None:
            raise ValueError("the car model needs params (f1_hz, zeta1, f2_hz, zeta2)")
        return car_steps(dt_s, params)
    if model == "singer":
        return van_loan_steps(*_singer_system(tau_s), dt_s)
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; expected one of {MODELS}")
    # ca, cj: closed forms, elementwise in the step: computed on the distinct steps
    dt = np.asarray(dt_s, dtype=float).reshape(-1)
    u, inv = np.unique(dt, return_inverse=True)
    F, Q = model_matrices(model, u, tau_s=tau_s)
    return StepTable(F, inv), StepTable(Q, inv)


def fusion_matrices(
    model: str, dt_s: np.ndarray, *, tau_s: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four-state model ``(p, v, a, b)`` for accelerometer fusion.

    ``(p, v, a)`` follows ``model``; ``b`` (the accelerometer's bias) is a random walk.

    Returns
    -------
    F : (N, 4, 4)
    Qa : (N, 4, 4)
        Kinematic process noise for unit jerk PSD.
    Qb : (N, 4, 4)
        Bias process noise for unit bias random-walk PSD ((mm/s^2)^2/s).
    """
    F3, Q3 = model_matrices(model, dt_s, tau_s=tau_s)
    n, k = F3.shape[0], F3.shape[1]
    F = np.zeros((n, k + 1, k + 1))
    F[:, :k, :k] = F3
    F[:, k, k] = 1.0
    Qa = np.zeros((n, k + 1, k + 1))
    Qa[:, :k, :k] = Q3
    Qb = np.zeros((n, k + 1, k + 1))
    Qb[:, k, k] = np.asarray(dt_s, dtype=float).reshape(-1)
    return F, Qa, Qb


def fusion_steps(
    model: str, dt_s: np.ndarray, tau_s: float, bias_psd: float
) -> tuple[StepTable, StepTable, StepTable]:
    """:func:`fusion_matrices` as :class:`StepTable` s (the same matrices, each computed
    once per distinct step; the bias noise times ``bias_psd``): ``F, Qa, Qc``.
    """
    F3, Q3 = model_steps(model, dt_s, tau_s=tau_s)
    t, k = F3.table.shape[0], F3.table.shape[1]
    F = np.zeros((t, k + 1, k + 1))
    F[:, :k, :k] = F3.table
    F[:, k, k] = 1.0
    Qa = np.zeros((t, k + 1, k + 1))
    Qa[:, :k, :k] = Q3.table
    # the bias noise is the step itself: a table of exact steps (singer's groups steps
    # that agree to 1 ns)
    u, inv = np.unique(np.asarray(dt_s, dtype=float).reshape(-1), return_inverse=True)
    Qc = np.zeros((u.size, k + 1, k + 1))
    Qc[:, k, k] = u
    return StepTable(F, F3.index), StepTable(Qa, Q3.index), StepTable(bias_psd * Qc, inv)
