"""stvision: measure every floor of a shake-table specimen with one camera.

The measurement pipeline (``source -> tracker -> geometry -> estimator -> sinks``) lives
in this package; camera calibration in :mod:`calib`; controllers, the plant simulator and
ground motions in :mod:`controller`.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
