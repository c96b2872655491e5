"""Camera motion compensation: the camera's pose relative to the reference plane, per frame.

In a shake-table lab the camera's tripod or bracket shakes with the test, and every tiny
camera rotation would read as specimen motion. The fixed references of the targets file
(``role: reference``: tags, templates or dots on fixed structure) measure the camera's motion
frame by frame; the geometry stage maps every target through the moved camera's plane pose,
and the motion's error joins every target's covariance.

- :mod:`~stvision.camera_motion.points`: the references' fixed points (rest positions, 3-D
  positions, Jacobians);
- :mod:`~stvision.camera_motion.fit`: per-frame robust least squares, the models
  (``shift``, ``rotation``, ``similarity``, ``full``) and which ones the references
  determine, and references inconsistent with the others;
- :mod:`~stvision.camera_motion.spectral`: is the camera moving (significance), and zero-lag
  smoothing of the motion;
- :mod:`~stvision.camera_motion.estimate`: the offline estimate (:class:`CameraMotion`);
- :mod:`~stvision.camera_motion.online`: the live, per-frame estimate.

A still camera is detected (its motion is not significant against the references' own
noise) and then not compensated at all, so the compensation never adds the references'
noise to a steady measurement.
"""

from stvision.camera_motion.estimate import CameraMotion, estimate_camera_motion, plane_homographies
from stvision.camera_motion.fit import MODELS, MotionModel, inconsistent_references
from stvision.camera_motion.points import PARAMS, FixedPoints, ImageModel, fixed_points

__all__ = [
    "CameraMotion",
    "estimate_camera_motion",
    "plane_homographies",
    "MODELS",
    "MotionModel",
    "inconsistent_references",
    "PARAMS",
    "FixedPoints",
    "ImageModel",
    "fixed_points",
]
