"""Small statistics shared by the pipeline, the live path, the controller and the benchmarks.

One home for two facts that several stages report:

- :func:`nrmse_pct`, the normalised RMS error of eq. (17) of the paper, with one rule for
  missing samples;
- :func:`summary_ms`, the latency/timing summary (``n``, ``median``, ``p99``, ``max``,
  ``mean``, all in milliseconds) printed by ``live``, ``listen`` and ``control``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

__all__ = ["SUMMARY_KEYS", "nrmse_pct", "peak", "summary_ms"]

#: Keys of :func:`summary_ms`, in the order they are printed.
SUMMARY_KEYS = ("n", "median", "p99", "max", "mean")


def nrmse_pct(reference: np.ndarray, measured: np.ndarray) -> float:
    """Normalised root-mean-square error, eq. (17) of the paper, in percent.

    ``100 * sqrt(mean((R - M)^2)) / max|R|`` over the samples where both signals are
    finite.

    Parameters
    ----------
    reference, measured : array_like
        Signals of the same shape (the reference is the truth or the command).

    Returns
    -------
    float
        NRMSE in percent; NaN when no sample pair is finite or the reference is
        identically zero there.

    Raises
    ------
    ValueError
        If the shapes differ.
    """
    r = np.asarray(reference, dtype=np.float64)
    m = np.asarray(measured, dtype=np.float64)
    if r.shape != m.shape:
        raise ValueError(f"shape mismatch: {r.shape} vs {m.shape}")
    ok = np.isfinite(r) & np.isfinite(m)
    if not ok.any():
        return math.nan
    if not ok.all():
        r, m = r[ok], m[ok]
    den = np.max(np.abs(r))
    if den == 0:
        return math.nan
    return float(100.0 * np.sqrt(np.mean((r - m) ** 2)) / den)


def peak(x: np.ndarray) -> float:
    """Peak absolute value of a signal (``max |x|``)."""
    return float(np.max(np.abs(np.asarray(x, dtype=np.float64))))


def summary_ms(values_ms: Iterable[float] | np.ndarray) -> dict[str, float]:
    """Summary of timings in milliseconds: ``n``, ``median``, ``p99``, ``max``, ``mean``.

    Non-finite values are left out (``n`` counts the finite ones). With no finite value the
    statistics are NaN and ``n`` is 0, so a caller can tell "nothing measured" from a
    measurement.
    """
    a = np.asarray(values_ms if isinstance(values_ms, np.ndarray) else list(values_ms), float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"n": 0, "median": math.nan, "p99": math.nan, "max": math.nan, "mean": math.nan}
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }
