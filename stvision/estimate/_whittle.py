"""The ``car`` model's spectrum and its Whittle (frequency-domain) maximum-likelihood fit.

Used by :mod:`stvision.estimate._car` to choose the ``car`` model's parameters: the
periodogram of the Hann-tapered second difference of an axis on a regular grid, fitted by
batched Fisher scoring with the analytic gradient from several starts; the local optima are
then ranked by the exact likelihood there.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from stvision.estimate._types import Prepared

__all__ = [
    "CAR_F_MIN_HZ",
    "axis_line_hz",
    "LINE_P",
    "WhittleAxis",
    "car_gain2",
    "car_psd",
    "car_whittle_multi",
    "regular_axis",
    "regular_grid",
    "spectral_line_hz",
    "whittle_fit_group",
    "whittle_nll",
    "whittle_nll_grad",
    "whittle_setup",
]

CAR_F_MIN_HZ = 0.05
CAR_SHARP_MAX = 0.4  # factors above this fraction of Nyquist ...
CAR_SHARP_ZETA = 0.3  # ... need at least this damping (a sharp one only fits noise there) ...
LINE_P = 1e-6  # ... unless the periodogram has a line there, significant at this level ...
LINE_BAND = 0.05  # ... and the factor is within this relative distance of it
LINE_ZETA = 0.01  # damping of the factor started at a line
CAR_ZETA = (0.005, 3.0)


def car_psd(
    params: np.ndarray, q: float, f_hz: np.ndarray, dt_s: float | None = None, aliases: int = 3
) -> np.ndarray:
    """Position PSD of the ``car`` model, ``q / |a(i w)|^2`` (two-sided, mm^2 s).

    With ``dt_s`` the spectrum of the sampled sequence (aliases folded in, times ``dt_s``:
    the same units) is returned instead, for ``|f| <= 1 / (2 dt_s)``.
    """
    w = 2.0 * np.pi * np.asarray(f_hz, dtype=float)
    if dt_s is not None:
        k = np.arange(-aliases, aliases + 1) * (2.0 * np.pi / dt_s)
        w = w[None, :] + k[:, None]
    return (
        q * np.sum(car_gain2(params, w), axis=0) if dt_s is not None else q * car_gain2(params, w)
    )


def car_gain2(params: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``1 / |a(i w)|^2`` for ``a(s) = s^2 (s^2 + 2 z1 w1 s + w1^2)(s^2 + 2 z2 w2 s + w2^2)``."""
    f1, z1, f2, z2 = np.asarray(params, dtype=float).reshape(4)
    w1, w2 = 2.0 * np.pi * f1, 2.0 * np.pi * f2
    ww = w * w
    d1 = (w1 * w1 - ww) ** 2 + (2.0 * z1 * w1) ** 2 * ww
    d2 = (w2 * w2 - ww) ** 2 + (2.0 * z2 * w2) ** 2 * ww
    with np.errstate(divide="ignore"):
        return 1.0 / (ww * ww * d1 * d2)


def regular_axis(rec: Prepared, d: int) -> np.ndarray | None:
    """The axis' measurements on a regular grid of the median step (for the Whittle fit).

    Linear interpolation between measurements; grid samples farther than half a step
    from any measurement (inside gaps) are NaN: the periodogram leaves them out.
    """
    if np.count_nonzero(rec.measured[:, d]) < 32:
        return None
    _, zg, real = regular_grid(rec, d)
    return np.where(real, zg, np.nan)


CAR_MAX_BINS = 4096  # longer records: the periodogram is averaged over blocks of bins
SETUP_ROWS = 24  # starting-grid rows evaluated at once (memory: rows x 7 aliases x bins)


def _car_periodogram(zg: np.ndarray, T: float):
    """Angular frequencies, periodogram and bin weights (None: all 1)
    of the tapered second difference.

    Records with more than :data:`CAR_MAX_BINS` frequencies get the periodogram averaged
    over ``m`` adjacent bins (weight ``m``: the average of ``m`` independent exponential
    ordinates is Gamma-distributed with shape ``m``, so its Whittle term is ``m`` times
    that of one bin at the block's mean frequency).
    """
    d2 = np.diff(zg, 2)
    n = d2.size
    win = np.hanning(n)
    ok = np.isfinite(d2)  # gaps (NaN samples): left out, the taper's energy renormalised
    if ok.all():
        win /= np.sqrt(np.mean(win**2))
        per = np.abs(np.fft.rfft((d2 - d2.mean()) * win)) ** 2 / n
    else:
        win = np.where(ok, win, 0.0)
        d2 = np.where(ok, d2 - np.mean(d2[ok]), 0.0)
        per = np.abs(np.fft.rfft(d2 * win)) ** 2 / np.sum(win**2)
    f = np.fft.rfftfreq(n, T)
    sel = (f > 0) & (f < 0.5 / T)
    f, per = f[sel], per[sel]
    wt = None
    if f.size > CAR_MAX_BINS:
        m = int(np.ceil(f.size / CAR_MAX_BINS))
        k = (f.size // m) * m
        f = f[:k].reshape(-1, m).mean(axis=1)
        per = per[:k].reshape(-1, m).mean(axis=1)
        wt = np.full(f.size, float(m))
    return 2.0 * np.pi * f, per, wt


@dataclass
class WhittleAxis:
    """Data of one axis' Whittle fit (:func:`whittle_setup`)."""

    T: float
    per: np.ndarray  # (nf,) periodogram
    wt: np.ndarray | None  # (nf,) bin weights or None
    Dw: np.ndarray  # (nf,) squared gain of the second difference
    ww: np.ndarray  # (7, nf) squared angular frequencies with aliases
    ww2: np.ndarray
    r: float
    free_r: bool
    line_hz: float = float("nan")  # a significant spectral line (sharp factors allowed there)
    starts: np.ndarray | None = None
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None


def _sharp(fz: np.ndarray, f_hi: float, line_hz) -> np.ndarray:
    """(M,) rows with a sharp factor in the upper band (outside the domain) that is not
    at the axis' significant line ``line_hz`` (a number or ``(M,)``, NaN: none)."""
    f, z = fz[:, 0::2], fz[:, 1::2]
    sharp = (f > CAR_SHARP_MAX * f_hi) & (z < CAR_SHARP_ZETA)
    line = np.asarray(line_hz, dtype=float).reshape(-1, 1)
    if sharp.any() and not np.all(np.isnan(line)):
        with np.errstate(invalid="ignore"):
            sharp &= ~(np.abs(f / line - 1.0) <= LINE_BAND)
    return sharp.any(axis=1)


def spectral_line_hz(w: np.ndarray, per: np.ndarray, Dw: np.ndarray, f_min_hz: float) -> float:
    """The frequency (Hz) of the strongest line of the noise-whitened periodogram
    ``per / Dw`` above ``f_min_hz``, or NaN when none is significant.

    Each ordinate over the running median of its neighbourhood is about exponential
    (the median of an exponential is ``ln 2`` times its mean) where the spectrum is
    smooth; a line is kept when its ratio exceeds the Bonferroni bound of the ordinates
    tested at :data:`LINE_P` (a sinusoid of amplitude ``A`` in white noise ``sigma``
    over ``n`` samples stands ``~n A^2 / (4 sigma^2)`` above the floor: far beyond it).
    """
    from scipy.ndimage import median_filter

    f = w / (2.0 * np.pi)
    with np.errstate(divide="ignore", invalid="ignore"):
        y = np.where(Dw > 0, per / Dw, np.nan)
    sel = (f > f_min_hz) & np.isfinite(y)
    m = int(np.count_nonzero(sel))
    if m < 32:
        return float("nan")
    half = max(8, m // 64)
    ys = y[sel]
    med = median_filter(ys, size=2 * half + 1, mode="nearest")
    ratio = ys / np.maximum(med, 1e-300)
    k = int(np.argmax(ratio))
    if m * np.exp(-np.log(2.0) * ratio[k]) >= LINE_P:
        return float("nan")
    return float(f[sel][k])


def axis_line_hz(zg: np.ndarray | None, T: float) -> float:
    """:func:`spectral_line_hz` of a regularly sampled axis (:func:`regular_axis`; NaN
    for None): a sinusoid the data hold, which a random-motion model may take for noise."""
    if zg is None:
        return float("nan")
    w, per, _ = _car_periodogram(zg, T)
    return spectral_line_hz(w, per, (2.0 - 2.0 * np.cos(w * T)) ** 2, 0.0)


def _whittle_shape(s: WhittleAxis, U: np.ndarray, fz: np.ndarray | None = None) -> np.ndarray:
    """(M, nf) sampled position spectrum / T per parameter row of ``U`` (M, >= 4).

    ``fz`` is ``exp(U[:, :4])`` when already at hand.
    """
    ww, T = s.ww, s.T
    if fz is None:
        fz = np.exp(U[:, :4])
    w1 = 2.0 * np.pi * fz[:, 0, None, None]
    w2 = 2.0 * np.pi * fz[:, 2, None, None]
    z1 = fz[:, 1, None, None]
    z2 = fz[:, 3, None, None]
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        # d1 = (w1^2 - ww)^2 + (2 z1 w1)^2 ww, d2 alike; in place (the same operations)
        d1 = np.subtract(w1 * w1, ww)
        np.multiply(d1, d1, out=d1)
        d1 += (2.0 * z1 * w1) ** 2 * ww
        d2 = np.subtract(w2 * w2, ww)
        np.multiply(d2, d2, out=d2)
        d2 += (2.0 * z2 * w2) ** 2 * ww
        np.multiply(s.ww2, d1, out=d1)
        d1 *= d2
        np.divide(1.0, d1, out=d1)
        return d1.sum(axis=1) / T


def whittle_nll(s: WhittleAxis, U: np.ndarray, per: np.ndarray, r, line_hz=None) -> np.ndarray:
    """Whittle negative log-likelihood per row of ``U``.

    ``per`` is the periodogram ``(nf,)`` or one per row ``(M, nf)``; ``r`` the noise
    variance when it is not free (a number, or ``(M, 1)`` per row); ``line_hz`` the
    significant line per row (default the axis'). Each row's value is computed
    independently of the other rows.
    """
    U = np.atleast_2d(U)
    free_r = s.free_r
    f_hi = 0.5 / s.T
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        fz = np.exp(U[:, :4])
        # no sharp factor in the upper band (there it only fits noise) but at a line
        sharp = _sharp(fz, f_hi, s.line_hz if line_hz is None else line_hz)
        if not sharp.any():
            V = U
        else:
            out = np.full(U.shape[0], 1e300)
            ok = np.flatnonzero(~sharp)
            if ok.size == 0:
                return out
            V, fz = U[ok], fz[ok]
            if per.ndim == 2:
                per = per[ok]
            if not free_r and np.ndim(r) == 2:
                r = r[ok]
        g = _whittle_shape(s, V, fz)
        rr = np.exp(V[:, 5, None]) if free_r else r
        S = np.exp(V[:, 4, None]) * g
        S += rr
        np.multiply(s.Dw, S, out=S)
        good = np.isfinite(S).all(axis=1) & ~(S <= 0).any(axis=1)
        Sg = S if good.all() else np.where(good[:, None], S, 1.0)
        terms = np.log(Sg)
        terms += per / Sg
        if s.wt is not None:
            np.multiply(s.wt, terms, out=terms)
        val = terms.sum(axis=1)
    if V is U:
        return np.where(good, val, 1e300)
    out[ok] = np.where(good, val, 1e300)
    return out


def whittle_nll_grad(s: WhittleAxis, U: np.ndarray, per: np.ndarray, r, line_hz=None):
    """Whittle negative log-likelihood, its gradient and Fisher information per row of ``U``.

    As :func:`whittle_nll` (same value), plus the analytic gradient ``(M, n)`` and the
    expected Hessian ``sum_k wt_k dlogS_k dlogS_k^T`` ``(M, n, n)`` (the Fisher
    information of the Whittle likelihood, positive semi-definite: a Gauss-Newton
    matrix for Fisher scoring). Rows outside the model's domain get ``1e300``.
    """
    U = np.atleast_2d(U)
    M, n = U.shape
    f_hi = 0.5 / s.T
    f = np.full(M, 1e300)
    g = np.zeros((M, n))
    H = np.broadcast_to(np.eye(n), (M, n, n)).copy()
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        fz = np.exp(U[:, :4])
        sharp = _sharp(fz, f_hi, s.line_hz if line_hz is None else line_hz)
        ok = np.flatnonzero(~sharp)
        if ok.size == 0:
            return f, g, H
        V, fz = U[ok], fz[ok]
        if per.ndim == 2:
            per = per[ok]
        if not s.free_r and np.ndim(r) == 2:
            r = r[ok]
        ww = s.ww  # (7, nf)
        w1 = 2.0 * np.pi * fz[:, 0, None, None]
        w2 = 2.0 * np.pi * fz[:, 2, None, None]
        z1 = fz[:, 1, None, None]
        z2 = fz[:, 3, None, None]
        a1 = w1 * w1 - ww
        b1 = (2.0 * z1 * w1) ** 2 * ww
        d1 = a1 * a1 + b1
        a2 = w2 * w2 - ww
        b2 = (2.0 * z2 * w2) ** 2 * ww
        d2 = a2 * a2 + b2
        ga = 1.0 / (s.ww2 * d1 * d2)  # (m, 7, nf)
        G = ga.sum(axis=1) / s.T
        # dG/du: d(1/d)/du = -(dd/du) / d^2; u = log f (dw/du = w), log zeta
        e1 = ga / d1
        e2 = ga / d2
        dG = np.empty((ok.size, 4, G.shape[1]))
        dG[:, 0] = -(e1 * (4.0 * w1 * w1 * a1 + 2.0 * b1)).sum(axis=1) / s.T
        dG[:, 1] = -(e1 * (2.0 * b1)).sum(axis=1) / s.T
        dG[:, 2] = -(e2 * (4.0 * w2 * w2 * a2 + 2.0 * b2)).sum(axis=1) / s.T
        dG[:, 3] = -(e2 * (2.0 * b2)).sum(axis=1) / s.T
        q = np.exp(V[:, 4, None])
        rr = np.exp(V[:, 5, None]) if s.free_r else r
        Sm = q * G + rr  # S / Dw
        S = s.Dw * Sm
        good = np.isfinite(S).all(axis=1) & ~(S <= 0).any(axis=1) & np.isfinite(dG).all((1, 2))
        Sg = np.where(good[:, None], S, 1.0)
        Smg = np.where(good[:, None], Sm, 1.0)
        wt = 1.0 if s.wt is None else s.wt
        terms = np.log(Sg) + per / Sg
        val = np.sum(wt * terms, axis=1)
        J = np.empty((ok.size, n, G.shape[1]))  # dlogS/du
        J[:, :4] = q[:, :, None] * dG / Smg[:, None, :]
        J[:, 4] = q * G / Smg
        if s.free_r:
            J[:, 5] = np.broadcast_to(rr, Sm.shape) / Smg
        J = np.where(good[:, None, None], J, 0.0)
        res = wt * (1.0 - per / Sg)
        gr = np.einsum("mk,mik->mi", res, J)
        Hm = np.einsum("mik,mjk->mij", J * wt, J)
    f[ok] = np.where(good, val, 1e300)
    g[ok] = np.where(good[:, None], gr, 0.0)
    H[ok] = np.where(good[:, None, None], Hm, np.eye(n))
    return f, g, H


def _scoring_batch(
    fun,
    x0: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    *,
    project=None,
    maxiter: int = 200,
    ftol: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray]:
    """Bounded Levenberg-Marquardt Fisher scoring of ``P`` problems in lock-step.

    ``fun(X, which) -> (f (M,), grad (M, n), fisher (M, n, n))`` for rows ``X`` of the
    problems ``which``. A step solves ``(I + lam diag(I)) d = -grad`` (the bounds by
    projection: components pinned at a bound by a descent direction are held), is kept
    when it lowers ``f`` (``lam`` then shrinks) and otherwise retried with a larger
    ``lam``. A problem stops when a kept step lowers ``f`` by less than ``ftol``
    (relative, plus 1e-9 absolute) twice in a row, or ``lam`` exceeds 1e10. ``project``
    (optional; ``project(X, which)``) maps rows into a further feasible set (after the
    bounds), and components
    that it moves on a small descent step are held too. Returns ``x (P, n)`` and
    ``f (P,)``.
    """
    x = np.clip(np.asarray(x0, dtype=float), lb, ub)
    P, n = x.shape
    lb = np.broadcast_to(np.asarray(lb, dtype=float), (P, n))
    ub = np.broadcast_to(np.asarray(ub, dtype=float), (P, n))
    if project is not None:
        x = project(x, np.arange(P))
    fx, gx, Hx = fun(x, np.arange(P))
    lam = np.full(P, 1e-3)
    small = np.zeros(P, dtype=int)
    active = np.isfinite(fx) & (fx < 1e299)
    eye = np.eye(n)
    for _ in range(maxiter):
        a = np.flatnonzero(active)
        if a.size == 0:
            break
        g, H = gx[a], Hx[a]
        # hold the components at a bound that the gradient pushes outward
        held = ((x[a] <= lb[a]) & (g > 0)) | ((x[a] >= ub[a]) & (g < 0))
        if project is not None:
            probe = x[a] - 1e-6 * np.sign(g)
            held |= np.abs(project(probe, a) - probe) > 0
        g = np.where(held, 0.0, g)
        dg = np.maximum(np.diagonal(H, axis1=1, axis2=2), 1e-12)
        A = H + lam[a, None, None] * (dg[:, :, None] * eye)
        A = np.where(held[:, :, None] | held[:, None, :], eye * dg[:, :, None], A)
        try:
            d = -np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            d = -g / dg
        d = np.where(held, 0.0, d)
        d = np.clip(d, -2.0, 2.0)  # at most a factor e^2 per step in any parameter
        xt = np.clip(x[a] + d, lb[a], ub[a])
        if project is not None:
            xt = project(xt, a)
        ft, gt, Ht = fun(xt, a)
        acc = ft < fx[a]
        gain = fx[a] - ft
        ia = a[acc]
        tiny = gain[acc] <= ftol * np.abs(fx[ia]) + 1e-9
        x[ia], fx[ia], gx[ia], Hx[ia] = xt[acc], ft[acc], gt[acc], Ht[acc]
        lam[ia] = np.maximum(lam[ia] / 3.0, 1e-9)
        small[ia] = np.where(tiny, small[ia] + 1, 0)
        rej = a[~acc]
        lam[rej] *= 4.0
        active[ia[small[ia] >= 2]] = False
        active[rej[lam[rej] > 1e10]] = False
    return x, fx


def _whittle_project(T: float, line_hz: np.ndarray):
    """Projection onto the Whittle fit's domain: a factor above :data:`CAR_SHARP_MAX` of
    Nyquist gets its damping raised to :data:`CAR_SHARP_ZETA` (log parameters), unless it
    is at the significant line of its row's axis (``line_hz`` per problem row, NaN:
    none). ``project(U, which)``: rows ``U`` of the problems ``which``."""
    lf = np.log(CAR_SHARP_MAX * 0.5 / T)
    lz = np.log(CAR_SHARP_ZETA)
    line = np.asarray(line_hz, dtype=float)

    any_line = not np.all(np.isnan(line))

    def project(U: np.ndarray, which: np.ndarray) -> np.ndarray:
        U = U.copy()
        for j in (0, 2):
            bad = (U[:, j] > lf) & (U[:, j + 1] < lz)
            if any_line and bad.any():
                with np.errstate(invalid="ignore"):
                    bad &= ~(np.abs(np.exp(U[:, j]) / line[which] - 1.0) <= LINE_BAND)
            U[bad, j + 1] = lz
        return U

    return project


def whittle_setup(zg: np.ndarray, T: float, r: float, r_known: bool) -> WhittleAxis:
    """Periodogram, starting points and bounds of one axis' Whittle fit."""
    w, per, wt = _car_periodogram(zg, T)
    Dw = (2.0 - 2.0 * np.cos(w * T)) ** 2
    f_hi = 0.5 / T
    lo = np.log([CAR_F_MIN_HZ, CAR_ZETA[0], CAR_F_MIN_HZ, CAR_ZETA[0]])
    hi = np.log([f_hi, CAR_ZETA[1], f_hi, CAR_ZETA[1]])
    walias = w[None, :] + (2.0 * np.pi / T) * np.arange(-3, 4)[:, None]
    ww = walias * walias  # parameter-free terms of the model's gain, cached
    s = WhittleAxis(T, per, wt, Dw, ww, ww * ww, r, not r_known)

    def best_q(U4, rr):
        g = _whittle_shape(s, U4)
        # the level whose model meets the data where the signal dominates the noise
        ratio = (per / Dw - rr) / g
        with np.errstate(all="ignore"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: NaN
                med = np.nanmedian(np.where(ratio > 0, ratio, np.nan), axis=1)
        return np.where(
            np.isfinite(med), np.log(np.where(np.isfinite(med), med, 1.0)), np.log(rr) - 20
        )

    free_r = s.free_r
    grid = np.exp(np.linspace(np.log(0.3), np.log(0.4 / T), 9))
    rows = []
    for i, f1 in enumerate(grid):
        for f2 in grid[i:]:
            for z1, z2 in ((0.05, 0.4), (0.4, 0.4), (0.05, 0.05), (0.4, 0.9)):
                rows.append(np.log([f1, z1, f2, z2]))
    U4 = np.array(rows)
    # rows in chunks (each row's value is computed on its own): bounded memory
    lq = np.concatenate([best_q(U4[i : i + SETUP_ROWS], r) for i in range(0, len(U4), SETUP_ROWS)])
    U0 = np.c_[U4, lq, np.full(len(U4), np.log(r))] if free_r else np.c_[U4, lq]
    f0 = np.concatenate(
        [whittle_nll(s, U0[i : i + SETUP_ROWS], per, r) for i in range(0, len(U0), SETUP_ROWS)]
    )
    order = np.argsort(f0, kind="stable")
    lo_all = np.r_[lo, -np.inf]
    hi_all = np.r_[hi, np.inf]
    if free_r:  # the noise level: a floor keeps a noise-free record from degenerating
        lo_all = np.r_[lo_all, float(np.log(max(r * 1e-6, 1e-14)))]
        hi_all = np.r_[hi_all, float(np.log(r * 1e6))]
    # starts: the best grid points, plus the best one whose factors both stay below an
    # eighth of the sampling rate (the fit otherwise tends to settle on a weakly damped
    # factor near Nyquist that mimics the noise; the exact likelihood decides, see
    # the car model's selection of candidates)
    sel = list(order[:4])
    low = [i for i in order if np.all(np.exp(U0[i, [0, 2]]) < 0.125 / T)]
    if low and low[0] not in sel:
        sel.append(low[0])
    starts = U0[sel]
    # a significant line (a structure's mode, however close to Nyquist): sharp factors are
    # allowed there, and the best start with either factor moved onto it is tried too
    s.line_hz = spectral_line_hz(w, per, Dw, 0.0)
    if np.isfinite(s.line_hz):
        at = np.log([s.line_hz, LINE_ZETA])
        extra = np.repeat(U0[order[:1]], 2, axis=0)
        extra[0, 2:4], extra[1, 0:2] = at, at
        extra[:, 4] = best_q(extra[:, :4], r)
        starts = np.r_[starts, extra]
    s.starts, s.lo, s.hi = starts, lo_all, hi_all
    return s


def whittle_fit_group(group: list[WhittleAxis]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Fisher scoring of several axes' fits (same parameter count) in one lock-step batch.

    Returns per axis the optima of its starts and their values ``(X, fX)``. Each start
    follows the same sequence of points as when fitted alone (:func:`_scoring_batch`
    with the analytic gradient and Fisher information of :func:`whittle_nll_grad`).
    """
    s0 = group[0]
    owner = np.concatenate([np.full(len(s.starts), a) for a, s in enumerate(group)])
    starts = np.concatenate([s.starts for s in group])
    lb = np.concatenate([np.broadcast_to(s.lo, s.starts.shape) for s in group])
    ub = np.concatenate([np.broadcast_to(s.hi, s.starts.shape) for s in group])
    stack = len(group) > 1 and all(
        s.per.shape == s0.per.shape
        and (s.wt is None) == (s0.wt is None)
        and (s.wt is None or np.array_equal(s.wt, s0.wt))
        for s in group
    )
    LINE = np.array([s.line_hz for s in group])
    if stack or len(group) == 1:
        PER = np.stack([s.per for s in group])
        RR = np.array([[s.r] for s in group])

        def f(X, which):
            o = owner[which]
            return whittle_nll_grad(s0, X, PER[o], RR[o], LINE[o])

    else:
        n = starts.shape[1]

        def f(X, which):
            o = owner[which]
            M = X.shape[0]
            out = (np.empty(M), np.empty((M, n)), np.empty((M, n, n)))
            for a, s in enumerate(group):
                m = o == a
                if np.any(m):
                    for dst, src in zip(out, whittle_nll_grad(s, X[m], s.per, s.r), strict=True):
                        dst[m] = src
            return out

    X, fX = _scoring_batch(f, starts, lb, ub, project=_whittle_project(s0.T, LINE[owner]))
    return [(X[owner == a], fX[owner == a]) for a in range(len(group))]


def _whittle_candidates(s: WhittleAxis, X: np.ndarray, fX: np.ndarray):
    out = []
    for j in np.argsort(fX, kind="stable"):
        u = X[j]
        params = np.exp(u[:4])
        if params[0] > params[2]:  # order the pairs by frequency
            params = params[[2, 3, 0, 1]]
        rr = float(np.exp(u[5])) if s.free_r else s.r
        out.append((params, float(np.exp(u[4])), rr, float(fX[j])))
    return out


def car_whittle_multi(T: float, axes: list[tuple[np.ndarray, float, bool]]):
    """Whittle (frequency-domain) ML fits of the ``car`` model to regularly sampled axes
    ``[(zg, r, r_known), ...]``: per axis the local optima found from several starts,
    ``[(params, q, r, whittle_nll), ...]`` (best first).

    The fit uses the periodogram of the Hann-tapered second difference of the data, which
    removes the model's double integrator (trends, drift, leakage from the record's ends);
    its expectation is ``(2 - 2 cos wT)^2 (S_p,sampled(w) / T + r)``. Every start of every
    axis with the same parameter count is refined at once by Fisher scoring with the
    analytic gradient (:func:`_scoring_batch`): the cost is set by the iterations of the
    slowest start.
    """
    setups = [whittle_setup(zg, T, r, rk) for zg, r, rk in axes]
    res: list = [None] * len(setups)
    for free in (True, False):
        ids = [i for i, s in enumerate(setups) if s.free_r == free]
        if not ids:
            continue
        fits = whittle_fit_group([setups[i] for i in ids])
        for i, (X, fX) in zip(ids, fits, strict=True):
            res[i] = _whittle_candidates(setups[i], X, fX)
    return res


def regular_grid(rec: Prepared, d: int):
    """The axis' measurements linearly interpolated on a regular grid of the median step:
    ``(t_grid, z_grid, real)``, ``real`` False for grid samples inside a gap (between
    measurements more than 1.5 steps apart, and farther than half a step from both).
    Needs two distinct measurement times."""
    m = rec.measured[:, d]
    tm, zm = rec.t_s[m], rec.z_mm[m, d]
    keep = np.r_[True, np.diff(tm) > 0]
    tm, zm = tm[keep], zm[keep]
    tg = np.arange(tm[0], tm[-1] + 0.5 * rec.step_s, rec.step_s)
    i = np.clip(np.searchsorted(tm, tg), 1, tm.size - 1)
    near = np.minimum(np.abs(tg - tm[i - 1]), np.abs(tm[i] - tg))
    span = tm[i] - tm[i - 1]
    return tg, np.interp(tg, tm, zm), (span <= 1.5 * rec.step_s) | (near <= 0.5 * rec.step_s)
