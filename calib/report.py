"""Calibration report: RMS, per-view RMS, image coverage, parameter uncertainty, warnings.

The uncertainty table gives, for every parameter, the formal (Gauss-Newton) standard deviation,
the linearised and the re-solved leave-one-view-out ones (:mod:`calib.uncertainty`) and the
3-sigma interval from the larger of the last two; a parameter whose two leave-one-view-out
estimates differ by more than :data:`MAX_STD_RATIO` is named in a warning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.detect import Detection
from calib.solve import Calibration

__all__ = [
    "Thresholds",
    "coverage_grid",
    "warnings",
    "format_report",
    "refinement_line",
    "MAX_STD_RATIO",
]

#: the two leave-one-view-out standard deviations must agree within this factor
MAX_STD_RATIO = 1.5


@dataclass(frozen=True)
class Thresholds:
    """When the report warns.

    Attributes
    ----------
    min_views : int
        Fewer used views than this: "too few views".
    min_coverage : float
        Fraction of coverage cells with at least one corner.
    max_rms_px : float
        Overall RMS reprojection error.
    max_f_rel_std : float
        Relative standard deviation of fx, fy.
    max_c_std_px : float
        Standard deviation of cx, cy.
    max_dist_effect_px : float
        Standard deviation of a distortion coefficient's displacement at the image corner.
    """

    min_views: int = 10
    min_coverage: float = 0.6
    max_rms_px: float = 0.5
    max_f_rel_std: float = 0.002
    max_c_std_px: float = 2.0
    max_dist_effect_px: float = 0.5


def coverage_grid(cal: Calibration, cells: tuple[int, int] = (8, 6)) -> np.ndarray:
    """Number of corners in each of ``cols x rows`` image cells: ``(rows, cols)`` int array."""
    w, h = cal.camera.size
    cols, rows = cells
    pts = np.vstack([v.image_px for v in cal.views])
    ci = np.clip((pts[:, 0] + 0.5) / w * cols, 0, cols - 1).astype(int)
    ri = np.clip((pts[:, 1] + 0.5) / h * rows, 0, rows - 1).astype(int)
    grid = np.zeros((rows, cols), dtype=int)
    np.add.at(grid, (ri, ci), 1)
    return grid


def _corner_radius(cal: Calibration) -> float:
    """Normalised (undistorted) radius of the farthest image corner."""
    cam = cal.camera
    w, h = cam.size
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)
    try:
        xy = cam.undistort(corners)
        r = float(np.max(np.hypot(xy[:, 0], xy[:, 1])))
    except Exception:  # noqa: BLE001 - a wild model: fall back to the pinhole radius
        r = float("nan")
    if not np.isfinite(r) or r <= 0:
        r = float(
            np.max(np.hypot((corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy))
        )
    return r


def distortion_effect_std_px(cal: Calibration) -> dict[str, float]:
    """Std (px) of each distortion coefficient's displacement at the farthest image corner.

    Uses each coefficient's own standard deviation (correlations between coefficients are not
    available from OpenCV, so this is a per-coefficient sensitivity, not the combined error).
    """
    f = 0.5 * (cal.camera.fx + cal.camera.fy)
    r = _corner_radius(cal)
    out: dict[str, float] = {}
    for k, s in cal.std.items():
        if k in ("fx", "fy", "cx", "cy"):
            continue
        if cal.model == "fisheye":
            th = np.arctan(r)
            power = {"k1": 3, "k2": 5, "k3": 7, "k4": 9}[k]
            out[k] = f * th**power * s
        elif k in ("p1", "p2"):
            out[k] = f * 3 * r * r * s
        else:
            power = {"k1": 3, "k2": 5, "k3": 7, "k4": 3, "k5": 5, "k6": 7}[k]
            out[k] = f * r**power * s
    return out


def warnings(cal: Calibration, thresholds: Thresholds | None = None) -> list[str]:
    """Warnings about the calibration's trustworthiness (empty when all looks fine)."""
    t = thresholds or Thresholds()
    out: list[str] = []
    n = len(cal.views)
    if n < t.min_views:
        out.append(
            f"too few views: {n} used (use at least {t.min_views}, tilted and covering the image)"
        )
    if cal.rejected_views:
        total = n + len(cal.rejected_views)
        if len(cal.rejected_views) > 0.2 * total:
            out.append(
                f"{len(cal.rejected_views)} of {total} views rejected as outliers: check "
                "the board is flat and the images sharp"
            )
    grid = coverage_grid(cal)
    frac = float(np.mean(grid > 0))
    if frac < t.min_coverage:
        out.append(
            f"poor coverage: corners in only {frac:.0%} of the image cells "
            f"(want >= {t.min_coverage:.0%}); show the board near the edges and corners"
        )
    empty = [
        name
        for name, c in (
            ("top-left", grid[0, 0]),
            ("top-right", grid[0, -1]),
            ("bottom-left", grid[-1, 0]),
            ("bottom-right", grid[-1, -1]),
        )
        if c == 0
    ]
    if empty:
        out.append(
            f"no corners in the {', '.join(empty)} image corner(s): distortion is "
            "extrapolated there"
        )
    if cal.rms_px > t.max_rms_px:
        out.append(
            f"high RMS reprojection error {cal.rms_px:.3f} px (> {t.max_rms_px:g}): "
            "blur, a bent board, a wrong board definition or a too simple --model"
        )
    s, p = cal.std, cal.params
    for k in ("fx", "fy"):
        if s[k] > t.max_f_rel_std * p[k]:
            out.append(
                f"{k} poorly determined: std {s[k]:.2f} px ({s[k] / p[k]:.2%}); tilt "
                "the board more (30-45 degrees)"
            )
    for k in ("cx", "cy"):
        if s[k] > t.max_c_std_px:
            out.append(f"{k} poorly determined: std {s[k]:.2f} px")
    bad = {k: r for k, r in cal.std_ratio().items() if not 1 / MAX_STD_RATIO <= r <= MAX_STD_RATIO}
    if bad:
        out.append(
            "linearised and re-solved leave-one-view-out std disagree by more than "
            f"{MAX_STD_RATIO:g}x for {', '.join(f'{k} ({r:.2f}x)' for k, r in bad.items())}: "
            "poorly determined (nonlinear); the larger is used, add views or use a simpler "
            "--model"
        )
    elif cal.std_jackknife is None:
        out.append(
            "too few views to leave one out: the standard deviations are the linearised "
            "estimate alone"
        )
    for k, e in distortion_effect_std_px(cal).items():
        if e > t.max_dist_effect_px:
            out.append(
                f"{k} poorly determined: std {s[k]:.3g} moves the image corner by "
                f"{e:.2f} px (1 sigma, ignoring correlations); add views near the "
                "edges or use a simpler --model"
            )
    return out


def _grid_text(grid: np.ndarray) -> list[str]:
    lines = []
    for row in grid:
        cells = []
        for c in row:
            cells.append("  ." if c == 0 else f"{min(c, 999):3d}")
        lines.append("    |" + " ".join(cells) + " |")
    return lines


def _uncertainty_lines(cal: Calibration) -> list[str]:
    lines = [
        "parameter        value        std      3-sigma interval"
        "              formal  LOO-lin   LOO",
    ]
    jack = cal.std_jackknife or {}
    for k, v in cal.params.items():
        s = cal.std.get(k, float("nan"))
        fmt = "{:12.4f}" if k in ("fx", "fy", "cx", "cy") else "{:12.6f}"
        interval = "[" + fmt.format(v - 3 * s).strip() + ", " + fmt.format(v + 3 * s).strip() + "]"
        lines.append(
            f"  {k:<6}"
            + fmt.format(v)
            + f"  {s:10.3g}   {interval:<28}"
            + f"{cal.std_formal.get(k, float('nan')):8.3g} "
            + f"{cal.std_linearised.get(k, float('nan')):8.3g} "
            + f"{jack.get(k, float('nan')):8.3g}"
        )
    ratio = cal.std_ratio()
    under = [s / cal.std_formal[k] for k, s in cal.std.items() if cal.std_formal.get(k, 0) > 0]
    lines.append(
        "std = the larger of LOO-lin (linearised leave-one-view-out) and LOO (re-solved"
        + (f", {len(cal.views)} solves)" if jack else ": not available)")
    )
    if ratio:
        lines.append(
            f"  LOO-lin / LOO: {min(ratio.values()):.2f} to {max(ratio.values()):.2f} "
            f"(agree within {MAX_STD_RATIO:g}x: "
            + (
                "yes"
                if all(1 / MAX_STD_RATIO <= r <= MAX_STD_RATIO for r in ratio.values())
                else "NO"
            )
            + ")"
        )
    if under:
        lines.append(
            f"  the formal (Gauss-Newton) std is {min(under):.2f} to {max(under):.2f}x smaller "
            "(it assumes independent corner errors; >1: errors correlated within views)"
        )
    return lines


def refinement_line(detections: list[Detection]) -> str:
    """One line: corners found, re-done and dropped by the refinement over ``detections``."""
    found = sum(d.n + d.dropped_ids.size for d in detections)
    redone = sum(d.n_redone for d in detections)
    dropped = sum(d.dropped_ids.size for d in detections)
    return (
        f"corner refinement: {found} corners found in {len(detections)} views, "
        f"{redone} re-done (moved too far, or off their neighbours' grid), {dropped} dropped"
    )


def format_report(
    cal: Calibration,
    thresholds: Thresholds | None = None,
    skipped: list[tuple[str, str]] | None = None,
    detections: list[Detection] | None = None,
) -> str:
    """Human-readable report (several lines).

    Parameters
    ----------
    cal : Calibration
    thresholds : Thresholds, optional
    skipped : list of (name, reason), optional
        Views not used, with the reason.
    detections : list of Detection, optional
        The detections, for the corner-refinement counts.
    """
    cam = cal.camera
    lines = [
        f"camera {cam.width}x{cam.height}, model {cal.model}: {len(cal.views)} views, "
        f"{cal.n_points} points",
        f"RMS reprojection error {cal.rms_px:.4f} px (robust sigma {cal.sigma_px:.4f} px per "
        "coordinate)",
    ]
    if detections:
        lines.append(refinement_line(detections))
    lines += [""] + _uncertainty_lines(cal)
    lines += ["", "per-view RMS (px):"]
    for v in cal.views:
        flag = f"  ({len(v.rejected_ids)} outlier points rejected)" if v.rejected_ids else ""
        lines.append(f"  {v.name:<40} {v.ids.size:4d} pts  {v.rms_px:.4f}{flag}")
    if cal.rejected_views:
        lines += ["", "rejected views (outliers):"]
        lines += [f"  {name}: {why}" for name, why in cal.rejected_views]
    if skipped:
        lines += ["", f"skipped views ({len(skipped)}):"]
        lines += [f"  {name}: {why}" for name, why in skipped]
    lines.append(
        f"outlier rejection: {cal.n_rejected_points} points and "
        f"{len(cal.rejected_views)} views rejected in {cal.iterations} solves"
    )
    grid = coverage_grid(cal)
    lines += ["", f"coverage (corners per image cell, {np.mean(grid > 0):.0%} of cells used):"]
    lines += _grid_text(grid)
    w = warnings(cal, thresholds)
    lines += [""] + ([f"WARNING: {x}" for x in w] if w else ["no warnings"])
    return "\n".join(lines)
