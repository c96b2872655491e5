"""Options of an offline extraction: :class:`ExtractOptions`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["ExtractOptions"]


@dataclass
class ExtractOptions:
    """Options of an offline extraction.

    Attributes
    ----------
    rest : (t0_s, t1_s), optional
        Rest window: displacement relative to each target's mean position over it, and the
        reference pose averaged over it. None: relative to the first valid frame.
    pose_frames : int
        Without a rest window, frames (where the reference is seen) averaged for the pose.
    check_seen_s : float
        A target not seen at all within this many seconds from the start is an error.
    include_reference : bool
        Output the reference target too (its displacement is a stability check).
    estimate : bool
        Run the state estimator (velocity, acceleration, smoothing).
    positions : {"smoothed", "measured"}
        Report the estimator's zero-lag smoothed positions or the raw measured ones.
    estimator_kwargs : dict
        Passed to :func:`stvision.estimate.smooth` (e.g. ``model``, ``coast_s``).
    max_frames : int, optional
        Stop after this many frames.
    prefetch : int
        Frames decoded ahead in a background thread (0: decode in the calling thread).
    camera_motion : {"auto", "on", "off"}
        Camera motion compensation from the references (:mod:`stvision.camera_motion`):
        ``auto`` compensates when the camera's motion is significant, ``on`` always (with
        every parameter the references determine), ``off`` never (the motion is still
        measured and reported).
    """

    rest: tuple[float, float] | None = None
    pose_frames: int = 30
    check_seen_s: float = 2.0
    include_reference: bool = True
    estimate: bool = True
    positions: str = "smoothed"
    estimator_kwargs: dict[str, Any] = field(default_factory=dict)
    max_frames: int | None = None
    prefetch: int = 4
    camera_motion: str = "auto"
