"""Trackers: pixels of every target in every frame.

Public API::

    from stvision.track import make_tracker
    tracker = make_tracker(targets, camera=camera)   # -> Tracker
    observations = tracker.track(frame)             # one per target, targets-file order
    tracker.reset()

Tag targets: :mod:`stvision.track.apriltag_tracker` (full-frame acquisition, template
alignment) with sub-pixel corners from a fit of the tag's pattern
(:mod:`stvision.track.model_fit`) or edge fits (:mod:`stvision.track.refine`). Template and
dot targets: :mod:`stvision.track.template` (ZNCC + ECC, dark-dot fits, group consensus
search).
"""

from __future__ import annotations

from typing import Any

from stvision.camera import CameraModel
from stvision.errors import ConfigError
from stvision.targets import TargetsConfig
from stvision.track.base import Tracker

__all__ = ["Tracker", "make_tracker", "tracker_notes"]


def tracker_notes(tracker: Any) -> list[str]:
    """The lines a tracker flagged for the summary (its ``notes()``; none if it has no such
    method)."""
    notes = getattr(tracker, "notes", None)
    return list(notes()) if callable(notes) else []


_TAG_OPTIONS = {
    "refine",
    "decimate",
    "blur",
    "roi_margin",
    "min_roi_margin_px",
    "reacquire_every",
    "lost_margin",
    "threads",
    "mode",
    "warp",
    "ecc_blur",
    "ecc_min_corr",
    "check_every",
    "defer_checks",
    "workers",
    "reference_warp",
}
_PATCH_OPTIONS = {
    "search_px",
    "min_corr",
    "groups",
    "group_search_px",
    "subpixel",
}


def make_tracker(
    targets: TargetsConfig, *, camera: CameraModel | None = None, **options: Any
) -> Tracker:
    """Build the tracker for a targets file.

    Parameters
    ----------
    targets : TargetsConfig
        Parsed targets file; observations come back in its order (reference included).
    camera : CameraModel, optional
        Camera model (tag refinement fits straight edges in undistorted pixels with it).
    **options
        Tag options: ``refine`` (bool, default True), ``decimate`` (full-frame detector,
        2.0), ``blur`` (0.8), ``roi_margin`` (0.6 of the tag edge), ``min_roi_margin_px``
        (12), ``reacquire_every`` (4: full-frame detection while lost), ``lost_margin``
        (1.5 tag edges: the window searched in between), ``threads`` (1), ``mode``
        (``"ecc"``: align the tag's reference image in steady state, re-initialised at a new
        appearance when a lost tag comes back looking different; ``"detect"``: ROI
        detection + edge fits every frame; ``"full"``: full-frame detection every frame, no
        tracking), ``warp`` (``"translation"``, ``"affine"`` or ``"homography"``),
        ``ecc_blur`` (ECC pre-filter size; default by tag size, 3/5/9), ``ecc_min_corr``
        (0.9), ``check_every`` (identity check by ROI detection every N frames per tag, 30;
        0: never), ``defer_checks`` (run those checks after the frame is published, live;
        False), ``workers`` (threads aligning tags in parallel, 1), ``reference_warp`` (the ECC
        warp of reference tags, ``"affine"``; None: ``warp``). Template/dot options:
        ``search_px`` (search half-width, default 2x the patch), ``min_corr`` (0.6),
        ``groups`` (``"prefix"``: targets whose names share the part before the last
        ``_`` form a rigid group searched together; None to disable; or a list of lists of
        names), ``group_search_px`` (wide search half-width for groups, 200),
        ``subpixel`` (``"ecc"`` or ``"parabola"``).

    Returns
    -------
    Tracker

    Raises
    ------
    ConfigError
        For an unknown option.
    """
    from stvision.track.composite import CompositeTracker

    unknown = set(options) - _TAG_OPTIONS - _PATCH_OPTIONS
    if unknown:
        raise ConfigError(f"unknown tracker option(s): {', '.join(sorted(unknown))}")
    tag_opts = {k: v for k, v in options.items() if k in _TAG_OPTIONS}
    patch_opts = {k: v for k, v in options.items() if k in _PATCH_OPTIONS}
    return CompositeTracker(targets, camera, tag_options=tag_opts, patch_options=patch_opts)
