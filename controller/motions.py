"""Ground motions: PEER AT2/VT2/DT2 reader, CSV reader, preprocessing and synthetic records.

Readers return a :class:`Record` (uniformly sampled acceleration in g, or displacement in
mm for ``time_s,disp_mm`` CSV files). :func:`prepare` turns a record into a table reference
(:class:`Motion`: displacement, velocity and acceleration at the control rate, mutually
consistent) with baseline correction, band-pass filtering, integration, time scaling and
scaling to a peak displacement.

The PEER header is parsed leniently: ``NPTS=  3000, DT= .0200 SEC`` with or without a
trailing comma or text, ``DT=`` before ``NPTS=``, and the older layout with a bare line
``3000  0.0200`` (NPTS then DT) in the header. The number of values must equal NPTS;
malformed values are reported with the file's line number.
"""

from __future__ import annotations

import csv
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal

from stvision.errors import InputError

__all__ = [
    "G_MM_S2",
    "Motion",
    "Record",
    "integrate",
    "load_record",
    "prepare",
    "read_csv",
    "read_peer",
    "synthetic_record",
]

log = logging.getLogger(__name__)

G_MM_S2 = 9806.65

#: sample periods accepted from a file, s
DT_RANGE_S = (1e-5, 1.0)
#: most values a record file may declare
MAX_POINTS = 50_000_000
#: largest |value| of a record, by unit (100 g, 1 km/s, 1 km: beyond any ground motion)
MAX_ABS = {"g": 100.0, "cm/s": 1e5, "cm": 1e5, "mm": 1e6}


@dataclass(frozen=True)
class Record:
    """A uniformly sampled record as read from a file.

    Attributes
    ----------
    name : str
        Short name (file stem or ``synthetic-<seed>``).
    dt_s : float
        Sample period.
    values : ndarray
        Samples in ``unit``.
    unit : str
        ``'g'`` (acceleration), ``'cm/s'``, ``'cm'`` (PEER VT2/DT2) or ``'mm'``.
    """

    name: str
    dt_s: float
    values: np.ndarray
    unit: str

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(self.values.size) * self.dt_s


@dataclass(frozen=True)
class Motion:
    """A table reference: consistent displacement, velocity, acceleration at ``dt_s``."""

    name: str
    dt_s: float
    d_mm: np.ndarray
    v_mm_s: np.ndarray
    a_mm_s2: np.ndarray
    scale: float = 1.0

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(self.d_mm.size) * self.dt_s

    @property
    def duration_s(self) -> float:
        return (self.d_mm.size - 1) * self.dt_s


_NPTS = re.compile(r"NPTS\s*=\s*([0-9]+)", re.I)
_DT = re.compile(r"DT\s*=\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)", re.I)
_UNIT = (("UNITS OF G", "g"), ("CM/S", "cm/s"), ("CM/SEC", "cm/s"), ("UNITS OF CM", "cm"))


def read_peer(path: str | Path) -> Record:
    """Read a PEER NGA ``.AT2`` (g), ``.VT2`` (cm/s) or ``.DT2`` (cm) file.

    Raises
    ------
    InputError
        Missing/unreadable file, no NPTS/DT in the header, a malformed value (with its line
        number) or a value count different from NPTS.
    """
    p = Path(path)
    try:
        lines = p.read_text(errors="replace").splitlines()
    except OSError as exc:
        raise InputError(f"cannot read {p}: {exc.strerror or exc}") from None
    npts = dt = None
    unit = {".at2": "g", ".vt2": "cm/s", ".dt2": "cm"}.get(p.suffix.lower(), "g")
    data_start = None
    for i, line in enumerate(lines[:12]):
        up = line.upper()
        for key, u in _UNIT:
            if key in up:
                unit = u
                break
        mn, md = _NPTS.search(line), _DT.search(line)
        if mn and md:
            npts, dt = int(mn.group(1)), float(md.group(1))
            data_start = i + 1
            break
        # older layout: a line of exactly two numbers, NPTS (integer) then DT
        toks = line.replace(",", " ").split()
        if i >= 2 and len(toks) >= 2 and re.fullmatch(r"[0-9]+", toks[0]):
            try:
                cand_dt = float(toks[1])
            except ValueError:
                continue
            if 0 < cand_dt < 1 and (len(toks) == 2 or not _is_float(toks[2])):
                npts, dt = int(toks[0]), cand_dt
                data_start = i + 1
                break
    if npts is None or dt is None or data_start is None:
        raise InputError(f"{p}: no 'NPTS=' and 'DT=' found in the header (first 12 lines)")
    if dt <= 0 or npts <= 0:
        raise InputError(f"{p}:{data_start}: NPTS and DT must be positive")
    if not DT_RANGE_S[0] <= dt <= DT_RANGE_S[1]:
        raise InputError(
            f"{p}:{data_start}: DT= {dt:g} s is out of range [{DT_RANGE_S[0]:g}, "
            f"{DT_RANGE_S[1]:g}] s (recorded motions are sampled at 0.001 .. 0.05 s)"
        )
    if npts > MAX_POINTS:
        raise InputError(f"{p}:{data_start}: NPTS={npts} is more than {MAX_POINTS} points")
    vals: list[float] = []
    for j, line in enumerate(lines[data_start:], start=data_start + 1):
        for tok in line.split():
            try:
                vals.append(float(tok))
            except ValueError:
                raise InputError(f"{p}:{j}: not a number: {tok!r}") from None
    arr = np.asarray(vals)
    if arr.size != npts:
        raise InputError(f"{p}: header says NPTS={npts} but the file has {arr.size} values")
    _check_values(p, arr, unit)
    return Record(p.stem, dt, arr, unit)


def _check_values(p: Path, values: np.ndarray, unit: str, lines: np.ndarray | None = None) -> None:
    """Every value finite and below :data:`MAX_ABS` of its unit (with its line if known)."""
    lim = MAX_ABS[unit]
    bad = ~(np.abs(values) <= lim)  # also NaN
    if bad.any():
        k = int(np.argmax(bad))
        at = f":{int(lines[k])}" if lines is not None else ""
        raise InputError(
            f"{p}{at}: value {values[k]:g} {unit} is not finite or beyond +-{lim:g} {unit}"
        )


def _is_float(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def read_csv(path: str | Path) -> Record:
    """Read a CSV with a header ``time_s,acc_g`` or ``time_s,disp_mm`` (uniform sampling).

    Raises
    ------
    InputError
        Unknown columns, bad numbers (with line number), non-uniform time steps.
    """
    p = Path(path)
    try:
        fh = p.open(newline="", encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read {p}: {exc.strerror or exc}") from None
    try:
        with fh:
            return _read_csv_rows(p, csv.reader(fh))
    except csv.Error as exc:  # a NUL byte, an unterminated quote...
        raise InputError(f"{p}: not a CSV file ({exc})") from None


def _read_csv_rows(p: Path, rows: Any) -> Record:
    """The :class:`Record` of a CSV motion file's rows (see :func:`read_csv`)."""
    try:
        header = [h.strip() for h in next(rows)]
    except StopIteration:
        raise InputError(f"{p}: empty file") from None
    if "time_s" not in header or not ({"acc_g", "disp_mm"} & set(header)):
        raise InputError(f"{p}:1: expected columns 'time_s' and 'acc_g' or 'disp_mm'")
    col = "acc_g" if "acc_g" in header else "disp_mm"
    it, iv = header.index("time_s"), header.index(col)
    t, v, lines = [], [], []
    for ln, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            t.append(float(row[it]))
            v.append(float(row[iv]))
        except (ValueError, IndexError):
            raise InputError(f"{p}:{ln}: bad row {','.join(row)[:60]!r}") from None
        lines.append(ln)
        if len(t) > MAX_POINTS:
            raise InputError(f"{p}: more than {MAX_POINTS} samples")
    if len(t) < 3:
        raise InputError(f"{p}: fewer than 3 samples")
    ta = np.asarray(t)
    unit = "g" if col == "acc_g" else "mm"
    if not np.all(np.isfinite(ta)):
        k = int(np.argmax(~np.isfinite(ta)))
        raise InputError(f"{p}:{lines[k]}: time_s {ta[k]} is not finite")
    _check_values(p, np.asarray(v), unit, np.asarray(lines))
    dts = np.diff(ta)
    dt = float(np.median(dts))
    if dt <= 0 or np.max(np.abs(dts - dt)) > 1e-3 * dt + 1e-9:
        raise InputError(f"{p}: time_s must be increasing with a uniform step")
    if not DT_RANGE_S[0] <= dt <= DT_RANGE_S[1]:
        raise InputError(
            f"{p}: the time step {dt:g} s is out of range [{DT_RANGE_S[0]:g}, {DT_RANGE_S[1]:g}] s"
        )
    return Record(p.stem, dt, np.asarray(v), unit)


def load_record(path: str | Path) -> Record:
    """Read a record by file extension (``.AT2``/``.VT2``/``.DT2`` or ``.csv``)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"motion file not found: {p}")
    if p.suffix.lower() == ".csv":
        return read_csv(p)
    return read_peer(p)


def integrate(a: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and displacement from acceleration, exact for piecewise-linear ``a``.

    Starts from rest (``v[0] = d[0] = 0``), the convention of PEER's VT2/DT2 files.
    """
    a = np.asarray(a, float)
    dv = 0.5 * (a[1:] + a[:-1]) * dt_s
    v = np.concatenate([[0.0], np.cumsum(dv)])
    dd = v[:-1] * dt_s + (a[:-1] / 3.0 + a[1:] / 6.0) * dt_s**2
    d = np.concatenate([[0.0], np.cumsum(dd)])
    return v, d


def synthetic_record(
    duration_s: float = 20.0,
    dt_s: float = 0.005,
    seed: int = 0,
    pga_g: float = 0.3,
    f_g_hz: float = 2.5,
    zeta_g: float = 0.6,
    f_f_hz: float = 0.25,
    zeta_f: float = 0.6,
    t_rise_s: float = 2.0,
    t_strong_s: float = 6.0,
) -> Record:
    """Seeded Kanai-Tajimi / Clough-Penzien filtered white noise with an envelope.

    White noise passes the Kanai-Tajimi filter ``(2 z_g w_g s + w_g^2)/(s^2 + 2 z_g w_g s +
    w_g^2)`` and the Clough-Penzien high-pass ``s^2/(s^2 + 2 z_f w_f s + w_f^2)``, then a
    Jennings-type envelope (quadratic rise, flat strong phase, exponential decay to ~5 %).
    The result is scaled to ``pga_g``. Deterministic for a given seed.
    """
    n = int(round(duration_s / dt_s)) + 1
    rng = np.random.default_rng(seed)
    w = rng.standard_normal(n) / math.sqrt(dt_s)
    wg, wf = 2 * math.pi * f_g_hz, 2 * math.pi * f_f_hz
    kt = ([2 * zeta_g * wg, wg**2], [1.0, 2 * zeta_g * wg, wg**2])
    cp = ([1.0, 0.0, 0.0], [1.0, 2 * zeta_f * wf, wf**2])
    num = np.polymul(kt[0], cp[0])
    den = np.polymul(kt[1], cp[1])
    bz, az = scipy.signal.bilinear(num, den, fs=1 / dt_s)
    a = scipy.signal.lfilter(bz, az, w)
    t = np.arange(n) * dt_s
    t_decay = max(duration_s - t_rise_s - t_strong_s, 1e-6)
    env = np.where(
        t < t_rise_s,
        (t / t_rise_s) ** 2,
        np.where(
            t < t_rise_s + t_strong_s,
            1.0,
            np.exp(-3.0 * np.clip((t - t_rise_s - t_strong_s) / t_decay, 0.0, 50.0)),
        ),
    )
    a = a * env
    a *= pga_g / np.max(np.abs(a))
    return Record(f"synthetic-{seed}", dt_s, a, "g")


def _taper_end(d, v, a, dt_s: float, t_ramp_s: float):
    """Multiply ``d`` by a raised-cosine end taper, with ``v``, ``a`` by the product rule."""
    n = d.size
    nr = min(int(round(t_ramp_s / dt_s)), n // 3)
    if nr < 2:
        return d, v, a
    w = np.ones(n)
    w1 = np.zeros(n)
    w2 = np.zeros(n)
    tr = (nr - 1) * dt_s
    x = math.pi * np.arange(nr) * dt_s / tr  # 0 .. pi over the ramp
    w[-nr:] = 0.5 * (1 + np.cos(x))
    w1[-nr:] = -0.5 * math.pi / tr * np.sin(x)
    w2[-nr:] = -0.5 * (math.pi / tr) ** 2 * np.cos(x)
    return d * w, v * w + d * w1, a * w + 2 * v * w1 + d * w2


def prepare(
    rec: Record,
    dt_s: float = 1e-3,
    peak_disp_mm: float | None = None,
    time_scale: float = 1.0,
    duration_s: float | None = None,
    f_high_hz: float = 0.1,
    f_low_hz: float | None = 25.0,
    stroke_mm: float | None = None,
    pad_s: float = 0.5,
) -> Motion:
    """Turn a record into a table reference at the control rate.

    Steps: time scaling (``t -> t * time_scale``); linear interpolation of the acceleration to
    ``dt_s`` (displacement records: cubic interpolation, then differentiation); zero padding
    of ``pad_s`` at both ends; cosine tapers; zero-phase Butterworth band-pass (4th order,
    ``f_high_hz`` .. ``f_low_hz``); integration to velocity and displacement; removal of a
    cubic displacement baseline (and its derivatives from velocity and acceleration, so the
    three stay consistent); scaling to ``peak_disp_mm``.

    Parameters
    ----------
    stroke_mm : float, optional
        Table stroke. A requested ``peak_disp_mm`` beyond it raises :class:`InputError`; an
        unscaled record beyond it is scaled to 90 % of the stroke with a warning.
    """
    if time_scale <= 0:
        raise InputError("--time-scale must be positive")
    if dt_s <= 0:
        raise InputError("the control period must be positive")
    if peak_disp_mm is not None and peak_disp_mm <= 0:
        raise InputError("--peak-disp-mm must be positive")
    if stroke_mm is not None and peak_disp_mm is not None and peak_disp_mm > stroke_mm:
        raise InputError(
            f"--peak-disp-mm {peak_disp_mm:g} is beyond the table's stroke (+-{stroke_mm:g} mm)"
        )
    dt_rec = rec.dt_s * time_scale
    t_rec = np.arange(rec.values.size) * dt_rec
    if duration_s is not None:
        keep = t_rec <= duration_s + 1e-12
        t_rec = t_rec[keep]
        vals = rec.values[keep]
    else:
        vals = rec.values
    if t_rec.size < 4:
        raise InputError(f"{rec.name}: record too short")
    t_end = t_rec[-1]
    if not t_end >= 4 * dt_s:
        raise InputError(
            f"{rec.name}: the record lasts {t_end:.3g} s, less than 4 control periods "
            f"({4 * dt_s:.3g} s)"
        )
    npad = int(round(pad_s / dt_s))
    t_fine = np.arange(int(math.floor(t_end / dt_s + 1e-9)) + 1) * dt_s
    if rec.unit == "g":
        a = np.interp(t_fine, t_rec, vals * G_MM_S2)
    elif rec.unit in ("mm", "cm"):
        from scipy.interpolate import CubicSpline

        dmm = vals * (10.0 if rec.unit == "cm" else 1.0)
        a = CubicSpline(t_rec, dmm)(t_fine, 2)
    else:
        raise InputError(f"{rec.name}: cannot use a {rec.unit} record as a reference")
    # taper the ends, pad with zeros
    nt = min(max(int(round(1.0 / dt_s)), 2), a.size // 4)
    win = np.ones(a.size)
    ramp = 0.5 * (1 - np.cos(np.linspace(0, math.pi, nt)))
    win[:nt], win[-nt:] = ramp, ramp[::-1]
    a = np.concatenate([np.zeros(npad), a * win, np.zeros(npad)])
    fs = 1.0 / dt_s
    f_low = f_low_hz if (f_low_hz and f_low_hz < 0.45 / dt_rec) else None
    if f_high_hz and f_low:
        sos = scipy.signal.butter(4, [f_high_hz, f_low], btype="band", fs=fs, output="sos")
    elif f_high_hz:
        sos = scipy.signal.butter(4, f_high_hz, btype="high", fs=fs, output="sos")
    elif f_low:
        sos = scipy.signal.butter(4, f_low, btype="low", fs=fs, output="sos")
    else:
        sos = None
    if sos is not None:
        a = scipy.signal.sosfiltfilt(sos, a)
    v, d = integrate(a, dt_s)
    # baseline: c2 t^2 + c3 t^3 fitted to the displacement (keeps d(0) = v(0) = 0), removed
    # consistently from v and a; then a smooth taper brings the table back to rest at the end
    t = np.arange(d.size) * dt_s
    basis = np.stack([t**2, t**3], axis=1)
    c, *_ = np.linalg.lstsq(basis, d, rcond=None)
    d = d - basis @ c
    v = v - (2 * c[0] * t + 3 * c[1] * t**2)
    a = a - (2 * c[0] + 6 * c[1] * t)
    d, v, a = _taper_end(d, v, a, dt_s, max(2 * pad_s, 1.0))
    peak = float(np.max(np.abs(d)))
    if peak == 0:
        raise InputError(f"{rec.name}: the record has no motion")
    scale = 1.0
    if peak_disp_mm is not None:
        scale = peak_disp_mm / peak
    elif stroke_mm is not None and peak > stroke_mm:
        scale = 0.9 * stroke_mm / peak
        log.warning(
            "%s: peak displacement %.1f mm exceeds the stroke +-%.0f mm; scaled to %.1f mm",
            rec.name,
            peak,
            stroke_mm,
            0.9 * stroke_mm,
        )
    return Motion(rec.name, dt_s, d * scale, v * scale, a * scale, scale)
