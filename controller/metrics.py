"""Tracking metrics: NRMSE of the paper's eq. (17), in percent."""

from __future__ import annotations

import numpy as np

__all__ = ["nrmse_pct", "peak"]


def nrmse_pct(reference: np.ndarray, measured: np.ndarray) -> float:
    """Normalised root-mean-square error, eq. (17), in percent.

    ``100 * sqrt(mean((R - M)^2)) / max(|R|)``.

    Parameters
    ----------
    reference, measured : array_like
        Same-length signals.

    Returns
    -------
    float
        NRMSE in percent (NaN if the reference is identically zero).
    """
    r = np.asarray(reference, float)
    m = np.asarray(measured, float)
    if r.shape != m.shape:
        raise ValueError(f"shape mismatch: {r.shape} vs {m.shape}")
    if r.size == 0:
        raise ValueError("empty signals")
    den = np.max(np.abs(r))
    if den == 0:
        return float("nan")
    return float(100.0 * np.sqrt(np.mean((r - m) ** 2)) / den)


def peak(x: np.ndarray) -> float:
    """Peak absolute value."""
    return float(np.max(np.abs(np.asarray(x, float))))
