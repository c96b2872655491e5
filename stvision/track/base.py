"""The tracker interface shared by every tracking method.

A tracker turns :class:`~stvision.records.Frame` s into one
:class:`~stvision.records.Observation` per target of the targets file (the reference
included), in pixels (OpenCV convention: pixel centres at integers; distorted image
coordinates, as seen in the image). Trackers keep their own state between frames (region
of interest prediction, templates); they never raise for a lost target: they return an
observation with ``valid=False`` and NaN coordinates, and re-acquire it when it reappears.

For tag targets ``Observation.corners_px`` holds the four refined outer-border corners in
image order top-left, top-right, bottom-right, bottom-left as seen in the image (not the
tag's internal orientation), and ``u_px, v_px`` the image of the tag centre. Geometry uses
the corners when present (undistort, intersect with the plane, average: the exact plane
centre of the square), else ``(u_px, v_px)``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from stvision.records import Frame, Observation

__all__ = ["Tracker"]


@runtime_checkable
class Tracker(Protocol):
    """Protocol of a tracker (see module docstring)."""

    def track(self, frame: Frame) -> list[Observation]:
        """Observe every target in ``frame``; one observation per target, in targets-file order."""
        ...

    def reset(self) -> None:
        """Forget all state (next frame is treated as the first)."""
        ...
