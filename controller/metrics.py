"""Tracking metrics for the controller: NRMSE (eq. 17) and peak, from :mod:`stvision.stats`."""

from __future__ import annotations

from stvision.stats import nrmse_pct, peak

__all__ = ["nrmse_pct", "peak"]
