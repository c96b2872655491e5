"""Messages for Foxglove: JSON schemas and message builders shared by the MCAP recording and
the live view (``stvision live --foxglove``), so both carry the same channels.

Channels (besides the per-target ``/stvision/<name>`` states of :mod:`stvision.sinks.mcap`;
under their own prefix, so scripts that read every ``/stvision/`` channel as a target's
states are not surprised):

- ``/stvision-view/positions`` (:data:`POSITIONS_SCHEMA`, ``stvision.Positions``): one
  message per frame with every target's state, keyed by target name, and a ``timestamp``
  (``{sec, nsec}``, Unix epoch): plot-ready (``/stvision-view/positions.targets.floor1.x_mm``
  in a Plot panel). Foxglove has no well-known schema for a named scalar series, so this one
  is ours.
- ``/stvision-view/image`` (``foxglove.CompressedImage``) and ``/stvision-view/annotations``
  (``foxglove.ImageAnnotations``): a low-rate JPEG of the frames and, on the same time stamp,
  each target as tracked: its corners as a closed outline (tags), its centre as a circle,
  its name; green when valid, red when the tracker lost it. Open the Image panel on
  ``/stvision-view/image`` with ``/stvision-view/annotations`` ticked to *see* whether tracking was
  right.
- ``/stvision-view/log`` (``foxglove.Log``): warnings of the run (falling behind, a failed
  recording).

The ``foxglove.*`` schemas are Foxglove's JSON schemas (encoding ``jsonschema``, message
encoding ``json``; bytes as base64), written out here so that no Foxglove package is needed
to record. Pixel coordinates: Foxglove puts the origin at the top-left *corner* of the
top-left pixel; stvision (OpenCV) at its centre, so annotations add 0.5 px.

References
----------
Foxglove message schemas, https://docs.foxglove.dev/docs/visualization/message-schemas
"""

from __future__ import annotations

import base64
import math
from collections.abc import Mapping, Sequence
from typing import Any

from stvision.records import Feedback, Observation

__all__ = [
    "TOPIC_POSITIONS",
    "TOPIC_IMAGE",
    "TOPIC_ANNOTATIONS",
    "TOPIC_LOG",
    "POSITIONS_SCHEMA",
    "COMPRESSED_IMAGE_SCHEMA",
    "IMAGE_ANNOTATIONS_SCHEMA",
    "LOG_SCHEMA",
    "SCHEMAS",
    "timestamp",
    "positions_message",
    "image_message",
    "image_message_json",
    "annotations_message",
    "log_message",
    "LOG_LEVELS",
]

TOPIC_POSITIONS = "/stvision-view/positions"
TOPIC_IMAGE = "/stvision-view/image"
TOPIC_ANNOTATIONS = "/stvision-view/annotations"
TOPIC_LOG = "/stvision-view/log"
#: ``frame_id`` of the images (the camera).
FRAME_ID = "camera"

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_POINT2 = {
    "type": "object",
    "title": "foxglove.Point2",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
}
_COLOR = {
    "type": "object",
    "title": "foxglove.Color",
    "properties": {k: {"type": "number"} for k in ("r", "g", "b", "a")},
}
_NUM = {"type": ["number", "null"]}

#: ``stvision.Positions``: every target's state in one message per frame.
POSITIONS_SCHEMA: dict[str, Any] = {
    "title": "stvision.Positions",
    "description": "Every target's state in one frame (stvision): mm in the reference plane, "
    "x toward image-right, y toward image-up; null = not available. Keys are target names.",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "capture time, Unix epoch (or stream time)"},
        "frame": {"type": "integer"},
        "t_s": {"type": "number", "description": "time the states refer to, s"},
        "targets": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "properties": {
                    **{
                        k: _NUM
                        for k in ("x_mm", "y_mm", "vx_mm_s", "vy_mm_s", "ax_mm_s2", "ay_mm_s2")
                    },
                    "valid": {"type": "boolean"},
                },
            },
        },
    },
}

#: Foxglove's ``foxglove.CompressedImage`` (JSON encoding).
COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of image"},
        "frame_id": {"type": "string", "description": "Frame of reference for the image."},
        "data": {
            "type": "string",
            "contentEncoding": "base64",
            "description": "Compressed image data",
        },
        "format": {"type": "string", "description": "Image format (jpeg, png, webp, avif)"},
    },
}

_CIRCLE = {
    "type": "object",
    "title": "foxglove.CircleAnnotation",
    "properties": {
        "timestamp": _TIME,
        "position": _POINT2,
        "diameter": {"type": "number"},
        "thickness": {"type": "number"},
        "fill_color": _COLOR,
        "outline_color": _COLOR,
    },
}
_POINTS = {
    "type": "object",
    "title": "foxglove.PointsAnnotation",
    "properties": {
        "timestamp": _TIME,
        "type": {
            "title": "foxglove.PointsAnnotationType",
            "description": "0 UNKNOWN, 1 POINTS, 2 LINE_LOOP, 3 LINE_STRIP, 4 LINE_LIST",
            "oneOf": [
                {"const": k, "title": t}
                for k, t in enumerate(("UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP", "LINE_LIST"))
            ],
        },
        "points": {"type": "array", "items": _POINT2},
        "outline_color": _COLOR,
        "outline_colors": {"type": "array", "items": _COLOR},
        "fill_color": _COLOR,
        "thickness": {"type": "number"},
    },
}
_TEXT = {
    "type": "object",
    "title": "foxglove.TextAnnotation",
    "properties": {
        "timestamp": _TIME,
        "position": _POINT2,
        "text": {"type": "string"},
        "font_size": {"type": "number"},
        "text_color": _COLOR,
        "background_color": _COLOR,
    },
}

#: Foxglove's ``foxglove.ImageAnnotations`` (JSON encoding).
IMAGE_ANNOTATIONS_SCHEMA: dict[str, Any] = {
    "title": "foxglove.ImageAnnotations",
    "description": "Array of annotations for a 2D image",
    "type": "object",
    "properties": {
        "circles": {"type": "array", "items": _CIRCLE},
        "points": {"type": "array", "items": _POINTS},
        "texts": {"type": "array", "items": _TEXT},
    },
}

#: ``foxglove.Log`` levels.
LOG_LEVELS = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "CRITICAL": 5}

#: Foxglove's ``foxglove.Log`` (JSON encoding).
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {
            "title": "foxglove.LogLevel",
            "description": "0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL",
            "oneOf": [
                {"const": k, "title": t}
                for k, t in enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))
            ],
        },
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
}

#: topic -> schema of the channels above.
SCHEMAS = {
    TOPIC_POSITIONS: POSITIONS_SCHEMA,
    TOPIC_IMAGE: COMPRESSED_IMAGE_SCHEMA,
    TOPIC_ANNOTATIONS: IMAGE_ANNOTATIONS_SCHEMA,
    TOPIC_LOG: LOG_SCHEMA,
}

_GREEN = {"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}
_RED = {"r": 1.0, "g": 0.15, "b": 0.1, "a": 1.0}
_WHITE = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
_SHADE = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.6}
_CLEAR = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}


def timestamp(ns: int) -> dict[str, int]:
    """``{sec, nsec}`` of a time in ns (clamped at 0)."""
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _f(x: Any) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def positions_message(feedback: Feedback, log_ns: int) -> dict[str, Any]:
    """One ``stvision.Positions`` message: every target's state of ``feedback``."""
    return {
        "timestamp": timestamp(log_ns),
        "frame": int(feedback.frame),
        "t_s": _f(feedback.t_s),
        "targets": {
            name: {
                "x_mm": _f(s.x_mm),
                "y_mm": _f(s.y_mm),
                "vx_mm_s": _f(s.vx_mm_s),
                "vy_mm_s": _f(s.vy_mm_s),
                "ax_mm_s2": _f(s.ax_mm_s2),
                "ay_mm_s2": _f(s.ay_mm_s2),
                "valid": bool(s.valid),
            }
            for name, s in feedback.states.items()
        },
    }


def image_message(data: bytes, log_ns: int, fmt: str = "jpeg") -> dict[str, Any]:
    """One ``foxglove.CompressedImage`` message."""
    return {
        "timestamp": timestamp(log_ns),
        "frame_id": FRAME_ID,
        "data": base64.b64encode(data).decode("ascii"),
        "format": fmt,
    }


def image_message_json(data: bytes, log_ns: int, fmt: str = "jpeg") -> bytes:
    """:func:`image_message` already encoded as JSON, without scanning the image's base64
    text again (it needs no escaping): the encoder thread holds the GIL for less time."""
    ts = timestamp(log_ns)
    return b"".join(
        (
            b'{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"%s","data":"'
            % (ts["sec"], ts["nsec"], FRAME_ID.encode()),
            base64.b64encode(data),
            b'","format":"%s"}' % fmt.encode(),
        )
    )


def _pt(u: float, v: float, scale: float) -> dict[str, float]:
    """An OpenCV pixel position (centres at integers) in Foxglove's convention (corners at
    integers) on an image scaled by ``scale``."""
    return {"x": (float(u) + 0.5) * scale, "y": (float(v) + 0.5) * scale}


def annotations_message(
    observations: Mapping[str, Observation],
    names: Sequence[str],
    log_ns: int,
    *,
    scale: float = 1.0,
) -> dict[str, Any]:
    """One ``foxglove.ImageAnnotations`` message: each target's tracked outline, centre and
    name (green: valid; red, with "lost": not found). ``scale``: image size / frame size."""
    ts = timestamp(log_ns)
    circles: list[dict[str, Any]] = []
    points: list[dict[str, Any]] = []
    texts: list[dict[str, Any]] = []
    for k, name in enumerate(names):
        o = observations.get(name)
        ok = o is not None and o.valid and math.isfinite(o.u_px) and math.isfinite(o.v_px)
        color = _GREEN if ok else _RED
        if ok:
            assert o is not None
            c = o.corners_px
            if c is not None:
                points.append(
                    {
                        "timestamp": ts,
                        "type": 2,  # LINE_LOOP
                        "points": [_pt(u, v, scale) for u, v in c],
                        "outline_color": color,
                        "outline_colors": [],
                        "fill_color": _CLEAR,
                        "thickness": 2.0,
                    }
                )
            centre = _pt(o.u_px, o.v_px, scale)
            circles.append(
                {
                    "timestamp": ts,
                    "position": centre,
                    "diameter": 6.0,
                    "thickness": 2.0,
                    "fill_color": _CLEAR,
                    "outline_color": color,
                }
            )
            label_at = {"x": centre["x"] + 8.0, "y": centre["y"] - 8.0}
            label = name
        else:  # lost: its name in a list at the top-left corner
            label_at = {"x": 8.0, "y": 20.0 + 18.0 * k}
            label = f"{name}: lost"
        texts.append(
            {
                "timestamp": ts,
                "position": label_at,
                "text": label,
                "font_size": 14.0,
                "text_color": color if not ok else _WHITE,
                "background_color": _SHADE,
            }
        )
    return {"circles": circles, "points": points, "texts": texts}


def log_message(level: str, text: str, log_ns: int, name: str = "stvision") -> dict[str, Any]:
    """One ``foxglove.Log`` message (``level``: a :mod:`logging` level name)."""
    return {
        "timestamp": timestamp(log_ns),
        "level": LOG_LEVELS.get(level, 0),
        "message": text,
        "name": name,
        "file": "",
        "line": 0,
    }
