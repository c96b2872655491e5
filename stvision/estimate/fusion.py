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
from dataclasses import dataclass
from typing import Literal

import numpy as np

from stvision.estimate._kalman import (
    Columns,
    ForwardPass,
    KalmanProblem,
    StepTable,
    kalman_smooth,
)
from stvision.estimate._models import fusion_steps
from stvision.estimate._passes import forward_pass
from stvision.estimate._tune import refine_peak
from stvision.estimate._types import Q_UNITS, EstimateResult
from stvision.estimate.offline import smooth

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
    ta, aa = _accel_arrays(accel)
    tv, zv, sv = _vision_arrays(vision)
    okv = np.isfinite(zv)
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
    # 4. merged event stream, one state-space model over it
    ev = _Events.merge(tv[okv], zv[okv], sig_v[okv] ** 2, tac, aa, sa**2, t_out_s)
    fm = _FusionModel.build(ev, vis, model, tau_s, bias_rw_mm_s2_rt_s, bias_prior_std_mm_s2)
    # 5. process noise, then the final pass
    dta = float(np.median(np.diff(tac))) if tac.size > 1 else 1e-3
    ex = 2 * (fm.n_states - 1 - 2)  # the acceleration's spectrum falls as q / w**ex
    if q is None or (isinstance(q, str) and q == "auto"):
        q_used = _search_q(fm, sa, dta, ex)
    else:
        q_used = float(q)
    out = _Outputs.smooth(fm, q_used, smoothed=smoothed)
    valid = _near(out.t_s, tv[okv], coast_s) & _near(out.t_s, tac, coast_s)
    bw = float((q_used / (sa**2 * dta)) ** (1.0 / ex) / (2 * np.pi))
    log.info(
        "fusion: q %.4g %s (bandwidth %.3g Hz), accel sigma %.4g mm/s^2, offset %.6f s, "
        "bias %.4g mm/s^2, NIS %.3f",
        q_used,
        Q_UNITS[model],
        bw,
        sa,
        off,
        float(np.median(out.bias)),
        out.nis,
    )
    return EstimateResult(
        t_s=out.t_s,
        x_mm=out.x[:, 0],
        v_mm_s=out.x[:, 1],
        a_mm_s2=out.x[:, 2],
        x_std_mm=out.std[:, 0],
        v_std_mm_s=out.std[:, 1],
        a_std_mm_s2=out.std[:, 2],
        valid=valid,
        model=f"{model}+bias",
        q_psd=q_used,
        sigma_mm=sig_v,
        bandwidth_hz=bw,
        loglik=float(out.fp.loglik()[0]),
        nis_mean=float(out.nis),
        smoothed=smoothed,
        bias_mm_s2=out.bias,
        bias_std_mm_s2=out.bias_std,
        clock_offset_s=off,
    )


def _vision_arrays(vision) -> tuple[np.ndarray, np.ndarray, np.ndarray | float | None]:
    """``(t_s, z_mm, sigma_mm or None)`` of ``fuse``'s ``vision`` (one axis)."""
    if len(vision) == 2:
        tv, zv = vision
        sv = None
    else:
        tv, zv, sv = vision
    tv = np.asarray(tv, dtype=float)
    zv = np.asarray(zv, dtype=float)
    if tv.shape != zv.shape or tv.ndim != 1:
        raise ValueError("vision must be 1-D arrays of one shape (one axis)")
    return tv, zv, sv


def _accel_arrays(accel) -> tuple[np.ndarray, np.ndarray]:
    """The finite samples ``(t_s, a_mm_s2)`` of ``fuse``'s ``accel``."""
    ta = np.asarray(accel[0], dtype=float)
    aa = np.asarray(accel[1], dtype=float)
    if ta.shape != aa.shape or ta.ndim != 1:
        raise ValueError("accel must be (t_s, a_mm_s2) arrays of the same 1-D shape")
    oka = np.isfinite(aa) & np.isfinite(ta)
    ta, aa = ta[oka], aa[oka]
    if np.any(np.diff(ta) < 0):
        raise ValueError("accelerometer times must be non-decreasing")
    return ta, aa


VISION, ACCEL, OUTPUT = 0, 1, 2
"""Kinds of events: a vision measurement, an accelerometer measurement, an output time."""


@dataclass(frozen=True)
class _Events:
    """The merged event stream on the camera clock, in time order (vision first among
    events at one time)."""

    times_s: np.ndarray
    kind: np.ndarray  # VISION, ACCEL or OUTPUT (int8)
    value: np.ndarray  # mm (vision), mm/s^2 (accel), 0 (output)
    var: np.ndarray  # their variances
    out_kind: int  # the kind whose times are the output: ACCEL, or OUTPUT when given
    t_out_s: np.ndarray  # the output times as requested (accel: its times)

    @classmethod
    def merge(cls, tv, zv, var_vision_mm2, tac, aa, var_accel: float, t_out_s) -> _Events:
        """Vision samples ``tv, zv`` (their variances ``var_vision_mm2``), accelerometer
        samples ``aa`` at camera times ``tac`` (variance ``var_accel``, (mm/s^2)^2), and
        the output times ``t_out_s`` (None: the accelerometer's)."""
        times = [tv, tac]
        kind = [np.zeros(tv.size, np.int8), np.ones(tac.size, np.int8)]
        value = [zv, aa]
        var = [var_vision_mm2, np.full(tac.size, var_accel)]
        if t_out_s is None:
            tout, out_kind = tac, ACCEL
        else:
            tout, out_kind = np.asarray(t_out_s, dtype=float).reshape(-1), OUTPUT
            times.append(tout)
            kind.append(np.full(tout.size, OUTPUT, np.int8))
            value.append(np.zeros(tout.size))
            var.append(np.ones(tout.size))
        times, kind = np.concatenate(times), np.concatenate(kind)
        value, var = np.concatenate(value), np.concatenate(var)
        order = np.lexsort((kind, times))
        return cls(times[order], kind[order], value[order], var[order], out_kind, tout)


@dataclass(frozen=True)
class _FusionModel:
    """The state-space model over the events: steps, measurement rows and prior."""

    F: StepTable
    Qa: StepTable
    Qc: StepTable
    H: np.ndarray  # (N, n): position for vision, acceleration + bias for accel
    measured: np.ndarray  # (N,) bool
    x0: np.ndarray
    P0: np.ndarray
    ev: _Events

    @property
    def n_states(self) -> int:
        return self.F.shape[-1]

    @classmethod
    def build(
        cls,
        ev: _Events,
        vis: EstimateResult,
        model: str,
        tau_s: float,
        bias_rw_mm_s2_rt_s: float,
        bias_prior_std_mm_s2: float,
    ) -> _FusionModel:
        # transitions and process noise once per distinct step (StepTables)
        dt = np.diff(ev.times_s, prepend=ev.times_s[0])
        F, Qa, Qc = fusion_steps(model, dt, tau_s, bias_rw_mm_s2_rt_s**2)
        n = F.shape[-1]
        h_vision = np.zeros(n)
        h_vision[0] = 1.0
        h_accel = np.zeros(n)
        h_accel[2] = h_accel[n - 1] = 1.0
        H = np.where((ev.kind == VISION)[:, None], h_vision, h_accel)
        x0, P0 = _fusion_prior(ev, vis, n, bias_prior_std_mm_s2)
        return cls(F, Qa, Qc, H, ev.kind < OUTPUT, x0, P0, ev)

    def problem(self, qs: np.ndarray) -> KalmanProblem:
        """``B = qs.size`` problems measured alike, with process-noise scales ``qs``: one
        column per input, viewed (not copied) by each of them."""
        B = qs.size
        cols = np.zeros(B, dtype=np.intp)
        return KalmanProblem(
            self.F,
            self.Qa,
            qs,
            self.H,
            Columns(self.ev.value[:, None], cols),
            Columns(self.ev.var[:, None], cols),
            Columns(self.measured[:, None], cols),
            np.repeat(self.x0[None], B, axis=0),
            np.repeat(self.P0[None], B, axis=0),
            Qc=self.Qc,
        )

    def loglik(self, qs: np.ndarray) -> np.ndarray:
        return forward_pass(self.problem(qs), n_diffuse=N_DIFFUSE).loglik()


def _fusion_prior(ev: _Events, vis: EstimateResult, n: int, bias_prior_std_mm_s2: float):
    """The prior ``(x0 (n,), P0 (n, n))`` from the first measurements and the vision-only
    estimate's largest velocity and acceleration."""
    kind, val, times = ev.kind, ev.value, ev.times_s
    iv = int(np.flatnonzero(kind == VISION)[0])
    ia = int(np.flatnonzero(kind == ACCEL)[0])
    x0 = np.zeros(n)
    x0[0], x0[2] = val[iv], val[ia]
    vstd = max(5.0 * float(np.nanmax(np.abs(vis.v_mm_s))), 10.0)
    astd = max(5.0 * float(np.nanmax(np.abs(vis.a_mm_s2))), 1000.0)
    # position: diffuse (x0[0] only centres it): a prior of the first sample's variance
    # would count that sample twice and pull the record's start towards its noise
    pstd = max(float(np.ptp(val[kind == VISION])), 1.0) + vstd * (times[iv] - times[0])
    stds = [pstd, vstd, astd]
    if n == 5:
        stds.append(astd * 2.0 * np.pi * 50.0)  # jerk: up to ~50 Hz content
    stds.append(bias_prior_std_mm_s2)
    return x0, np.diag(np.square(stds))


def _search_q(fm: _FusionModel, sa: float, dta: float, ex: int) -> float:
    """The process noise by maximum likelihood over the joint innovations.

    Searched as the crossover ``f`` of the acceleration spectrum ``q / w^ex`` with the
    accelerometer's noise floor ``sa^2 dta``: ``q = (2 pi f)^ex sa^2 dta``; a coarse
    grid from 0.5 Hz to the accelerometer's Nyquist frequency, a fine one, a parabola.
    """

    def q_of(logf):
        return (2 * np.pi * np.exp(logf)) ** ex * sa**2 * dta

    coarse = np.linspace(np.log(0.5), np.log(0.5 / dta), 16)
    ll = fm.loglik(q_of(coarse))
    i = int(np.argmax(ll))
    fine = np.linspace(coarse[max(i - 1, 0)], coarse[min(i + 1, coarse.size - 1)], 7)
    llf = fm.loglik(q_of(fine))
    th = refine_peak(fine, llf, int(np.argmax(llf)))
    if i in (0, coarse.size - 1):
        log.warning("fusion: ML jerk level at the edge of its search range")
    return float(q_of(th))


@dataclass(frozen=True)
class _Outputs:
    """The final pass at the output times (in their requested order): states ``(M, n)``
    and their standard deviations, and the pass' likelihood sums."""

    fp: ForwardPass
    t_s: np.ndarray
    x: np.ndarray
    std: np.ndarray

    @classmethod
    def smooth(cls, fm: _FusionModel, q_used: float, *, smoothed: bool) -> _Outputs:
        # the checkpointed smoother (no stored forward pass: its memory beyond its
        # outputs is a few blocks of moments, however long the record)
        problem = fm.problem(np.array([q_used]))
        fp, xs, Pd = kalman_smooth(problem, n_diffuse=N_DIFFUSE, smoothed=smoothed)
        ev = fm.ev
        sel = ev.kind == ev.out_kind  # accel outputs keep their order (times non-decreasing)
        xo = xs[sel, 0]
        del xs
        std = np.sqrt(np.maximum(Pd[sel, 0], 0.0))
        del Pd
        to = ev.times_s[sel]
        if ev.out_kind == OUTPUT:
            back = np.argsort(np.argsort(ev.t_out_s, kind="stable"), kind="stable")
            xo, std, to = xo[back], std[back], to[back]
        return cls(fp, to, xo, std)

    @property
    def bias(self) -> np.ndarray:
        return self.x[:, -1]

    @property
    def bias_std(self) -> np.ndarray:
        return self.std[:, -1]

    @property
    def nis(self):
        """Mean normalised innovation squared."""
        return self.fp.sum_nis[0] / max(self.fp.m[0], 1)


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
