"""Noise tuning: the process noise (and the measurement noise's scale) by maximum likelihood.

Per axis, one parameter ``theta`` is searched (:class:`TuneMode`): the log of the
equivalent bandwidth ``f_c`` (the process noise then follows from it and the median
measurement variance), or, with ``q`` given and the measurement noise unknown, the log
of that variance. The search is a coarse grid (:data:`COARSE_POINTS`), a fine grid
(:data:`FINE_POINTS`) between the best one's neighbours and a parabola through the best
three; every candidate of every axis runs in one vectorised filter pass. With the
measurement noise unknown, its scale ``c`` is concentrated out of the likelihood
(``R = c r0``, ``Q = c lambda Q1``, ``c = mean(nu**2 / S)``), so that the search stays
one-dimensional over the ratio ``lambda = q / r``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from stvision.estimate._kalman import LOG2PI, StepTable
from stvision.estimate._passes import forward_pass, kalman_problem
from stvision.estimate._types import NoiseChoice, Prepared, bandwidth_from_q

__all__ = ["COARSE_POINTS", "FINE_POINTS", "TuneMode", "refine_peak", "tune", "tune_ranked"]

log = logging.getLogger(__name__)

COARSE_POINTS = 20
FINE_POINTS = 9


class TuneMode(Enum):
    """What the noise search fits on one axis; the value describes it."""

    Q = "ML q (sigma given)"
    """Sigma given and trusted: ``theta = log f_c``, ``q`` from it."""
    Q_AND_R = "ML q and r (concentrated)"
    """Sigma unknown (or its scale fitted): ``theta = log f_c`` of the ratio ``q / r``,
    the common scale concentrated out."""
    R = "ML r (q given)"
    """``q`` given, sigma unknown: ``theta = log r``."""
    FIXED = "fixed"
    """Nothing to search."""


def refine_peak(grid: np.ndarray, ll: np.ndarray, j: int) -> float:
    """``grid[j]`` moved to the vertex of the parabola through ``ll`` at ``j`` and its
    neighbours (an evenly spaced ``grid``), when ``j`` is inside and that is a maximum."""
    th = grid[j]
    if 0 < j < grid.size - 1:
        y0, y1, y2 = ll[j - 1 : j + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            h = grid[1] - grid[0]
            th = th + 0.5 * h * (y0 - y2) / den
    return th


def _ratio(step_s: float, order: int, log_f):
    """``q / r`` whose equivalent bandwidth is ``exp(log_f)`` Hz (``order`` states)."""
    return step_s * (2.0 * np.pi * np.exp(log_f)) ** (2 * order)


@dataclass(frozen=True)
class _Levels:
    """Per axis, the map from the search parameter ``theta`` to the filter's noise scales."""

    modes: tuple[TuneMode, ...]
    r_nom_mm2: np.ndarray  # (D,) median measurement variance
    q_given: np.ndarray | None  # (D,) the fixed q, when given
    q_fixed: np.ndarray  # (D,) q of the FIXED axes
    step_s: float
    order: int  # states of the model: its position spectrum falls as q / w**(2 order)

    def ratio(self, log_f: np.ndarray) -> np.ndarray:
        """``q / r`` whose equivalent bandwidth is ``exp(log_f)`` Hz."""
        return _ratio(self.step_s, self.order, log_f)

    def scales(self, d: int, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Process-noise PSD and measurement-variance factor of axis ``d`` at ``theta``."""
        mode = self.modes[d]
        if mode in (TuneMode.Q, TuneMode.Q_AND_R):
            return self.ratio(theta) * self.r_nom_mm2[d], np.ones_like(theta)
        if mode is TuneMode.R:
            return np.full_like(theta, self.q_given[d]), np.exp(theta) / self.r_nom_mm2[d]
        return np.full_like(theta, self.q_fixed[d]), np.ones_like(theta)

    def concentrated(self) -> np.ndarray:
        """(D,) bool: the axes whose scale is concentrated out."""
        return np.array([m is TuneMode.Q_AND_R for m in self.modes])


def _levels(
    rec: Prepared,
    q: float | Sequence[float] | np.ndarray | str | None,
    bandwidth_hz: float | None,
    order: int,
) -> _Levels:
    """The search of each axis, from what is given (``q``, ``bandwidth_hz``, sigma)."""
    D = rec.n_axes
    r_nom = rec.median_var_mm2()
    auto = q is None or (isinstance(q, str) and q == "auto")
    if isinstance(q, str) and q != "auto":
        raise ValueError(f"q must be 'auto', None or a number, got {q!r}")
    trusted = rec.sigma_trusted  # else its scale is fitted (concentrated)
    q_given = None
    if not auto:
        q_given = np.broadcast_to(np.asarray(q, dtype=float).reshape(-1), (D,)).astype(float)
        if np.any(~(q_given >= 0)):
            raise ValueError("q must be >= 0")
    modes = []
    for d in range(D):
        if auto and bandwidth_hz is None:
            modes.append(TuneMode.Q if trusted[d] else TuneMode.Q_AND_R)
        elif auto:  # bandwidth given
            modes.append(TuneMode.FIXED if trusted[d] else TuneMode.Q_AND_R)
        else:
            modes.append(TuneMode.FIXED if trusted[d] else TuneMode.R)
    q_fixed = np.zeros(D)
    for d in range(D):
        if modes[d] is TuneMode.FIXED:
            q_fixed[d] = (
                q_given[d]
                if not auto
                else float(_ratio(rec.step_s, order, np.log(bandwidth_hz)) * r_nom[d])
            )
    return _Levels(tuple(modes), r_nom, q_given, q_fixed, rec.step_s, order)


@dataclass(frozen=True)
class _Scores:
    """Likelihoods of a batch of ``K`` candidates per axis, ``(D, K)`` each."""

    loglik: np.ndarray
    scale: np.ndarray  # the concentrated scale c (1 where not concentrated)
    loglik_alt: np.ndarray | None = None  # after another number of first measurements


class _Search:
    """The likelihood of the noise levels of every axis (one filter pass per batch)."""

    def __init__(self, rec: Prepared, F: StepTable, Q1: StepTable, levels: _Levels):
        self.rec, self.F, self.Q1, self.levels = rec, F, Q1, levels

    def evaluate(self, thetas: np.ndarray, alt: int | None = None) -> _Scores:
        """Scores of ``thetas (D, K)``; with ``alt``, also the likelihood after ``alt``
        first measurements at the scale ``c``."""
        D, K = thetas.shape
        q_psd = np.empty((D, K))
        r_scale = np.empty((D, K))
        for d in range(D):
            q_psd[d], r_scale[d] = self.levels.scales(d, thetas[d])
        axes = np.repeat(np.arange(D), K)
        problem = kalman_problem(
            self.rec, self.F, self.Q1, q_psd.reshape(-1), r_scale.reshape(-1), axes
        )
        fp = forward_pass(problem, n_diffuse_alt=alt)
        ll_plain = fp.loglik()
        ll_conc, c = fp.concentrated()
        conc = np.repeat(self.levels.concentrated(), K)
        ll = np.where(conc, ll_conc, ll_plain).reshape(D, K)
        scale = np.where(conc, c, 1.0).reshape(D, K)
        if alt is None:
            return _Scores(ll, scale)
        a = fp.alt
        # R, Q and P0 all scaled by c: S by c, the innovations unchanged
        ll_alt = -0.5 * (
            a.sum_logS + a.m * np.log(scale.reshape(-1)) + a.sum_nis / scale.reshape(-1)
        )
        ll_alt = np.where(conc, ll_alt - 0.5 * a.m * LOG2PI, a.loglik())
        return _Scores(ll, scale, ll_alt.reshape(D, K))


def _coarse_grid(levels: _Levels) -> np.ndarray:
    """(D, COARSE_POINTS) thetas: 0.05 Hz to Nyquist, or r over eight decades around
    the median measurement variance."""
    D = len(levels.modes)
    lo_f, hi_f = np.log(0.05), np.log(0.5 / levels.step_s)
    coarse = np.empty((D, COARSE_POINTS))
    for d in range(D):
        if levels.modes[d] is TuneMode.R:
            r_grid = np.linspace(np.log(1e-6), np.log(1e2), COARSE_POINTS)
            coarse[d] = np.log(levels.r_nom_mm2[d]) + r_grid
        else:
            coarse[d] = np.linspace(lo_f, hi_f, COARSE_POINTS)
    return coarse


def _maximise(
    search: _Search, searched: np.ndarray, theta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``theta`` (D,) with the ``searched`` axes' maximum-likelihood values, and the
    edge (``""``, ``"low"``, ``"high"``) at which each axis' coarse search ended.

    Every axis runs in every pass (the batch is the same whatever is searched)."""
    modes = search.levels.modes
    D = len(modes)
    edge = np.full(D, "", dtype=object)
    coarse = _coarse_grid(search.levels)
    ll = search.evaluate(coarse).loglik
    fine = np.empty((D, FINE_POINTS))
    for d in range(D):
        i = int(np.nanargmax(ll[d]))
        if searched[d] and i in (0, COARSE_POINTS - 1):
            # bandwidth search: index 0 = lowest bandwidth; r search: index 0 = least
            # noise, i.e. the widest bandwidth
            low = (i == 0) != (modes[d] is TuneMode.R)
            edge[d] = "low" if low else "high"
        a = coarse[d, max(i - 1, 0)]
        b = coarse[d, min(i + 1, COARSE_POINTS - 1)]
        fine[d] = np.linspace(a, b, FINE_POINTS)
    llf = search.evaluate(fine).loglik
    for d in range(D):
        if not searched[d]:
            continue
        theta[d] = refine_peak(fine[d], llf[d], int(np.nanargmax(llf[d])))
        if edge[d]:
            log.debug(
                "axis %d: maximum-likelihood noise level at the %s edge of the search "
                "range (%s = %.3g)",
                d,
                edge[d],
                "r" if modes[d] is TuneMode.R else "bandwidth_hz",
                float(np.exp(theta[d])),
            )
    return theta, edge


def _tune(
    rec: Prepared,
    F: StepTable,
    Q1: StepTable,
    q: float | Sequence[float] | np.ndarray | str | None,
    bandwidth_hz: float | None,
    rank_diffuse: int | None,
) -> tuple[NoiseChoice, np.ndarray | None]:
    """:func:`tune_ranked` (the ranking likelihood None without ``rank_diffuse``)."""
    D = rec.n_axes
    order = F.shape[-1]
    levels = _levels(rec, q, bandwidth_hz, order)
    modes = levels.modes
    search = _Search(rec, F, Q1, levels)
    in_band = np.array([m in (TuneMode.Q, TuneMode.Q_AND_R) for m in modes])
    searched = in_band & (bandwidth_hz is None) | np.array([m is TuneMode.R for m in modes])
    theta = np.zeros(D)
    if bandwidth_hz is not None:
        theta[:] = np.log(bandwidth_hz)
    edge = np.full(D, "", dtype=object)
    if np.any(searched):
        theta, edge = _maximise(search, searched, theta)
    q_psd = np.empty(D)
    r_scale = np.ones(D)
    for d in range(D):
        if modes[d] in (TuneMode.Q, TuneMode.Q_AND_R):
            q_d, _ = levels.scales(d, np.array([theta[d]]))
            q_psd[d] = q_d[0]
        elif modes[d] is TuneMode.R:
            q_psd[d] = levels.q_given[d]
            r_scale[d] = float(np.exp(theta[d]) / levels.r_nom_mm2[d])
        else:
            q_psd[d] = levels.q_fixed[d]
    final = search.evaluate(theta[:, None], rank_diffuse)
    conc = levels.concentrated()
    for d in range(D):
        if conc[d]:
            q_psd[d] *= final.scale[d, 0]
            r_scale[d] *= final.scale[d, 0]
    method = ", ".join(sorted({m.value for m in modes}))
    r_mm2 = levels.r_nom_mm2 * r_scale
    bw_hz = np.array(
        [bandwidth_from_q(q_psd[d], np.sqrt(r_mm2[d]), rec.step_s, order) for d in range(D)]
    )
    choice = NoiseChoice(q_psd, r_scale, r_mm2, bw_hz, final.loglik[:, 0], method, edge)
    return choice, None if final.loglik_alt is None else final.loglik_alt[:, 0]


def tune(
    rec: Prepared,
    F: StepTable,
    Q1: StepTable,
    q: float | Sequence[float] | np.ndarray | str | None,
    bandwidth_hz: float | None,
) -> NoiseChoice:
    """The noise levels by maximum likelihood.

    ``q`` ``"auto"``/None is searched, else fixed (then only an unknown measurement
    noise is searched); ``bandwidth_hz`` fixes the equivalent bandwidth instead (the
    measurement noise's scale is still fitted where it is not trusted).
    """
    return _tune(rec, F, Q1, q, bandwidth_hz, None)[0]


def tune_ranked(
    rec: Prepared,
    F: StepTable,
    Q1: StepTable,
    q: float | Sequence[float] | np.ndarray | str | None,
    bandwidth_hz: float | None,
    rank_diffuse: int,
) -> tuple[NoiseChoice, np.ndarray]:
    """:func:`tune`, and the likelihood ``(D,)`` at the choice after ``rank_diffuse``
    first measurements (to rank models; for a concentrated scale, with the prior scaled
    as the noise), from the same filter pass."""
    choice, ll_rank = _tune(rec, F, Q1, q, bandwidth_hz, rank_diffuse)
    assert ll_rank is not None
    return choice, ll_rank
