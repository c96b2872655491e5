"""One tracker for a whole targets file: tags, templates and dots, in targets-file order."""

from __future__ import annotations

from typing import Any

from stvision.camera import CameraModel
from stvision.imaging import to_grey
from stvision.records import Frame, Observation
from stvision.targets import TargetsConfig

__all__ = ["CompositeTracker"]


class CompositeTracker:
    """Dispatch each target to its kind's tracker and return observations in file order.

    Parameters
    ----------
    targets : TargetsConfig
    camera : CameraModel, optional
    tag_options, patch_options : dict
        Keyword options for :class:`~stvision.track.apriltag_tracker.AprilTagTracker` and
        :class:`~stvision.track.template.PatchTracker`.
    """

    def __init__(
        self,
        targets: TargetsConfig,
        camera: CameraModel | None = None,
        *,
        tag_options: dict[str, Any] | None = None,
        patch_options: dict[str, Any] | None = None,
    ) -> None:
        self.targets = targets
        tags = [t for t in targets.targets if t.kind == "tag"]
        patches = [t for t in targets.targets if t.kind in ("template", "dot")]
        self.tag_tracker = None
        self.patch_tracker = None
        if tags:
            from stvision.track.apriltag_tracker import AprilTagTracker

            self.tag_tracker = AprilTagTracker(tags, targets.family, camera, **(tag_options or {}))
        if patches:
            from stvision.track.template import PatchTracker

            self.patch_tracker = PatchTracker(
                patches, camera, source=targets.source, **(patch_options or {})
            )
        self._order = targets.names

    def track(self, frame: Frame) -> list[Observation]:
        """One observation per target (reference included), in targets-file order."""
        gray = to_grey(frame.image)
        obs: dict[str, Observation] = {}
        if self.tag_tracker is not None:
            for o in self.tag_tracker.track_gray(gray, frame):
                obs[o.target] = o
        if self.patch_tracker is not None:
            for o in self.patch_tracker.track_gray(gray, frame):
                obs[o.target] = o
        return [obs[n] for n in self._order]

    @property
    def defer_checks(self) -> bool:
        """Tag identity checks deferred to :meth:`run_deferred` (live use)."""
        return bool(self.tag_tracker is not None and self.tag_tracker.defer_checks)

    @defer_checks.setter
    def defer_checks(self, value: bool) -> None:
        if self.tag_tracker is not None:
            self.tag_tracker.defer_checks = bool(value)

    def run_deferred(self) -> int:
        """Run the work deferred from the last frame (tag identity checks)."""
        return self.tag_tracker.run_deferred() if self.tag_tracker is not None else 0

    def notes(self) -> list[str]:
        """What the trackers flagged on the way (re-initialised tags, edge sliding, targets
        at the border, one-axis targets), one line each, for the extraction's summary."""
        out: list[str] = []
        for t in (self.tag_tracker, self.patch_tracker):
            if t is not None:
                out += t.notes()
        return out

    def reset(self) -> None:
        """Forget all state (the next frame is treated as the first)."""
        if self.tag_tracker is not None:
            self.tag_tracker.reset()
        if self.patch_tracker is not None:
            self.patch_tracker.reset()
