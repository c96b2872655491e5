"""Simulated accelerometer and the accelerometer CSV format.

File format (long, one row per sample and target)::

    time_s,target,ax_mm_s2
    0.000000,floor1,12.5
    ...

``time_s`` is on the accelerometer's own clock. The reader also accepts an ``ax_g``
column (acceleration in standard gravities, g = 9806.65 mm/s^2) instead of ``ax_mm_s2``.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping
from os import PathLike
from pathlib import Path

import numpy as np

from stvision.errors import InputError

__all__ = [
    "G_MM_S2",
    "simulate_accelerometer",
    "write_accelerometer_csv",
    "read_accelerometer_csv",
]

G_MM_S2 = 9806.65
"""Standard gravity in mm/s^2."""


def simulate_accelerometer(
    t_true_s: np.ndarray,
    a_true_mm_s2: np.ndarray,
    *,
    rate_hz: float = 1000.0,
    noise_density_mm_s2_rt_hz: float = 1.0,
    bias_mm_s2: float = 0.0,
    bias_drift_mm_s2_rt_s: float = 0.0,
    clock_offset_s: float = 0.0,
    t_start_s: float | None = None,
    seed: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate an accelerometer sampling a true acceleration history.

    Parameters
    ----------
    t_true_s, a_true_mm_s2 : ndarray, shape (N,)
        True acceleration on the reference (camera) clock, sampled densely enough for
        cubic interpolation (e.g. >= 10x the motion's highest frequency).
    rate_hz : float
        The accelerometer's sample rate.
    noise_density_mm_s2_rt_hz : float
        White-noise density (one-sided) in mm/s^2/sqrt(Hz); the per-sample std is
        ``density * sqrt(rate_hz / 2)`` (noise band-limited to Nyquist). 1 mm/s^2/sqrt(Hz)
        is about 100 ug/sqrt(Hz).
    bias_mm_s2 : float
        Constant bias.
    bias_drift_mm_s2_rt_s : float
        Bias random walk: the bias changes by this std over one second.
    clock_offset_s : float
        Accelerometer clock minus reference clock: the sample stamped ``t`` measures the
        motion at reference time ``t - clock_offset_s``.
    t_start_s : float, optional
        First time stamp on the accelerometer's clock (default: the first that falls in
        the truth's span).
    seed : int, optional
        Random seed.

    Returns
    -------
    t_s : ndarray
        Sample times on the accelerometer's clock.
    a_mm_s2 : ndarray
        Measured acceleration.
    """
    from scipy.interpolate import CubicSpline

    t = np.asarray(t_true_s, dtype=float)
    a = np.asarray(a_true_mm_s2, dtype=float)
    if t.ndim != 1 or t.shape != a.shape or t.size < 4:
        raise ValueError("t_true_s and a_true_mm_s2 must be 1-D arrays of one length >= 4")
    if not np.all(np.diff(t) > 0):
        raise ValueError("t_true_s must be increasing")
    if not rate_hz > 0:
        raise ValueError("rate_hz must be > 0")
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    lo = t[0] + clock_offset_s
    hi = t[-1] + clock_offset_s
    t0 = lo if t_start_s is None else float(t_start_s)
    n = int(math.floor((hi - t0) / dt + 1e-9)) + 1
    ts = t0 + dt * np.arange(max(n, 0))
    ts = ts[(ts >= lo - 1e-12) & (ts <= hi + 1e-12)]
    t_ref = np.clip(ts - clock_offset_s, t[0], t[-1])
    a_meas = CubicSpline(t, a)(t_ref)
    a_meas += bias_mm_s2
    if bias_drift_mm_s2_rt_s > 0 and ts.size:
        steps = rng.standard_normal(ts.size) * bias_drift_mm_s2_rt_s * math.sqrt(dt)
        steps[0] = 0.0
        a_meas += np.cumsum(steps)
    sigma = noise_density_mm_s2_rt_hz * math.sqrt(rate_hz / 2.0)
    a_meas += rng.standard_normal(ts.size) * sigma
    return ts, a_meas


def write_accelerometer_csv(
    path: str | PathLike[str],
    records: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    in_g: bool = False,
) -> Path:
    """Write accelerometer records ``{target: (t_s, ax_mm_s2)}`` to a CSV file.

    With ``in_g`` the column is ``ax_g`` (divided by :data:`G_MM_S2`). Rows are sorted by
    time, then target.
    """
    rows: list[tuple[float, str, float]] = []
    for target, (t_s, a) in records.items():
        t_arr = np.asarray(t_s, dtype=float).reshape(-1)
        a_arr = np.asarray(a, dtype=float).reshape(-1)
        if t_arr.shape != a_arr.shape:
            raise ValueError(f"target {target!r}: t_s and ax have different lengths")
        rows.extend(zip(t_arr.tolist(), [target] * t_arr.size, a_arr.tolist(), strict=True))
    rows.sort(key=lambda r: (r[0], r[1]))
    col = "ax_g" if in_g else "ax_mm_s2"
    scale = 1.0 / G_MM_S2 if in_g else 1.0
    p = Path(path)
    with p.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "target", col])
        for t, target, a in rows:
            w.writerow([f"{t:.9f}", target, f"{a * scale:.9g}"])
    return p


def read_accelerometer_csv(path: str | PathLike[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read an accelerometer CSV into ``{target: (t_s, ax_mm_s2)}`` sorted by time.

    Raises
    ------
    InputError
        Missing file, missing columns, or a malformed number.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise InputError(f"cannot read accelerometer file {p}: {e.strerror or e}") from e
    reader = csv.DictReader(io.StringIO(text))
    fields = [c.strip() for c in (reader.fieldnames or [])]
    reader.fieldnames = fields
    if "time_s" not in fields or "target" not in fields:
        raise InputError(f"{p}: accelerometer file needs columns time_s,target,ax_mm_s2 (or ax_g)")
    if "ax_mm_s2" in fields:
        col, scale = "ax_mm_s2", 1.0
    elif "ax_g" in fields:
        col, scale = "ax_g", G_MM_S2
    else:
        raise InputError(f"{p}: accelerometer file needs an ax_mm_s2 or ax_g column")
    data: dict[str, tuple[list[float], list[float]]] = {}
    for line, row in enumerate(reader, start=2):
        try:
            t = float(row["time_s"])
            a = float(row[col]) * scale
        except (TypeError, ValueError) as e:
            raise InputError(f"{p}, line {line}: malformed number ({e})") from e
        target = (row["target"] or "").strip()
        if not target:
            raise InputError(f"{p}, line {line}: empty target")
        ts, as_ = data.setdefault(target, ([], []))
        ts.append(t)
        as_.append(a)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for target, (ts, as_) in data.items():
        t_arr = np.asarray(ts)
        a_arr = np.asarray(as_)
        order = np.argsort(t_arr, kind="stable")
        out[target] = (t_arr[order], a_arr[order])
    return out
