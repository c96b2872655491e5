"""Vision + accelerometer fusion: a multi-rate Kalman filter and RTS smoother.

In the spirit of Smyth & Wu (2007, *Mech. Syst. Signal Process.* 21, 706-723): the
displacement measured at a low rate (here, by the camera) and the acceleration measured
at a high rate are combined in one state-space model sampled at the union of both time
axes; the smoothed output is drift-free in displacement (vision) and low-noise in
acceleration (accelerometer). Unlike Smyth & Wu, who use the acceleration as the model's
input, the acceleration is measured here, as a state of the kinematic model, so the
smoother also filters the accelerometer's noise above the motion's bandwidth; the
accelerometer's bias is a fourth state (a random walk).

State ``(p, v, a[, j], b)`` (``j`` the jerk, with the default ``cj`` model);
measurements ``z_vision = p + e_v`` at the camera's times and
``z_accel = a + b + e_a`` at the accelerometer's times mapped to the camera clock
(``t_camera = t_accel - clock_offset_s``).
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np

from stvision.estimate._kalman import Columns, StepTable, kalman_forward, kalman_smooth
from stvision.estimate._models import model_steps
from stvision.estimate.offline import Q_UNITS, EstimateResult, smooth

__all__ = ["fuse", "estimate_clock_offset", "accel_noise_std"]

log = logging.getLogger(__name__)

N_DIFFUSE = 10


def accel_noise_std(a_mm_s2: np.ndarray) -> float:
    """White-noise standard deviation of an accelerometer record, from third differences.

    The third difference of white noise has variance ``20 sigma**2``; a motion whose
    bandwidth is much lower than the sampling rate contributes little to it. A median
    absolute deviation makes it robust to spikes.
    """
    a = np.asarray(a_mm_s2, dtype=float)
    a = a[np.isfinite(a)]
    if a.size < 8:
        raise ValueError("too few accelerometer samples to estimate their noise")
    d3 = np.diff(a, 3)
    mad = 1.4826 * float(np.median(np.abs(d3 - np.median(d3))))
    return max(mad / np.sqrt(20.0), 1e-6)


def estimate_clock_offset(
    t_vision_s: np.ndarray,
    a_vision_mm_s2: np.ndarray,
    t_accel_s: np.ndarray,
    a_accel_mm_s2: np.ndarray,
    *,
    max_offset_s: float = 0.2,
    lowpass_hz: float | None = None,
) -> float:
    """Accelerometer clock minus camera clock, by cross-correlating accelerations.

    The accelerometer record is low-passed (zero phase) to ``lowpass_hz`` (default: 40 %
    of the camera rate), linearly interpolated at ``t_vision + tau`` for a grid of ``tau``
    (a quarter of the faster sampling period), and the correlation coefficient with the
    vision-derived acceleration is maximised; a parabola through the peak refines it.

    Returns
    -------
    float
        ``clock_offset_s`` such that the accelerometer's sample stamped ``t`` measured the
        motion at camera time ``t - clock_offset_s``.
    """
    from scipy.signal import butter, sosfiltfilt

    tv = np.asarray(t_vision_s, dtype=float)
    av = np.asarray(a_vision_mm_s2, dtype=float)
    ok = np.isfinite(tv) & np.isfinite(av)
    tv, av = tv[ok], av[ok]
    ta = np.asarray(t_accel_s, dtype=float)
    aa = np.asarray(a_accel_mm_s2, dtype=float)
    ok = np.isfinite(ta) & np.isfinite(aa)
    ta, aa = ta[ok], aa[ok]
    if tv.size < 16 or ta.size < 16:
        raise ValueError("too few samples to estimate the clock offset")
    dta = float(np.median(np.diff(ta)))
    dtv = float(np.median(np.diff(tv)))
    fs_a = 1.0 / dta
    fc = lowpass_hz if lowpass_hz is not None else 0.4 / dtv
    if fc < 0.45 * fs_a:
        sos = butter(4, fc, fs=fs_a, output="sos")
        aa = sosfiltfilt(sos, aa - np.mean(aa))
    step = 0.25 * min(dta, dtv)
    taus = np.arange(-max_offset_s, max_offset_s + 0.5 * step, step)
    inside = (tv - max_offset_s >= ta[0]) & (tv + max_offset_s <= ta[-1])
    if np.count_nonzero(inside) < 16:
        raise ValueError("the accelerometer and vision records overlap too little")
    tv, av = tv[inside], av[inside]
    av = av - av.mean()
    nv = np.sqrt(np.sum(av * av))

    def corr(tau: float) -> float:
        ai = np.interp(tv + tau, ta, aa)
        ai = ai - ai.mean()
        den = nv * np.sqrt(np.sum(ai * ai))
        return float(np.sum(av * ai) / den) if den > 0 else 0.0

    c = np.array([corr(tau) for tau in taus])
    i = int(np.argmax(c))
    tau = float(taus[i])
    if 0 < i < taus.size - 1:
        y0, y1, y2 = c[i - 1 : i + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            tau += 0.5 * step * (y0 - y2) / den
    else:
        log.warning("clock offset at the edge of the search range (+-%g s)", max_offset_s)
    log.info("clock offset %.6f s (correlation %.4f)", tau, c[i])
    return tau


def fuse(
    vision: tuple[np.ndarray, np.ndarray]
    | tuple[np.ndarray, np.ndarray, np.ndarray | float | None],
    accel: tuple[np.ndarray, np.ndarray],
    *,
    accel_sigma_mm_s2: float | None = None,
    clock_offset_s: float | Literal["auto"] = 0.0,
    model: Literal["ca", "cj", "singer"] = "cj",
    tau_s: float = 0.1,
    q: float | Literal["auto"] | None = "auto",
    bias_rw_mm_s2_rt_s: float = 1.0,
    bias_prior_std_mm_s2: float = 2000.0,
    t_out_s: np.ndarray | None = None,
    coast_s: float = 0.1,
    max_offset_s: float = 0.2,
    smoothed: bool = True,
) -> EstimateResult:
    """Fuse vision displacement with an accelerometer (one axis), output at the accelerometer rate.

    Parameters
    ----------
    vision : tuple
        ``(t_s, z_mm)`` or ``(t_s, z_mm, sigma_mm)``: camera times (camera clock), measured
        displacement (NaN = missing) and its standard deviation (None: estimated by
        maximum likelihood, as in :func:`~stvision.estimate.offline`).
    accel : tuple
        ``(t_s, a_mm_s2)``: accelerometer times on its own clock and acceleration.
    accel_sigma_mm_s2 : float, optional
        Accelerometer white-noise std per sample; default from the data
        (:func:`accel_noise_std`).
    clock_offset_s : float or "auto"
        Accelerometer clock minus camera clock; ``"auto"``: :func:`estimate_clock_offset`.
    model, tau_s : str, float
        Kinematic model of ``(p, v, a)`` as in :func:`~stvision.estimate.offline`.
    q : float, "auto" or None
        Process-noise PSD (white jerk, mm^2/s^5, for ``ca``; white snap, mm^2/s^7, for
        ``cj``); auto: maximum likelihood over the joint innovations.
    bias_rw_mm_s2_rt_s : float
        Bias random walk, mm/s^2 per sqrt(s) (its PSD is the square).
    bias_prior_std_mm_s2 : float
        Prior std of the bias.
    t_out_s : ndarray, optional
        Output times (camera clock); default the accelerometer's samples.
    coast_s : float
        Outputs farther than this from both a vision and an accelerometer sample are invalid.
    smoothed : bool
        RTS-smoothed (default) or causal filter output.

    Returns
    -------
    EstimateResult
        Arrays ``(M,)`` at the output times; ``bias_mm_s2`` and ``clock_offset_s`` set,
        ``q_psd`` the process-noise PSD used, ``sigma_mm`` the vision std per vision sample.
    """
    if len(vision) == 2:
        tv, zv = vision  # type: ignore[misc]
        sv = None
    else:
        tv, zv, sv = vision  # type: ignore[misc]
    tv = np.asarray(tv, dtype=float)
    zv = np.asarray(zv, dtype=float)
    ta = np.asarray(accel[0], dtype=float)
    aa = np.asarray(accel[1], dtype=float)
    if ta.shape != aa.shape or ta.ndim != 1:
        raise ValueError("accel must be (t_s, a_mm_s2) arrays of the same 1-D shape")
    if tv.shape != zv.shape or tv.ndim != 1:
        raise ValueError("vision must be 1-D arrays of one shape (one axis)")
    okv = np.isfinite(zv)
    oka = np.isfinite(aa) & np.isfinite(ta)
    ta, aa = ta[oka], aa[oka]
    if np.any(np.diff(ta) < 0):
        raise ValueError("accelerometer times must be non-decreasing")

    # 1. vision alone: its noise level (if unknown) and acceleration for the clock offset
    vis = smooth(tv, zv, sv, model=model, tau_s=tau_s)
    sig_v = vis.sigma_mm
    # 2. accelerometer noise
    sa = accel_noise_std(aa) if accel_sigma_mm_s2 is None else float(accel_sigma_mm_s2)
    # 3. clock offset
    if isinstance(clock_offset_s, str):
        if clock_offset_s != "auto":
            raise ValueError("clock_offset_s must be a number or 'auto'")
        mv = vis.valid & okv
        off = estimate_clock_offset(tv[mv], vis.a_mm_s2[mv], ta, aa, max_offset_s=max_offset_s)
    else:
        off = float(clock_offset_s)
    tac = ta - off
    # 4. merged event stream: kind 0 vision, 1 accel, 2 output only
    if t_out_s is None:
        tout = tac
        out_kind = 1
        tv_i = tv[okv]
        times = np.concatenate([tv_i, tac])
        kind = np.concatenate([np.zeros(tv_i.size, np.int8), np.ones(tac.size, np.int8)])
        val = np.concatenate([zv[okv], aa])
        var = np.concatenate([sig_v[okv] ** 2, np.full(tac.size, sa**2)])
    else:
        tout = np.asarray(t_out_s, dtype=float).reshape(-1)
        out_kind = 2
        tv_i = tv[okv]
        times = np.concatenate([tv_i, tac, tout])
        kind = np.concatenate(
            [
                np.zeros(tv_i.size, np.int8),
                np.ones(tac.size, np.int8),
                np.full(tout.size, 2, np.int8),
            ]
        )
        val = np.concatenate([zv[okv], aa, np.zeros(tout.size)])
        var = np.concatenate([sig_v[okv] ** 2, np.full(tac.size, sa**2), np.ones(tout.size)])
    order = np.lexsort((kind, times))
    times, kind, val, var = times[order], kind[order], val[order], var[order]
    del order
    # transitions and process noise once per distinct step (StepTables)
    dt = np.diff(times, prepend=times[0])
    F, Qa, Qc = _fusion_steps(model, dt, tau_s, bias_rw_mm_s2_rt_s**2)
    del dt
    n = F.shape[-1]
    h_vision = np.zeros(n)
    h_vision[0] = 1.0
    h_accel = np.zeros(n)
    h_accel[2] = h_accel[n - 1] = 1.0
    H = np.where((kind == 0)[:, None], h_vision, h_accel)
    meas = kind < 2

    # prior
    iv = int(np.flatnonzero(kind == 0)[0])
    ia = int(np.flatnonzero(kind == 1)[0])
    x0 = np.zeros(n)
    x0[0], x0[2] = val[iv], val[ia]
    vstd = max(5.0 * float(np.nanmax(np.abs(vis.v_mm_s))), 10.0)
    astd = max(5.0 * float(np.nanmax(np.abs(vis.a_mm_s2))), 1000.0)
    # position: diffuse (x0[0] only centres it): a prior of the first sample's variance
    # would count that sample twice and pull the record's start towards its noise
    pstd = max(float(np.ptp(val[kind == 0])), 1.0) + vstd * (times[iv] - times[0])
    stds = [pstd, vstd, astd]
    if n == 5:
        stds.append(astd * 2.0 * np.pi * 50.0)  # jerk: up to ~50 Hz content
    stds.append(bias_prior_std_mm_s2)
    P0 = np.diag(np.square(stds))

    # one column per input, viewed (not copied) by each of the B problems
    val_c, var_c, meas_c = val[:, None], var[:, None], meas[:, None]

    def per_problem(B: int) -> tuple:
        """``z, R, valid, x0, P0`` of ``B`` problems measured alike."""
        cols = np.zeros(B, dtype=np.intp)
        return (
            Columns(val_c, cols),
            Columns(var_c, cols),
            Columns(meas_c, cols),
            np.repeat(x0[None], B, axis=0),
            np.repeat(P0[None], B, axis=0),
        )

    def run(qs: np.ndarray):
        args = per_problem(qs.size)
        return kalman_forward(F, Qa, qs, H, *args, Qc=Qc, store=False, n_diffuse=N_DIFFUSE)

    dta = float(np.median(np.diff(tac))) if tac.size > 1 else 1e-3
    ex = 2 * (n - 1 - 2)  # the acceleration's spectrum falls as q / w**ex
    if q is None or (isinstance(q, str) and q == "auto"):
        # crossover of the acceleration spectrum q / w^ex with the accelerometer's noise
        # floor sa^2 dta: q = (2 pi f)^ex sa^2 dta; search f by maximum likelihood.
        def q_of(logf):
            return (2 * np.pi * np.exp(logf)) ** ex * sa**2 * dta

        coarse = np.linspace(np.log(0.5), np.log(0.5 / dta), 16)
        ll = run(q_of(coarse)).loglik()
        i = int(np.argmax(ll))
        fine = np.linspace(coarse[max(i - 1, 0)], coarse[min(i + 1, coarse.size - 1)], 7)
        llf = run(q_of(fine)).loglik()
        j = int(np.argmax(llf))
        th = fine[j]
        if 0 < j < fine.size - 1:
            y0, y1, y2 = llf[j - 1 : j + 2]
            den = y0 - 2 * y1 + y2
            if den < 0:
                th += 0.5 * (fine[1] - fine[0]) * (y0 - y2) / den
        if i in (0, coarse.size - 1):
            log.warning("fusion: ML jerk level at the edge of its search range")
        q_used = float(q_of(th))
    else:
        q_used = float(q)
    # final pass: the checkpointed smoother (no stored forward pass: its memory beyond
    # its outputs is a few blocks of moments, however long the record)
    args = per_problem(1)
    fp, xs, Pd = kalman_smooth(
        F, Qa, np.array([q_used]), H, *args, Qc=Qc, n_diffuse=N_DIFFUSE, smoothed=smoothed
    )
    sel = kind == out_kind  # accel outputs keep their order (times are non-decreasing)
    xo = xs[sel, 0]
    del xs
    std = np.sqrt(np.maximum(Pd[sel, 0], 0.0))
    del Pd
    to = times[sel]
    if out_kind == 2:
        back = np.argsort(np.argsort(tout, kind="stable"), kind="stable")
        xo, std, to = xo[back], std[back], to[back]
    valid = _near(to, tv[okv], coast_s) & _near(to, tac, coast_s)
    bias = xo[:, n - 1]
    bias_std = std[:, n - 1]
    nis = fp.sum_nis[0] / max(fp.m[0], 1)
    bw = float((q_used / (sa**2 * dta)) ** (1.0 / ex) / (2 * np.pi))
    log.info(
        "fusion: q %.4g %s (bandwidth %.3g Hz), accel sigma %.4g mm/s^2, offset %.6f s, "
        "bias %.4g mm/s^2, NIS %.3f",
        q_used,
        Q_UNITS[model],
        bw,
        sa,
        off,
        float(np.median(bias)),
        nis,
    )
    return EstimateResult(
        t_s=to,
        x_mm=xo[:, 0],
        v_mm_s=xo[:, 1],
        a_mm_s2=xo[:, 2],
        x_std_mm=std[:, 0],
        v_std_mm_s=std[:, 1],
        a_std_mm_s2=std[:, 2],
        valid=valid,
        model=f"{model}+bias",
        q_psd=q_used,
        sigma_mm=sig_v,
        bandwidth_hz=bw,
        loglik=float(fp.loglik()[0]),
        nis_mean=float(nis),
        smoothed=smoothed,
        bias_mm_s2=bias,
        bias_std_mm_s2=bias_std,
        clock_offset_s=off,
    )


def _fusion_steps(
    model: str, dt_s: np.ndarray, tau_s: float, bias_psd: float
) -> tuple[StepTable, StepTable, StepTable]:
    """:func:`~stvision.estimate._models.fusion_matrices` as
    :class:`~stvision.estimate._kalman.StepTable` s (the same matrices, each computed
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


def _near(t: np.ndarray, tm: np.ndarray, coast_s: float) -> np.ndarray:
    """Whether each ``t`` is within ``coast_s`` of some time in ``tm``."""
    tm = np.sort(np.asarray(tm, dtype=float))
    if tm.size == 0:
        return np.zeros(t.shape, dtype=bool)
    idx = np.searchsorted(tm, t)
    lo = tm[np.clip(idx - 1, 0, tm.size - 1)]
    hi = tm[np.clip(idx, 0, tm.size - 1)]
    d = np.minimum(np.abs(t - lo), np.abs(hi - t))
    return d <= coast_s + 1e-12
