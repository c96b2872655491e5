"""Variance-adaptive process noise: the motion's local level, for the offline smoother.

An earthquake record is not stationary (rise, strong phase, decay), so one process-noise
level over- or under-smooths most of it. Per axis, after the stationary fit, the level is
fitted frame by frame with the model's shape held fixed (a locally stationary Whittle
fit: each Hann frame's periodogram of the differenced record against ``rho A + B``,
``A`` the model's signal part, ``B`` the measurement noise, both from their exact
autocovariances); ``log rho`` is interpolated between frame centres. Candidates of several
frame lengths, scored with the exact likelihood by filter passes (one pass for all the
candidates of the ``ca``/``cj``/``singer`` axes here, of the ``car`` axes in
:mod:`stvision.estimate._car`), are chosen against the stationary model with an AIC
penalty (one degree of freedom per frame).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stvision.estimate._kalman import StepTable
from stvision.estimate._passes import forward_pass, kalman_problem
from stvision.estimate._result import AdaptiveReport
from stvision.estimate._types import NoiseChoice, Prepared
from stvision.estimate._whittle import car_gain2, regular_grid

__all__ = [
    "ADAPT_POLY_BW",
    "Candidates",
    "adapt_poly",
    "candidates",
    "car_gain2_of",
    "choose_level",
    "model_spectrum",
]

log = logging.getLogger(__name__)


ADAPT_PERIODS = (1.5, 3.0, 6.0)
"""Candidate frame lengths of the local level, in periods of the model's lowest frequency."""
ADAPT_POLY_BW = 4.0  # ca/cj/singer: that frequency is the equivalent bandwidth / this
ADAPT_MIN_FRAME = 16  # samples per frame at least
ADAPT_MIN_FRAMES = 4  # frames per record at least
ADAPT_RHO = (1e-4, 1e3)  # range of the local level (factor on the stationary q)
ADAPT_GRID = 57  # log-spaced levels searched per frame (then a parabola)
ADAPT_REAL = 0.8  # a frame needs this fraction of measured (not interpolated) grid samples
ADAPT_CHUNK = 256  # frames handled at once (memory)


def car_gain2_of(params) -> Callable[[np.ndarray], np.ndarray]:
    """The ``car`` model's :func:`~stvision.estimate._whittle.car_gain2` at ``params``."""
    pp = np.asarray(params, dtype=float)
    return lambda w: car_gain2(pp, w)


def model_spectrum(model: str, params, tau_s: float):
    """``(gain2, m)``: the model's position PSD per unit ``q`` as a function of angular
    frequency, and its number of poles at zero (the differences that make it stationary).
    """
    if model == "car":
        return car_gain2_of(params), 2
    if model == "cj":
        return (lambda w: 1.0 / w**8), 4
    if model == "ca":
        return (lambda w: 1.0 / w**6), 3
    if model == "singer":
        return (lambda w: 1.0 / (w**4 * (w * w + 1.0 / tau_s**2))), 2
    raise ValueError(f"unknown model {model!r}")


def _frame_moments(gain2, m: int, q: float, r: float, T: float, L: int):
    """Expected Hann-windowed periodogram of ``L`` samples of the ``m``-th difference,
    ``rho * A + B`` at the frequencies ``2 pi j / L``, ``j = 1 .. L/2 - 1``: the model's
    signal part ``A`` (at ``q``) and the white measurement noise's ``B`` (variance ``r``),
    from their autocovariances (the window's leakage included)."""
    M = 1 << int(np.ceil(np.log2(max(16 * L, 4096))))
    w = 2.0 * np.pi * np.fft.rfftfreq(M, T)
    walias = w[None, :] + (2.0 * np.pi / T) * np.arange(-3, 4)[:, None]
    Dw = (2.0 - 2.0 * np.cos(w * T)) ** m
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        fs = Dw * q * np.sum(gain2(walias), axis=0) / T
    fs[0] = fs[1]  # the limit at zero frequency (0 * inf numerically)
    gs = np.fft.irfft(fs, M)
    gn = np.fft.irfft(Dw * r, M)
    win = _frame_window(L)
    c = np.correlate(win, win, "full")
    lags = np.arange(-(L - 1), L)
    j = np.arange(1, L // 2)
    E = np.cos(2.0 * np.pi * j[:, None] * lags[None, :] / L)  # c and the autocovariances are even
    A = E @ (gs[lags % M] * c) / L
    B = E @ (gn[lags % M] * c) / L
    return A, B


def _frame_window(L: int) -> np.ndarray:
    win = np.hanning(L + 2)[1:-1]
    return win / np.sqrt(np.mean(win**2))


def _local_level(rec: Prepared, d: int, gain2, m: int, q: float, r: float, L: int):
    """Local level of the process noise (factor on ``q``) per frame of ``L`` grid samples.

    Locally stationary Whittle estimate (Dahlhaus 1997): the record (on its regular grid,
    differenced ``m`` times) is cut into Hann frames with half overlap; in each, the
    periodogram's expectation under the model is ``rho * A + B`` (:func:`_frame_moments`)
    and ``rho`` maximises the frame's Whittle likelihood (a log grid, then a parabola).
    Frames mostly interpolated across gaps are skipped. Returns the frame centres' times
    and ``log rho``, or None when fewer than :data:`ADAPT_MIN_FRAMES` frames remain.
    """
    tg, zg, real = regular_grid(rec, d)
    dm = np.diff(zg, m)
    n = dm.size
    hop = L // 2
    if n < L + (ADAPT_MIN_FRAMES - 1) * hop:
        return None
    starts = np.arange(0, n - L + 1, hop)
    if starts[-1] != n - L:
        starts = np.r_[starts, n - L]
    cr = np.r_[0, np.cumsum(real)]
    frac = (cr[starts + L + m] - cr[starts]) / (L + m)
    starts = starts[frac >= ADAPT_REAL]
    if starts.size < ADAPT_MIN_FRAMES:
        return None
    A, B = _frame_moments(gain2, m, q, r, rec.step_s, L)
    if not (np.all(np.isfinite(A)) and np.all(A >= 0) and np.any(A > 0) and np.all(B > 0)):
        return None
    # differences touching an interpolated sample are left out (their taper's energy
    # renormalised): linear interpolation across a gap would read as a quiet stretch
    ok = (cr[m + 1 :] - cr[: -m - 1]) == m + 1  # (n,)
    lg = np.linspace(np.log(ADAPT_RHO[0]), np.log(ADAPT_RHO[1]), ADAPT_GRID)
    lr = np.empty(starts.size)
    S = np.exp(lg)[:, None] * A[None, :] + B[None, :]  # (G, J)
    logS = np.log(S)
    win0 = _frame_window(L)[None, :]
    chunk = ADAPT_CHUNK
    for a in range(0, starts.size, chunk):  # frames in chunks: bounded memory on long records
        idx = starts[a : a + chunk, None] + np.arange(L)[None, :]
        okf = ok[idx]
        win = win0 * okf
        fr = np.where(okf, dm[idx], 0.0)
        fr = np.where(okf, fr - fr.sum(axis=1, keepdims=True) / okf.sum(axis=1, keepdims=True), 0.0)
        pa = np.abs(np.fft.rfft(fr * win, axis=1)) ** 2 / np.sum(win**2, axis=1, keepdims=True)
        pa = pa[:, 1 : L // 2]
        nll = logS.sum(axis=1)[None, :] + pa @ (1.0 / S).T  # (F, G)
        i = np.argmin(nll, axis=1)
        ii = np.clip(i, 1, lg.size - 2)
        k = np.arange(pa.shape[0])
        y0, y1, y2 = nll[k, ii - 1], nll[k, ii], nll[k, ii + 1]
        den = y0 - 2.0 * y1 + y2
        inner = (i > 0) & (i < lg.size - 1) & (den > 0)
        h = lg[1] - lg[0]
        step = 0.5 * h * (y0 - y2) / np.where(inner, den, 1.0)
        lr[a : a + chunk] = np.where(inner, lg[ii] + np.clip(step, -h, h), lg[i])
    tc = tg[0] + (starts + 0.5 * m + 0.5 * (L - 1)) * rec.step_s
    return tc, lr


@dataclass(frozen=True)
class Candidates:
    """Candidate levels of one axis: ``levels[0]`` the stationary model (``rho = 1``, no
    degree of freedom), then one per frame length that gave enough frames."""

    levels: list[np.ndarray]  # (N,) each
    dofs: list[int]  # degrees of freedom (frames) of each
    frame_lengths: list[int]  # the frame lengths tried (grid samples)


def candidates(rec: Prepared, d: int, gain2, m: int, q: float, r: float, f_lo: float) -> Candidates:
    """Candidate levels ``rho(t)`` of the process noise of axis ``d``.

    Earthquake-like records are not stationary: the motion rises, holds and decays, and
    one ``q`` for the whole record under-smooths the quiet parts (and its ends). Here the
    process noise at sample ``k`` is ``q * rho(t_k)``, ``rho`` the local level of
    :func:`_local_level` (interpolated in ``log`` between frame centres, held beyond),
    for frames of :data:`ADAPT_PERIODS` periods of ``f_lo``; through gaps (unmeasured
    samples, steps over 1.5 median steps), where the data cannot tell the level, it is at
    least the stationary one (the covariance grows as in the stationary model, or more).
    ``gain2, m``: :func:`model_spectrum`; ``q``, ``r`` the stationary process-noise PSD
    and the median measurement variance (mm^2).
    """
    T = rec.step_s
    blind = ~rec.measured[:, d] | (rec.dt_s > 1.5 * T)
    out = Candidates([np.ones(rec.t_s.size)], [0], [])
    if f_lo > 0 and np.isfinite(f_lo):
        for c in ADAPT_PERIODS:
            L = 2 * int(round(0.5 * c / (f_lo * T)))
            L = max(L, ADAPT_MIN_FRAME)
            if L in out.frame_lengths:
                continue
            out.frame_lengths.append(L)
            lev = _local_level(rec, d, gain2, m, q, r, L)
            if lev is None:
                continue
            tc, lr = lev
            rho = np.exp(np.interp(rec.t_s, tc, lr))
            out.levels.append(np.where(blind, np.maximum(rho, 1.0), rho))
            out.dofs.append(lr.size)
    return out


def choose_level(d: int, cands: Candidates, lls: np.ndarray) -> tuple[int, float]:
    """The AIC choice among ``cands`` scored ``lls`` (their exact log-likelihoods):
    the index of the best (0: stationary) and the stationary model's log-likelihood."""
    lls = np.asarray(lls, dtype=float)
    aic = np.where(np.isfinite(lls), lls - np.asarray(cands.dofs, dtype=float), -np.inf)
    best = int(np.argmax(aic))
    log.debug(
        "axis %d: adaptive q, frames %s: loglik %s, dof %s -> %s",
        d,
        cands.frame_lengths,
        np.round(lls, 1),
        cands.dofs,
        "stationary" if best == 0 else f"candidate {best}",
    )
    return best, float(lls[0])


def adapt_poly(
    rec: Prepared, F: StepTable, Q1: StepTable, choice: NoiseChoice, model: str, tau_s: float
) -> tuple[np.ndarray | None, AdaptiveReport]:
    """Adaptive process noise of the ``ca``/``cj``/``singer`` axes at ``choice``.

    Per axis, the candidates of :func:`candidates` (frames of a few periods of the
    equivalent bandwidth / :data:`ADAPT_POLY_BW`) are scored in one filter pass and
    chosen by :func:`choose_level`. Returns the per-sample level ``(N, D)`` (None when no
    axis is adaptive) and the report.
    """
    D = rec.n_axes
    gain2, m = model_spectrum(model, None, tau_s)
    rho = np.ones((rec.t_s.size, D))
    used = np.zeros(D, dtype=bool)
    ll_stat = np.full(D, np.nan)
    for d in range(D):
        if choice.edge is not None and choice.edge[d] == "low":
            continue  # no motion above the noise: nothing to adapt to
        f_lo = float(choice.bandwidth_hz[d]) / ADAPT_POLY_BW
        q, r = float(choice.q_psd[d]), float(choice.r_mm2[d])
        cands = candidates(rec, d, gain2, m, q, r, f_lo)
        K = len(cands.levels)
        problem = kalman_problem(
            rec,
            F,
            Q1,
            np.full(K, choice.q_psd[d]),
            np.full(K, choice.r_scale[d]),
            np.full(K, d),
            q_scale_t=np.stack(cands.levels, axis=1),
        )
        fp = forward_pass(problem)
        best, ll_stat[d] = choose_level(d, cands, np.asarray(fp.loglik(), dtype=float))
        if best:
            rho[:, d], used[d] = cands.levels[best], True
    if used.any():
        return rho, AdaptiveReport(used, ll_stat, rho)
    return None, AdaptiveReport(used, ll_stat)
