"""Where in the exposure a frame's time stamp falls, and the shift to mid-exposure.

A measurement made in a frame is an average over its exposure, so it belongs to the
*mid-exposure* time. What sources stamp is another point:

- a video container's presentation time stamp is the time a frame was handed to the
  encoder: for a camera recording, usually the start of its exposure (V4L2 drivers stamp
  the start of exposure or the end of the frame and say which; vendor SDKs differ). The
  renderer of :mod:`stvision.synth` writes frame ``i``, whose exposure is ``[i/fps,
  i/fps + exposure/fps]``, at ``i/fps``: the start of the exposure;
- ``--fps`` overrides and image sequences (``index / fps``) count frames the same way.

Without more knowledge the stamp is taken as the mid-exposure time (a constant offset does
not change displacement, velocity or acceleration histories, only their alignment with
other instruments). A camera file (or the command line) can say more: ``exposure_s`` (the
exposure time) and ``timestamp_at`` (``exposure_start``, the default; ``mid_exposure``;
``exposure_end``); :func:`exposure_shift` turns them into the shift added to every stamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from stvision.errors import InputError

__all__ = ["TIMESTAMP_AT", "ExposureShift", "exposure_shift"]

#: Where a stamp may fall, and the shift to mid-exposure in units of the exposure time.
TIMESTAMP_AT = {"exposure_start": 0.5, "mid_exposure": 0.0, "exposure_end": -0.5}


@dataclass(frozen=True)
class ExposureShift:
    """The shift to mid-exposure and what it rests on.

    Attributes
    ----------
    shift_s : float
        Added to every stamp (s); 0 when the exposure is unknown.
    exposure_s : float or None
        The exposure time, when known.
    timestamp_at : str
        Where the source's stamps fall (a key of :data:`TIMESTAMP_AT`).
    origin : str
        Where the exposure came from (``--exposure-ms``, the camera file), or "" if unknown.
    """

    shift_s: float = 0.0
    exposure_s: float | None = None
    timestamp_at: str = "exposure_start"
    origin: str = ""

    def note(self) -> str:
        """One line for a summary: what ``time_s`` is."""
        if self.exposure_s is None:
            return (
                "time_s: the source's time stamps, taken as mid-exposure (the exposure is not "
                "known: give --exposure-ms or the camera file's exposure_s to shift them)"
            )
        if self.shift_s == 0.0:
            return f"time_s: mid-exposure (stamps at mid-exposure, {self.origin})"
        return (
            f"time_s: mid-exposure = stamps {self.shift_s * 1e3:+.3f} ms "
            f"({self.timestamp_at.replace('_', ' ')} stamps, exposure "
            f"{self.exposure_s * 1e3:.3f} ms from {self.origin})"
        )


def _field(meta: dict[str, Any], key: str) -> Any:
    v = meta.get(key)
    return None if v is None or (isinstance(v, str) and not v.strip()) else v


def exposure_shift(
    camera: Any = None, exposure_ms: float | None = None, camera_path: str = "the camera file"
) -> ExposureShift:
    """The shift to mid-exposure from ``--exposure-ms`` (wins) or the camera file's
    ``exposure_s`` and ``timestamp_at`` (:class:`~stvision.camera.CameraModel` ``meta``).

    Raises
    ------
    InputError
        A negative or non-finite exposure, or an unknown ``timestamp_at``.
    """
    meta = dict(getattr(camera, "meta", {}) or {})
    at = _field(meta, "timestamp_at") or "exposure_start"
    if at not in TIMESTAMP_AT:
        raise InputError(
            f"{camera_path}: timestamp_at {at!r} is not one of {', '.join(TIMESTAMP_AT)}"
        )
    if exposure_ms is not None:
        exp, origin = float(exposure_ms) * 1e-3, "--exposure-ms"
        what = "--exposure-ms"
    else:
        raw = _field(meta, "exposure_s")
        if raw is None:
            return ExposureShift(timestamp_at=at)
        try:
            exp = float(raw)
        except (TypeError, ValueError):
            raise InputError(f"{camera_path}: exposure_s must be a number, got {raw!r}") from None
        origin = what = f"{camera_path} exposure_s"
    if not (math.isfinite(exp) and exp >= 0):
        raise InputError(f"{what} must be a time >= 0, got {exp}")
    return ExposureShift(TIMESTAMP_AT[at] * exp, exp, at, origin)
