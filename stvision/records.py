"""Typed records that flow between the pipeline's stages.

Data flows one way::

    source --Frame--> tracker --Observation--> geometry --PlanePoint--> estimator --State--> sinks
                                                                                       |
                                                                              Feedback (per frame)

Every record is a frozen dataclass. Units are in the field names: ``_px`` pixels in
OpenCV's convention (pixel centres at integer coordinates, x = column to the right,
y = row downward), ``_mm`` millimetres in the reference plane (x toward image-right,
y toward image-up; see ``docs/architecture.md``), ``_s`` seconds.

Times (``t_s``) are the mid-exposure time of the frame a record refers to, in seconds
on the source's clock (container timestamps for files, the capture clock for cameras).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Frame",
    "Observation",
    "PlanePoint",
    "State",
    "Feedback",
    "nan_state",
    "TRUTH_COLUMNS",
    "RESULT_COLUMNS",
    "RECEIVED_COLUMNS",
]


@dataclass(frozen=True, slots=True)
class Frame:
    """One image from a source.

    Attributes
    ----------
    index : int
        Frame index from 0 in the source.
    t_s : float
        Mid-exposure time in seconds.
    image : ndarray
        ``uint8`` image, ``(H, W)`` grey or ``(H, W, 3)`` BGR.
    t_capture_ns : int
        ``CLOCK_MONOTONIC`` time in ns at which the frame became available to the
        pipeline (0 when unknown, e.g. offline files). Used for latency accounting.
    """

    index: int
    t_s: float
    image: np.ndarray
    t_capture_ns: int = 0


@dataclass(frozen=True, slots=True)
class Observation:
    """A tracker's measurement of one target in one frame, in pixels.

    Attributes
    ----------
    frame, t_s : int, float
        Frame index and mid-exposure time.
    target : str
        Target name from the targets file.
    u_px, v_px : float
        Position of the target's centre (OpenCV convention, pixel centres at integers;
        distorted image coordinates as seen in the image). NaN when invalid.
    cov_px2 : ndarray
        ``(2, 2)`` covariance of ``(u_px, v_px)`` in px^2: the frame-to-frame (random)
        uncertainty that displacements and the estimator see. An error common to every
        frame of a track (e.g. of a tracked template's reference position) cancels in
        displacement and is not included.
    corners_px : ndarray or None
        ``(4, 2)`` tag corners in the image (OpenCV convention) in the order
        top-left, top-right, bottom-right, bottom-left *as seen in the image*;
        None for template and dot targets.
    quality : float
        Tracker-specific quality score (decode margin, correlation, fit residual);
        larger is better.
    valid : bool
        False when the target was not found (lost, occluded, out of view).
    """

    frame: int
    t_s: float
    target: str
    u_px: float
    v_px: float
    cov_px2: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))
    corners_px: np.ndarray | None = None
    quality: float = float("nan")
    valid: bool = True


@dataclass(frozen=True, slots=True)
class PlanePoint:
    """A target's position in the reference plane, in millimetres.

    ``x_mm, y_mm`` are displacements relative to the target's rest position
    (frame 0 or a rest window); ``cov_mm2`` is their ``(2, 2)`` covariance.
    """

    frame: int
    t_s: float
    target: str
    x_mm: float
    y_mm: float
    cov_mm2: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))
    valid: bool = True


@dataclass(frozen=True, slots=True)
class State:
    """Estimated kinematic state of one target (estimator output).

    Attributes
    ----------
    x_mm, y_mm : float
        Displacement in mm.
    vx_mm_s, vy_mm_s : float
        Velocity in mm/s (NaN when not estimated).
    ax_mm_s2, ay_mm_s2 : float
        Acceleration in mm/s^2 (NaN when not estimated).
    std : ndarray
        ``(6,)`` standard deviations of ``(x, y, vx, vy, ax, ay)`` in the same units.
    valid : bool
        False when the target was not measured and the estimate has coasted past
        its allowed coast time (or was never initialised).
    """

    frame: int
    t_s: float
    target: str
    x_mm: float
    y_mm: float
    vx_mm_s: float = float("nan")
    vy_mm_s: float = float("nan")
    ax_mm_s2: float = float("nan")
    ay_mm_s2: float = float("nan")
    std: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    valid: bool = True


def nan_state(frame: int, t_s: float, target: str) -> State:
    """An invalid state with all quantities NaN."""
    nan = float("nan")
    return State(frame, t_s, target, nan, nan, nan, nan, nan, nan, np.full(6, nan), False)


@dataclass(frozen=True, slots=True)
class Feedback:
    """Everything the measurement tool publishes for one frame (to sinks and controllers).

    Attributes
    ----------
    seq : int
        Publication sequence number from 0.
    frame : int
        Frame index the states refer to.
    t_s : float
        Time the states refer to (the frame's mid-exposure time, or a later time
        when the online estimator predicts ahead to compensate latency).
    states : dict[str, State]
        One state per target name.
    t_capture_ns, t_publish_ns : int
        ``CLOCK_MONOTONIC`` times (ns) of frame capture and of publication; 0 if unknown.
    """

    seq: int
    frame: int
    t_s: float
    states: dict[str, State]
    t_capture_ns: int = 0
    t_publish_ns: int = 0


# Column contracts of the long-format CSV files (the README's "Files" table); one row per
# frame and target. Users' scripts read these names: extend them, never rename them.
#: ``truth.csv`` of a synthetic scene.
TRUTH_COLUMNS: tuple[str, ...] = (
    "frame",
    "time_s",
    "target",
    "x_mm",
    "y_mm",
    "vx_mm_s",
    "vy_mm_s",
    "ax_mm_s2",
    "ay_mm_s2",
)
#: ``stvision extract -o`` result CSV.
RESULT_COLUMNS: tuple[str, ...] = (*TRUTH_COLUMNS, "valid")
#: ``stvision listen -o`` received CSV.
RECEIVED_COLUMNS: tuple[str, ...] = (*RESULT_COLUMNS, "seq", "latency_ms")
