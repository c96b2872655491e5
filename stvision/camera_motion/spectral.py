"""Is the camera moving? Significance and zero-lag Wiener smoothing of a motion track.

A parameter's per-frame estimates are the camera's motion plus the references' tracking
noise. The noise is white; a tripod's motion is not: it rings at 5-15 Hz and sways below
1 Hz, with no power near the Nyquist frequency of a camera at 60 frames/s or more. So the
noise level is learned from the track's own spectrum above :data:`F_HIGH` of the Nyquist
frequency, and

- the motion is *significant* when the power below that band exceeds the noise's by more
  than the spread of a noise-only spectrum allows (:func:`significance`): a still camera's
  track is then left out entirely (no compensation, no added noise);
- a significant track is smoothed by spectral subtraction (a Wiener filter whose signal
  spectrum is the measured one less the noise, [1]_), in the discrete cosine basis (the
  spectrum of the track's mirror extension: no wrap-around step at the ends, [2]_), which
  is non-causal and so has no lag (:func:`wiener_smooth`).

References
----------
.. [1] Boll, S. F. (1979) "Suppression of acoustic noise in speech using spectral
   subtraction", IEEE Trans. ASSP 27(2), 113-120.
.. [2] Strang, G. (1999) "The discrete cosine transform", SIAM Review 41(1), 135-147.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = [
    "white_noise_var",
    "F_HIGH",
    "P_FALSE",
    "BAND_HZ",
    "Significance",
    "significance",
    "wiener_smooth",
    "fill_gaps",
]

#: Share of the Nyquist frequency above which a track is taken to hold noise only.
F_HIGH = 0.7

#: False alarm probability of the significance test (a still camera called moving).
P_FALSE = 1e-6

#: Width of the sub-bands the significance test also looks at, Hz.
BAND_HZ = 1.0

#: Half width of the smoothing of the measured spectrum in the Wiener filter, Hz.
SMOOTH_HZ = 0.3


@dataclass(frozen=True)
class Significance:
    """The spectral test of one track.

    Attributes
    ----------
    noise_var : float
        Per-frame noise variance (from the band above ``F_HIGH``).
    ratio : float
        Mean power over the noise's (1 for noise only) in the range or sub-band that stands
        out most against its threshold.
    threshold : float
        That ratio's threshold.
    signal_var : float
        The track's variance less the noise's (>= 0).
    peak_hz : float
        Frequency of the largest excess power (NaN when none).
    """

    noise_var: float
    ratio: float
    threshold: float
    signal_var: float
    peak_hz: float

    @property
    def significant(self) -> bool:
        return bool(self.ratio > self.threshold)


def fill_gaps(y: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``y`` with the samples where ``ok`` is False linearly interpolated (ends held)."""
    y = np.asarray(y, dtype=np.float64)
    ok = np.asarray(ok, bool)
    if ok.all() or not ok.any():
        return np.where(ok, y, 0.0) if not ok.any() else y.copy()
    i = np.arange(len(y))
    return np.interp(i, i[ok], y[ok])


def _dct(y: np.ndarray) -> np.ndarray:
    from scipy.fft import dct

    return dct(y, type=2, norm="ortho")


def significance(y: np.ndarray, ok: np.ndarray, fs_hz: float) -> Significance:
    """The spectral significance test of a track (see module docstring).

    The power below the noise band is compared with the noise's over the whole range and
    over every sub-band of :data:`BAND_HZ` (overlapping by half; a tripod's resonance is
    narrow: its power may stand out of one band and not of the whole range); each
    comparison has a false alarm
    probability below :data:`P_FALSE` / (number of bands), from the chi-squared distribution
    of a noise-only spectrum, widened by the noise level's own uncertainty.

    Parameters
    ----------
    y : (N,)
        The track; ``ok`` marks the frames where it was estimated (gaps interpolated).
    fs_hz : float
        Frame rate.
    """
    ok = np.asarray(ok, bool)
    n = len(y)
    if np.count_nonzero(ok) < 16:
        return Significance(float("nan"), float("nan"), float("inf"), 0.0, float("nan"))
    yy = fill_gaps(y, ok)
    yy = yy - yy[ok].mean()
    c = _dct(yy)
    f = np.arange(n) * fs_hz / (2 * n)
    hi = f > F_HIGH * fs_hz / 2
    lo = ~hi
    lo[0] = False  # the mean
    n_hi = int(np.count_nonzero(hi))
    noise = _noise_level(c[hi])
    # the gaps' interpolation removes noise: count only the share of frames measured
    share = float(np.mean(ok))
    noise_var = noise / max(share, 1e-3)
    starts = np.arange(0.0, fs_hz / 2, BAND_HZ / 2)  # overlapping: a line at an edge counts
    bands = [lo] + [lo & (f >= a) & (f < a + BAND_HZ) for a in starts]
    bands = [b for b in bands if np.count_nonzero(b) >= 4]
    best = (-np.inf, float("nan"), float("inf"))
    widen = 1.0 + 3.0 * np.sqrt(2.0 / max(n_hi, 1))
    for b in bands:
        m = int(np.count_nonzero(b))
        ratio = float(np.mean(c[b] ** 2)) / noise if noise > 0 else float("nan")
        thr = _chi2_isf(P_FALSE / len(bands), m) / m * widen
        if np.isfinite(ratio) and ratio / thr > best[0]:
            best = (ratio / thr, ratio, thr)
    excess = np.clip(c[lo] ** 2 - noise, 0.0, None)
    signal_var = float(np.sum(excess)) / n
    peak = float(f[lo][np.argmax(_smooth(excess, 5))]) if excess.any() else float("nan")
    return Significance(noise_var, best[1], best[2], signal_var, peak)


@functools.lru_cache(maxsize=4096)
def _chi2_isf(p: float, dof: int) -> float:
    """``scipy.stats.chi2.isf(p, dof)``, remembered: the live path asks for the same few
    hundred thresholds at every update (~0.2 ms each through scipy.stats)."""
    from scipy.stats import chi2

    return float(chi2.isf(p, dof))


def white_noise_var(y: np.ndarray, ok: np.ndarray) -> float:
    """Per-frame variance of a track's white noise, from its spectrum above :data:`F_HIGH`
    of the Nyquist frequency (NaN with fewer than 16 frames)."""
    ok = np.asarray(ok, bool)
    n = len(y)
    if np.count_nonzero(ok) < 16:
        return float("nan")
    yy = fill_gaps(y, ok)
    c = _dct(yy - yy[ok].mean())
    hi = np.arange(n) / (2 * n) > F_HIGH / 2
    return _noise_level(c[hi]) / max(float(np.mean(ok)), 1e-3)


def _noise_level(c: np.ndarray) -> float:
    """Variance of white-noise coefficients ``c``: their mean square, the largest 2 % left
    out (a spectral line in the band), corrected for that cut (chi^2 with one dof)."""
    if len(c) == 0:
        return float("nan")
    c2 = np.sort(c**2)
    k = max(1, int(round(0.98 * len(c2))))
    # E[x^2 | x^2 < q^2] for a unit normal with P(|x| < q) = 0.98 (q = 2.326):
    # (0.98 - 2 q phi(q)) / 0.98
    return float(np.mean(c2[:k])) / (0.8735 if k < len(c2) else 1.0)


def _smooth(a: np.ndarray, half: int) -> np.ndarray:
    """Moving average over ``2 half + 1`` samples (edges: the samples there are)."""
    if half <= 0 or len(a) < 3:
        return a
    k = np.ones(2 * half + 1)
    num = np.convolve(a, k, mode="same")
    den = np.convolve(np.ones_like(a), k, mode="same")
    return num / den


def wiener_smooth(
    y: np.ndarray, ok: np.ndarray, fs_hz: float, noise_var: float
) -> tuple[np.ndarray, float]:
    """Zero-lag Wiener smoothing of a track by spectral subtraction.

    Parameters
    ----------
    y : (N,), ok : (N,) bool
        The track and where it was estimated.
    fs_hz : float
    noise_var : float
        Per-frame noise variance (:attr:`Significance.noise_var`).

    Returns
    -------
    smoothed : (N,)
    var_share : float
        The smoothed track's error variance over the raw noise variance (the mean gain).
    """
    from scipy.fft import idct

    n = len(y)
    yy = fill_gaps(y, ok)
    mean = float(yy.mean())
    c = _dct(yy - mean)
    noise = noise_var * max(float(np.mean(ok)), 1e-3)
    # the signal spectrum: the measured one, smoothed over +-SMOOTH_HZ, less the noise
    half = max(2, int(round(SMOOTH_HZ / (fs_hz / (2 * n)))))
    p = _smooth(c**2, half)
    g = np.clip(1.0 - noise / np.maximum(p, 1e-300), 0.0, 1.0)
    f = np.arange(n) * fs_hz / (2 * n)
    g[f > F_HIGH * fs_hz / 2] = 0.0
    g[0] = 1.0
    out = idct(g * c, type=2, norm="ortho") + mean
    return out, float(np.mean(g))
