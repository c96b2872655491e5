"""Accuracy of a result against ground truth (synthetic scenes).

Compares a result CSV (``stvision extract -o``) with a scene's ``truth.csv`` frame by frame
and target by target. Metrics:

- displacement RMS error in mm (per axis, over frames where the result is valid), and in
  pixel-equivalent units when the scene's ``mm_per_px`` is known;
- NRMSE of eq. (17) of the paper, ``RMS(truth - measured) / max|truth|`` in percent, for
  displacement, velocity and acceleration along x (the shaking direction);
- the share of frames that are valid.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stvision.errors import InputError
from stvision.stats import nrmse_pct

__all__ = ["TargetAccuracy", "read_table", "nrmse_pct", "compare_to_truth"]


def read_table(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Read a long-format CSV (result or truth) into ``{target: {column: array}}``.

    Empty cells become NaN; rows are sorted by frame.
    """
    path = Path(path)
    try:
        fh = path.open(newline="")
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror}") from None
    with fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or not {"frame", "target"} <= set(reader.fieldnames):
            raise InputError(f"{path}: not a result/truth CSV (needs frame and target columns)")
        cols = [c for c in reader.fieldnames if c != "target"]
        acc: dict[str, dict[str, list[float]]] = {}
        for lineno, row in enumerate(reader, start=2):
            d = acc.setdefault(row["target"], {c: [] for c in cols})
            for c in cols:
                v = row.get(c, "")
                try:
                    d[c].append(float(v) if v not in ("", None) else math.nan)
                except ValueError:
                    raise InputError(f"{path}:{lineno}: bad number {v!r} in column {c}") from None
    out: dict[str, dict[str, np.ndarray]] = {}
    for name, d in acc.items():
        arrays = {c: np.asarray(v) for c, v in d.items()}
        order = np.argsort(arrays["frame"], kind="stable")
        out[name] = {c: a[order] for c, a in arrays.items()}
    return out


@dataclass(frozen=True)
class TargetAccuracy:
    """Accuracy of one target against truth (see module docstring)."""

    target: str
    frames: int
    valid_share: float
    rms_x_mm: float
    rms_y_mm: float
    rms_px: float
    nrmse_disp_pct: float
    nrmse_vel_pct: float
    nrmse_acc_pct: float

    def as_row(self) -> dict[str, float | str | int]:
        return dict(self.__dict__)


def compare_to_truth(
    result_csv: str | Path,
    truth_csv: str | Path,
    mm_per_px: dict[str, float] | None = None,
    skip_s: float = 0.0,
) -> list[TargetAccuracy]:
    """Compare a result CSV with a truth CSV.

    Parameters
    ----------
    result_csv, truth_csv : path
        ``stvision extract -o`` output and the scene's ``truth.csv``.
    mm_per_px : dict, optional
        Pixel footprint per target (``scene.json``), for the pixel-equivalent error.
    skip_s : float
        Leave out the first ``skip_s`` seconds (estimator start-up).

    Returns
    -------
    list of TargetAccuracy
        One per target present in both files (the reference excluded).
    """
    res = read_table(result_csv)
    tru = read_table(truth_csv)
    out: list[TargetAccuracy] = []
    for name, r in res.items():
        if name not in tru:
            continue
        t = tru[name]
        if np.allclose(t["x_mm"], 0) and np.allclose(t["y_mm"], 0):
            continue  # the fixed reference
        common, ir, it = np.intersect1d(r["frame"], t["frame"], return_indices=True)
        if common.size == 0:
            continue
        rr = {k: v[ir] for k, v in r.items()}
        tt = {k: v[it] for k, v in t.items()}
        keep = tt["time_s"] >= tt["time_s"][0] + skip_s
        valid = (rr.get("valid", np.ones(common.size)) > 0) & keep
        ex = (rr["x_mm"] - tt["x_mm"])[valid]
        ey = (rr["y_mm"] - tt["y_mm"])[valid]
        rms_x = float(np.sqrt(np.nanmean(ex**2))) if ex.size else math.nan
        rms_y = float(np.sqrt(np.nanmean(ey**2))) if ey.size else math.nan
        mpp = (mm_per_px or {}).get(name)
        rms_px = (
            float(np.sqrt(np.nanmean(ex**2 + ey**2) / 2)) / mpp if (mpp and ex.size) else math.nan
        )

        def nr(col: str, valid: np.ndarray = valid, rr: dict = rr, tt: dict = tt) -> float:
            if col not in rr or not np.isfinite(rr[col][valid]).any():
                return math.nan
            return nrmse_pct(tt[col][valid], rr[col][valid])

        out.append(
            TargetAccuracy(
                name,
                int(common.size),
                float(np.mean(rr.get("valid", np.ones(common.size))[keep] > 0)),
                rms_x,
                rms_y,
                rms_px,
                nr("x_mm"),
                nr("vx_mm_s"),
                nr("ax_mm_s2"),
            )
        )
    return out
