"""The measurement pipeline: source -> tracker -> geometry -> estimator -> sinks.

One set of stages serves both modes:

Offline (:func:`run_offline`, :func:`run_offline_segments`, ``stvision extract``)
    1. Track every frame as it streams from the source into an
       :class:`ObservationStore` (small per-frame arrays, never images):
       :mod:`stvision.pipeline.offline`.
    2. Geometry: the reference plane's pose, every observation mapped to mm,
       displacement from rest; 3. estimation: the zero-lag RTS smoother per target;
       4. one :class:`~stvision.records.Feedback` per frame to every sink:
       :mod:`stvision.pipeline.finish`. The result is an :class:`ExtractResult`.

Live (:class:`LivePipeline`, :mod:`stvision.pipeline.live`)
    Per frame: track, map (after the pose warm-up), displacement, an online (causal)
    estimator (:class:`OnlineStage`) when one is given, publish to sinks.

Validity in the output: a state is valid where the tracker measured the target *and* the
estimator's estimate is valid. Where a target was not measured but the smoother bridges a
short gap, the smoothed value is kept and flagged ``valid = False``; farther from a
measurement the values are NaN.
"""

from stvision.pipeline.finish import SinkFactory, TrackedRun, build_mapper, estimate_arrays
from stvision.pipeline.live import LivePipeline, OnlineStage
from stvision.pipeline.offline import run_offline, run_offline_segments, track_frames
from stvision.pipeline.options import ExtractOptions
from stvision.pipeline.result import ExtractResult, lost_spans
from stvision.pipeline.store import ObservationStore

__all__ = [
    "ExtractOptions",
    "ExtractResult",
    "ObservationStore",
    "TrackedRun",
    "SinkFactory",
    "run_offline",
    "run_offline_segments",
    "track_frames",
    "build_mapper",
    "estimate_arrays",
    "LivePipeline",
    "OnlineStage",
    "lost_spans",
]
