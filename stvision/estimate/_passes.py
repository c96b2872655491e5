"""Filter passes over a prepared record: priors, the problems' arrays, the passes.

Every pass filters ``B`` problems at once, problem ``b`` being axis ``axes[b]`` of the
record with its own process-noise scale and measurement-variance factor (the candidates
of a noise search, or the chosen noise of each axis). The columns of the record are
viewed, not copied (:class:`~stvision.estimate._kalman.Columns`).
"""

from __future__ import annotations

import numpy as np

from stvision.estimate._kalman import (
    Columns,
    ForwardPass,
    KalmanProblem,
    StepTable,
    kalman_forward,
    kalman_smooth,
)
from stvision.estimate._models import MODELS, model_steps
from stvision.estimate._types import N_DIFFUSE, NoiseChoice, Prepared

__all__ = [
    "axis_priors",
    "filterpy_pass",
    "final_pass",
    "forward_pass",
    "kalman_problem",
    "measurement_row",
    "model_steps_of",
    "n_diffuse_of",
    "problem_priors",
]


def model_steps_of(rec: Prepared, model: str, tau_s: float) -> tuple[StepTable, StepTable]:
    """``F, Q1`` of ``model`` on the record's steps (``Q1`` for unit PSD)."""
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; expected one of {MODELS}")
    return model_steps(model, rec.dt_s, tau_s=tau_s)


def measurement_row(n_states: int) -> np.ndarray:
    """``h = e_0``: the position is measured."""
    h = np.zeros(n_states)
    h[0] = 1.0
    return h


def axis_priors(rec: Prepared, n_states: int) -> tuple[np.ndarray, np.ndarray]:
    """A nearly diffuse prior at step 0 per axis: means ``(D, n)``, covariances ``(D, n, n)``.

    The position starts at the first measurement, with the variance of the measurement
    (of the prepared variances) and of the motion until then; velocity and acceleration
    get twice the largest seen in the data's differences (at least 10 mm/s and
    1000 mm/s^2); higher derivatives up to a quarter of the sampling rate.
    """
    D = rec.n_axes
    x0 = np.zeros((D, n_states))
    P0 = np.zeros((D, n_states, n_states))
    for d in range(D):
        idx = np.flatnonzero(rec.measured[:, d])
        if idx.size == 0:
            P0[d] = np.diag(10.0 ** (6 + 2 * np.arange(n_states)))
            continue
        tm = rec.t_s[idx]
        zm = rec.z_mm[idx, d]
        v_std_mm_s, a_std_mm_s2 = _derivative_stds(tm, zm)
        lead_s = rec.t_s[idx[0]] - rec.t_s[0]
        x0[d, 0] = zm[0]
        p00 = (
            rec.var_mm2[idx[0], d]
            + (v_std_mm_s * lead_s) ** 2
            + (0.5 * a_std_mm_s2 * lead_s**2) ** 2
        )
        stds = [np.sqrt(p00), v_std_mm_s, a_std_mm_s2]
        while len(stds) < n_states:  # higher derivatives: up to a quarter of the sampling rate
            stds.append(stds[-1] * 2.0 * np.pi * 0.25 / rec.step_s)
        P0[d] = np.diag(np.square(stds[:n_states]))
    return x0, P0


def _derivative_stds(tm: np.ndarray, zm: np.ndarray) -> tuple[float, float]:
    """Prior stds of velocity (mm/s) and acceleration (mm/s^2) from the measurements."""
    v_std, a_std = 10.0, 1000.0
    if tm.size < 3:
        return v_std, a_std
    dtm = np.diff(tm)
    good = dtm > 0
    if not np.any(good):
        return v_std, a_std
    vel = np.diff(zm)[good] / dtm[good]
    v_std = max(v_std, 2.0 * float(np.max(np.abs(vel))))
    if vel.size >= 2:
        tv = 0.5 * (tm[1:] + tm[:-1])[good]
        dtv = np.diff(tv)
        g2 = dtv > 0
        if np.any(g2):
            acc = np.diff(vel)[g2] / dtv[g2]
            a_std = max(a_std, 2.0 * float(np.max(np.abs(acc))))
    return v_std, a_std


def problem_priors(
    rec: Prepared, r_scale: np.ndarray, axes: np.ndarray, n_states: int
) -> tuple[np.ndarray, np.ndarray]:
    """Prior of each problem: axis ``axes[b]``, measurement variances ``r_scale[b] * var``."""
    x0d, P0d = axis_priors(rec, n_states)
    x0 = x0d[axes].copy()
    P0 = P0d[axes].copy()
    # position variance: use the actual first-measurement variance of each problem
    for b, d in enumerate(axes):
        idx = np.flatnonzero(rec.measured[:, d])
        if idx.size:
            P0[b, 0, 0] += rec.var_mm2[idx[0], d] * r_scale[b] - rec.var_mm2[idx[0], d]
    return x0, P0


def kalman_problem(
    rec: Prepared,
    F: StepTable,
    Q1: StepTable,
    q_scale: np.ndarray,
    r_scale: np.ndarray,
    axes: np.ndarray,
    *,
    q_scale_t: np.ndarray | None = None,
) -> KalmanProblem:
    """The filter's problem for the axes ``axes`` (B,): process-noise PSD ``q_scale``
    (B,) times ``q_scale_t`` (N, B) when given (adaptive process noise), measurement
    variances ``r_scale`` (B,) times the prepared ones. The columns are not copied."""
    r_scale = np.asarray(r_scale, dtype=float)
    axes = np.asarray(axes, dtype=int)
    x0, P0 = problem_priors(rec, r_scale, axes, F.shape[-1])
    return KalmanProblem(
        F,
        Q1,
        q_scale,
        measurement_row(F.shape[-1]),
        Columns(rec.z_mm, axes),
        Columns(rec.var_mm2, axes, r_scale),
        Columns(rec.measured, axes),
        x0,
        P0,
        qscale_t=q_scale_t,
    )


def _n_diffuse(F: StepTable, n_diffuse: int | None) -> int:
    return max(N_DIFFUSE, F.shape[-1]) if n_diffuse is None else n_diffuse


def forward_pass(
    problem: KalmanProblem, *, n_diffuse: int | None = None, n_diffuse_alt: int | None = None
) -> ForwardPass:
    """The likelihood of a :func:`kalman_problem` (no moments stored).

    ``n_diffuse`` measurements are left out of the likelihood (default: the model's
    number of states, at least :data:`~stvision.estimate._types.N_DIFFUSE`);
    ``n_diffuse_alt``: also the likelihood after that many first measurements.
    :func:`final_pass` also smooths and returns the moments.
    """
    return kalman_forward(
        problem,
        store=False,
        n_diffuse=_n_diffuse(problem.F, n_diffuse),
        n_diffuse_alt=n_diffuse_alt,
    )


def final_pass(
    problem: KalmanProblem, *, smoothed: bool
) -> tuple[ForwardPass, np.ndarray, np.ndarray]:
    """:func:`forward_pass` with the moments: the smoothed (or filtered) means of position,
    velocity and acceleration ``(N, B, 3)`` and their variances ``(N, B, 3)``. The
    innovations are kept (``fp.nu``, ``fp.S``: the self-checks read them)."""
    return kalman_smooth(
        problem,
        n_diffuse=_n_diffuse(problem.F, None),
        smoothed=smoothed,
        states=3,
        store_innovations=True,
    )


def n_diffuse_of(F: StepTable) -> int:
    """Measurements left out of the likelihood (and of the checks) for the model ``F``."""
    return _n_diffuse(F, None)


def filterpy_pass(
    rec: Prepared, F: StepTable, Q1: StepTable, choice: NoiseChoice, *, smoothed: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Reference implementation with filterpy's KalmanFilter and RTS smoother.

    Returns the means ``(N, D, n)``, their variances ``(N, D, n)``, and per axis the
    log-likelihood and the mean normalised innovation squared ``(D,)``.
    """
    from filterpy.kalman import KalmanFilter

    N, D = rec.z_mm.shape
    n = F.shape[-1]
    xs = np.empty((N, D, n))
    Ps = np.empty((N, D, n, n))
    ll = np.zeros(D)
    nis = np.zeros(D)
    R_all = rec.var_mm2 * choice.r_scale[None, :]
    x0, P0 = problem_priors(rec, choice.r_scale, np.arange(D), n)
    F = F.dense()
    Q1 = Q1.dense()
    H = measurement_row(n)[None, :]
    n_diffuse = _n_diffuse(F, None)
    for d in range(D):
        kf = KalmanFilter(dim_x=n, dim_z=1)
        kf.x = x0[d].reshape(n, 1)
        kf.P = P0[d].copy()
        kf.H = H
        Qs = choice.q_psd[d] * Q1
        Xf = np.empty((N, n))
        Pf = np.empty((N, n, n))
        count = 0
        nsum, m = 0.0, 0
        for k in range(N):
            if k > 0:
                kf.predict(F=F[k], Q=Qs[k])
            if rec.measured[k, d]:
                kf.update(np.array([[rec.z_mm[k, d]]]), R=np.array([[R_all[k, d]]]), H=H)
                if count >= n_diffuse:
                    S = float(kf.S[0, 0])
                    y = float(kf.y[0, 0])
                    ll[d] += -0.5 * (np.log(2 * np.pi * S) + y * y / S)
                    nsum += y * y / S
                    m += 1
                count += 1
            Xf[k] = kf.x[:, 0]
            Pf[k] = kf.P
        nis[d] = nsum / max(m, 1)
        if smoothed:
            Xs, Pss, _, _ = kf.rts_smoother(Xf[:, :, None], Pf, Fs=list(F), Qs=list(Qs))
            xs[:, d] = Xs[:, :, 0]
            Ps[:, d] = Pss
        else:
            xs[:, d] = Xf
            Ps[:, d] = Pf
    return xs, np.diagonal(Ps, axis1=-2, axis2=-1), ll, nis
