"""Vectorised linear Kalman filter and Rauch-Tung-Striebel smoother (array in, array out).

The filter runs ``B`` independent problems at once that share their time axis and their
measurement rows (and usually their transition matrices) but have their own
measurements, measurement variances and process-noise scale: the ``B`` axis holds axes,
targets and candidate process-noise levels of a maximum-likelihood search, so that a
search costs about one pass of Python-level loop. Transitions and process noise may
also be given per problem (``(N, B, n, n)``): candidate models scored in one pass.
Measurements are scalar (one row ``h_k`` per step).

Conventions: step ``k`` first predicts from step ``k-1`` with ``F[k]`` and
``qscale * Qa[k] + Qc[k]`` (not at ``k = 0``, where the prior ``x0, P0`` applies), then
updates with ``z[k]`` where ``valid[k]``. This is filterpy's convention for
``KalmanFilter.rts_smoother`` (``Fs[k]`` moves step ``k-1`` to ``k``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ForwardPass", "kalman_forward", "rts_backward"]

LOG2PI = float(np.log(2.0 * np.pi))


@dataclass
class ForwardPass:
    """Output of :func:`kalman_forward`.

    ``xp, Pp`` predicted and ``xf, Pf`` filtered means ``(N, B, n)`` and covariances
    ``(N, B, n, n)`` (None when not stored). Likelihood sums run over the measurements
    after the first ``n_diffuse`` of each problem: ``sum_logS``, ``sum_nis`` (sum of
    nu^2 / S), ``m`` (their count).
    """

    xp: np.ndarray | None
    Pp: np.ndarray | None
    xf: np.ndarray | None
    Pf: np.ndarray | None
    sum_logS: np.ndarray
    sum_nis: np.ndarray
    m: np.ndarray
    nu: np.ndarray | None = None
    S: np.ndarray | None = None

    def loglik(self) -> np.ndarray:
        """Gaussian log-likelihood of the innovations, per problem ``(B,)``."""
        return -0.5 * (self.sum_logS + self.sum_nis + self.m * LOG2PI)

    def concentrated(self) -> tuple[np.ndarray, np.ndarray]:
        """Profile log-likelihood and ML scale ``c`` when all of R, Q, P0 scale with ``c``.

        Returns ``(loglik, c)``, each ``(B,)``.
        """
        m = np.maximum(self.m, 1)
        c = self.sum_nis / m
        c = np.maximum(c, 1e-300)
        ll = -0.5 * (self.sum_logS + m * np.log(c) + m + m * LOG2PI)
        return ll, c


_BLOCK_STEPS = 4096  # steps whose process noise / smoother gains are built at once


def kalman_forward(
    F: np.ndarray,
    Qa: np.ndarray,
    qscale: np.ndarray,
    H: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    valid: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    *,
    Qc: np.ndarray | None = None,
    store: bool = True,
    n_diffuse: int = 0,
    store_innovations: bool = False,
    qscale_t: np.ndarray | None = None,
) -> ForwardPass:
    """Run ``B`` scalar-measurement Kalman filters over ``N`` steps.

    Parameters
    ----------
    F, Qa : ndarray, shape (N, n, n) or (N, B, n, n)
        Transitions and unit process noise (``F[0]``, ``Qa[0]`` unused); shared by all
        problems, or one per problem (a batch of different models on one time grid, so
        that scoring ``B`` candidate models costs one pass).
    qscale : ndarray, shape (B,)
        Process-noise scale per problem.
    H : ndarray, shape (N, n) or (n,)
        Measurement row per step.
    z, R : ndarray, shape (N, B)
        Measurements and their variances.
    valid : ndarray of bool, shape (N, B)
        Whether ``z[k, b]`` is used.
    x0, P0 : ndarray, shapes (B, n), (B, n, n)
        Prior at step 0.
    Qc : ndarray, shape (N, n, n), optional
        Additional process noise not scaled by ``qscale``.
    store : bool
        Keep predicted and filtered moments (needed by the smoother).
    n_diffuse : int
        Number of first measurements per problem excluded from the likelihood.
    store_innovations : bool
        Keep innovations ``nu`` and their variances ``S`` ``(N, B)`` (NaN when unused).
    qscale_t : ndarray, shape (N, B), optional
        Per-step factor on ``qscale`` (a time-varying process-noise level: step ``k``
        predicts with ``qscale * qscale_t[k] * Qa[k]``).
    """
    N = z.shape[0]
    B = z.shape[1]
    n = x0.shape[1]
    H = np.asarray(H, dtype=float)
    # a constant unit measurement row (the usual h = e_j): P h and x h are slices
    unit = -1
    if H.ndim == 1 and np.count_nonzero(H) == 1 and H[np.flatnonzero(H)[0]] == 1.0:
        unit = int(np.flatnonzero(H)[0])
    H = np.broadcast_to(H, (N, n)) if H.ndim == 1 else H
    qs = np.asarray(qscale, dtype=float).reshape(B, 1, 1)
    batched = F.ndim == 4
    qst_all = (
        None if qscale_t is None else np.broadcast_to(np.asarray(qscale_t, dtype=float), (N, B))
    )

    def process_noise(k0: int, k1: int) -> np.ndarray:
        """Process noise of steps ``k0 .. k1 - 1``, ``(k1 - k0, B, n, n)`` (built per block
        of steps: all at once would take N B n^2 doubles, gigabytes for an hour)."""
        Qb = Qa[k0:k1] if Qa.ndim == 4 else Qa[k0:k1, None]
        if qst_all is not None:
            Qb = (qst_all[k0:k1, :, None, None] * qs) * Qb
        else:
            Qb = qs[None] * Qb
        if Qc is not None:
            Qb = Qb + (Qc[k0:k1] if Qc.ndim == 4 else Qc[k0:k1, None])
        return Qb

    valid = np.asarray(valid, dtype=bool)
    x = np.array(x0, dtype=float)
    P = np.array(P0, dtype=float)
    if store:
        xp = np.empty((N, B, n))
        Pp = np.empty((N, B, n, n))
        xf = np.empty((N, B, n))
        Pf = np.empty((N, B, n, n))
    else:
        xp = Pp = xf = Pf = None
    nu_all = np.zeros((N, B))
    S_all = np.ones((N, B))
    zz = np.where(valid, z, 0.0)
    Rv = np.where(valid, R, np.inf)  # infinite variance: no update where not valid
    any_valid = valid.any(axis=1)
    FT = np.swapaxes(F, -1, -2)
    Qblk = process_noise(0, 0)
    k_blk = 0
    for k in range(N):
        if k > 0:
            if batched:
                x = (x[:, None, :] @ FT[k])[:, 0]
            else:
                x = x @ FT[k]
            P = F[k] @ P @ FT[k]
            if k - k_blk >= len(Qblk):
                k_blk = k
                Qblk = process_noise(k, min(N, k + _BLOCK_STEPS))
            P += Qblk[k - k_blk]
        if store:
            xp[k] = x
            Pp[k] = P
        if any_valid[k]:
            if unit >= 0:
                Ph = P[:, :, unit]
                S = Ph[:, unit] + Rv[k]
                nu = zz[k] - x[:, unit]
            else:
                h = H[k]
                Ph = P @ h
                S = Ph @ h + Rv[k]
                nu = zz[k] - x @ h
            K = Ph / S[:, None]
            x = x + K * nu[:, None]
            P = P - K[:, :, None] * Ph[:, None, :]
            P += P.transpose(0, 2, 1)
            P *= 0.5
            nu_all[k] = nu
            S_all[k] = S
        if store:
            xf[k] = x
            Pf[k] = P
    count = np.cumsum(valid, axis=0) - 1
    use = valid & (count >= n_diffuse)
    S_use = np.where(use, S_all, 1.0)
    sum_logS = np.sum(np.log(S_use), axis=0)
    sum_nis = np.sum(np.where(use, nu_all * nu_all / S_use, 0.0), axis=0)
    m = np.sum(use, axis=0).astype(float)
    if store_innovations:
        nu_all = np.where(valid, nu_all, np.nan)
        S_all = np.where(valid, S_all, np.nan)
    else:
        nu_all = S_all = None
    return ForwardPass(xp, Pp, xf, Pf, sum_logS, sum_nis, m, nu_all, S_all)


def rts_backward(F: np.ndarray, fp: ForwardPass) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother over a stored :class:`ForwardPass`.

    Returns smoothed means ``(N, B, n)`` and covariances ``(N, B, n, n)``.
    """
    xp, Pp, xf, Pf = fp.xp, fp.Pp, fp.xf, fp.Pf
    if xp is None:
        raise ValueError("the forward pass was run with store=False")
    N = xf.shape[0]
    xs = xf.copy()
    Ps = Pf.copy()
    if N < 2:
        return xs, Ps
    # Smoother gains C_k = Pf_k F_{k+1}^T Pp_{k+1}^{-1}, a block of steps at once (they
    # depend only on the forward pass): C_k^T = solve(Pp_{k+1}, F_{k+1} Pf_k).
    for b1 in range(N - 1, 0, -_BLOCK_STEPS):
        b0 = max(0, b1 - _BLOCK_STEPS)  # gains of steps b0 .. b1 - 1
        Fb = F[b0 + 1 : b1 + 1]
        A = (Fb if F.ndim == 4 else Fb[:, None]) @ Pf[b0:b1]
        try:
            Ct = np.linalg.solve(Pp[b0 + 1 : b1 + 1], A)
        except np.linalg.LinAlgError:
            Ct = np.linalg.pinv(Pp[b0 + 1 : b1 + 1], hermitian=True) @ A
        C = np.swapaxes(Ct, -1, -2)
        for k in range(b1 - 1, b0 - 1, -1):
            Ck = C[k - b0]
            dx = xs[k + 1] - xp[k + 1]
            xs[k] = xf[k] + (Ck @ dx[..., None])[..., 0]
            dP = Ps[k + 1] - Pp[k + 1]
            Pk = Pf[k] + Ck @ dP @ Ct[k - b0]
            Ps[k] = 0.5 * (Pk + np.swapaxes(Pk, -1, -2))
    return xs, Ps
