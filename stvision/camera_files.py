"""The fields of a camera file, read into :class:`~stvision.camera.CameraModel`'s keyword
arguments: OpenCV FileStorage (YAML, JSON or XML, through :mod:`stvision.filestorage`) or ROS
``camera_info`` YAML. Every problem is an :class:`~stvision.errors.InputError` naming the file
and the field; the values' ranges are checked by ``CameraModel`` itself.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stvision.camera import _MAX_SIZE_PX, _MODELS
from stvision.errors import InputError
from stvision.validate import integer, show

__all__ = ["read_fields"]


def read_fields(path: Path, text: str) -> dict[str, Any]:
    """``CameraModel`` keyword arguments from a camera file's text (format by its head)."""
    head = text[:64].lstrip()
    if head.startswith(("%YAML", "<?xml", "{")):
        return _read_filestorage(path, text)
    return _read_ros(path, text)


def _read_filestorage(path: Path, text: str) -> dict[str, Any]:
    """The fields of an OpenCV FileStorage camera file (keyword arguments of CameraModel),
    read by :func:`stvision.filestorage.read_filestorage` (never ``cv2.FileStorage``, whose
    parser aborts the process on some malformed files)."""
    from stvision.filestorage import read_filestorage

    data = read_filestorage(path, text)

    def number(key: str, where: Any = data, label: str | None = None) -> float:
        if key not in where:
            raise InputError(f"camera file {path} lacks '{label or key}'")
        v = where[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(
                f"camera file {path}: '{label or key}' must be a number, got {show(v)}"
            )
        return float(v)

    def matrix(key: str) -> np.ndarray:
        m = data[key]
        if not isinstance(m, np.ndarray) or m.ndim != 2:
            raise InputError(f"camera file {path}: '{key}' is not a matrix (!!opencv-matrix)")
        return m

    width = number("image_width")
    height = number("image_height")
    if "camera_matrix" not in data:
        raise InputError(f"camera file {path} lacks 'camera_matrix'")
    K = matrix("camera_matrix")
    if K.shape != (3, 3):
        raise InputError(f"camera file {path}: 'camera_matrix' must be a 3x3 matrix")
    out: dict[str, Any] = {
        "width": integer(f"camera file {path}: image_width", width, 1, _MAX_SIZE_PX),
        "height": integer(f"camera file {path}: image_height", height, 1, _MAX_SIZE_PX),
        "K": K,
    }
    if "distortion_coefficients" in data:
        out["dist"] = matrix("distortion_coefficients").ravel()
    if "distortion_model" in data:
        out["model"] = _model(path, data["distortion_model"])
    if "rms_px" in data:
        out["rms_px"] = number("rms_px")
    if "std_intrinsics" in data:
        std = data["std_intrinsics"]
        if not isinstance(std, dict):
            raise InputError(f"camera file {path}: 'std_intrinsics' must be a map")
        out["std_intrinsics"] = {k: number(k, std, f"std_intrinsics.{k}") for k in std}
    meta: dict[str, Any] = {}
    for key, v in data.items():
        if key in _KNOWN_KEYS:
            continue
        if isinstance(v, str):
            meta[key] = v
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            meta[key] = float(v)
    out["meta"] = meta
    return out


_KNOWN_KEYS = {
    "image_width",
    "image_height",
    "camera_matrix",
    "distortion_coefficients",
    "distortion_model",
    "rms_px",
    "std_intrinsics",
}


def _model(path: Path, name: Any) -> str:
    model = _MODELS.get(str(name).strip().lower()) if isinstance(name, str) else None
    if model is None:
        raise InputError(
            f"camera file {path}: unknown distortion_model {show(name)} ({', '.join(_MODELS)})"
        )
    return model


def _read_ros(path: Path, text: str) -> dict[str, Any]:
    """The fields of a ROS ``camera_info`` YAML file (keyword arguments of CameraModel)."""
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"cannot parse camera file {path}: not valid YAML{at}") from None
    if not isinstance(data, dict):
        raise InputError(f"camera file {path} is not a YAML mapping")

    def num(key: str) -> Any:
        if key not in data:
            raise InputError(f"camera file {path} lacks '{key}'")
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"camera file {path}: '{key}' must be a number, got {show(v)}")
        return v

    out: dict[str, Any] = {
        "width": integer(f"camera file {path}: image_width", num("image_width"), 1, _MAX_SIZE_PX),
        "height": integer(
            f"camera file {path}: image_height", num("image_height"), 1, _MAX_SIZE_PX
        ),
        "K": _ros_matrix(path, data, "camera_matrix", (3, 3)),
    }
    if "distortion_coefficients" in data:
        out["dist"] = _ros_matrix(path, data, "distortion_coefficients", None).ravel()
    if "distortion_model" in data:
        out["model"] = _model(path, data["distortion_model"])
    if data.get("rms_px") is not None:
        out["rms_px"] = num("rms_px")
    std = data.get("std_intrinsics")
    if std is not None:
        if not isinstance(std, dict):
            raise InputError(f"camera file {path}: 'std_intrinsics' must be a mapping")
        out["std_intrinsics"] = {}
        for k, v in std.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(
                    f"camera file {path}: 'std_intrinsics.{k}' must be a number, got {show(v)}"
                )
            out["std_intrinsics"][str(k)] = float(v)
    if "camera_name" in data:
        out["meta"] = {"camera_name": str(data["camera_name"])}
    return out


def _ros_matrix(path: Path, data: dict, key: str, shape: tuple[int, int] | None) -> np.ndarray:
    if key not in data:
        raise InputError(f"camera file {path} lacks '{key}'")
    node = data[key]
    values = node.get("data") if isinstance(node, dict) else node
    if not isinstance(values, list) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in values
    ):
        raise InputError(f"camera file {path}: '{key}' data must be a list of numbers")
    arr = np.asarray(values, dtype=np.float64)
    if isinstance(node, dict) and ("rows" in node or "cols" in node):
        r, c = node.get("rows"), node.get("cols")
        if not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in (r, c)):
            raise InputError(f"camera file {path}: '{key}' rows and cols must be integers")
        if r * c != arr.size:
            raise InputError(
                f"camera file {path}: '{key}' has {arr.size} values, rows x cols = {r}x{c}"
            )
        if shape is not None and (r, c) != shape:
            raise InputError(f"camera file {path}: '{key}' must be {shape[0]}x{shape[1]}")
    if shape is not None:
        if arr.size != shape[0] * shape[1]:
            raise InputError(f"camera file {path}: '{key}' must have {shape} values")
        arr = arr.reshape(shape)
    return arr
