"""Read OpenCV FileStorage text files (YAML, JSON, XML) without ``cv2.FileStorage``.

OpenCV's parser aborts the whole process (a C++ ``abort``, not an exception) on some
malformed files, so a damaged or hostile camera file could kill a run with no message.
This module reads the three text formats with Python's own parsers into plain values:
mappings become ``dict``, sequences ``list``, numbers ``int``/``float``, text ``str``, and a
matrix (``!!opencv-matrix`` in YAML, ``type_id: opencv-matrix`` in JSON and XML) a
:class:`numpy.ndarray` of shape ``(rows, cols)`` (``(rows, cols, channels)`` for ``dt``
with channels, e.g. ``3d``). Every problem is a :class:`~stvision.errors.InputError`
naming the file and the field.

References
----------
.. [1] OpenCV, "XML/YAML/JSON file storages",
   https://docs.opencv.org/4.x/d4/da4/group__core__xml.html
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from stvision.errors import InputError

__all__ = ["read_filestorage", "MAX_MATRIX_ELEMENTS"]

#: The largest matrix read (a camera file's are 9 and at most 14 elements).
MAX_MATRIX_ELEMENTS = 10_000

_DT = re.compile(r"^\s*(\d*)\s*([ucwsifd])\s*$")


def read_filestorage(path: str | Path, text: str) -> dict[str, Any]:
    """The top-level mapping of a FileStorage file (``text``: its contents).

    Raises
    ------
    InputError
        Not parseable, not a mapping, or a malformed matrix (naming the field).
    """
    path = Path(path)
    head = text.lstrip()
    if head.startswith("<?xml") or head.startswith("<opencv_storage"):
        data = _read_xml(path, text)
    elif head.startswith("{"):
        data = _read_json(path, text)
    else:
        data = _read_yaml(path, text)
    if not isinstance(data, dict):
        raise InputError(f"cannot parse camera file {path}: the top level is not a mapping")
    return data


def _matrix(path: Path, key: str, node: Any) -> np.ndarray:
    """A matrix from its ``rows``, ``cols``, ``dt`` and ``data`` fields."""
    if not isinstance(node, dict):
        raise InputError(f"camera file {path}: '{key}' is not a matrix")
    for f in ("rows", "cols", "data"):
        if f not in node:
            raise InputError(f"camera file {path}: matrix '{key}' lacks '{f}'")
    rows, cols = node["rows"], node["cols"]
    for name, v in (("rows", rows), ("cols", cols)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_MATRIX_ELEMENTS:
            raise InputError(f"camera file {path}: matrix '{key}' {name} must be a small integer")
    m = _DT.match(str(node.get("dt", "d")))
    if m is None:
        raise InputError(f"camera file {path}: matrix '{key}' dt {node.get('dt')!r} unknown")
    channels = int(m.group(1) or 1)
    data = node["data"]
    if not isinstance(data, list):
        data = [data]
    n = rows * cols * channels
    if n > MAX_MATRIX_ELEMENTS or len(data) != n:
        raise InputError(
            f"camera file {path}: malformed matrix '{key}' ({len(data)} values for "
            f"rows x cols x channels = {rows}x{cols}x{channels})"
        )
    try:
        arr = np.array([float(x) for x in data], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"camera file {path}: matrix '{key}' data must be numbers") from None
    shape = (rows, cols) if channels == 1 else (rows, cols, channels)
    return arr.reshape(shape)


# ---------------------------------------------------------------------------------- YAML


def _read_yaml(path: Path, text: str) -> Any:
    import yaml

    class Loader(yaml.SafeLoader):
        """SafeLoader with OpenCV's matrix tags."""

    def construct_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> Any:
        if not isinstance(node, yaml.MappingNode):
            raise InputError(f"camera file {path}: an !!opencv-matrix is not a mapping")
        return _Matrix(loader.construct_mapping(node, deep=True))

    for tag in ("opencv-matrix", "opencv-nd-matrix"):
        Loader.add_constructor(f"tag:yaml.org,2002:{tag}", construct_matrix)
    # OpenCV's header "%YAML:1.0" is not a valid YAML directive ("%YAML 1.0" would be)
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines = lines[1:]
    try:
        data = yaml.load("\n".join(lines), Loader=Loader)  # noqa: S506 - SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 2}" if mark is not None else ""
        raise InputError(f"cannot parse camera file {path}: not valid YAML{at}") from None
    except RecursionError:
        raise InputError(f"cannot parse camera file {path}: nested too deeply") from None
    return _resolve(path, data, "")


class _Matrix(dict):
    """A mapping tagged as a matrix (resolved by :func:`_resolve`)."""


def _resolve(path: Path, node: Any, key: str) -> Any:
    if isinstance(node, _Matrix):
        return _matrix(path, key, dict(node))
    if isinstance(node, dict):
        out = {}
        for k, v in node.items():
            if not isinstance(k, str):
                raise InputError(f"camera file {path}: key {k!r} is not text")
            out[k] = _resolve(path, v, k)
        return out
    if isinstance(node, list):
        return [_resolve(path, v, key) for v in node]
    return node


# ---------------------------------------------------------------------------------- JSON


def _read_json(path: Path, text: str) -> Any:
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"cannot parse camera file {path}: not valid JSON ({exc})") from None
    return _typed(path, data, "")


def _typed(path: Path, node: Any, key: str) -> Any:
    """JSON and XML: a mapping with ``type_id: opencv-matrix`` is a matrix."""
    if isinstance(node, dict):
        if node.get("type_id") in ("opencv-matrix", "opencv-nd-matrix"):
            return _matrix(path, key, node)
        return {str(k): _typed(path, v, str(k)) for k, v in node.items()}
    if isinstance(node, list):
        return [_typed(path, v, key) for v in node]
    return node


# ----------------------------------------------------------------------------------- XML


def _read_xml(path: Path, text: str) -> Any:
    import xml.etree.ElementTree as ET

    if "<!DOCTYPE" in text or "<!ENTITY" in text:  # no entity expansion, ever
        raise InputError(f"cannot parse camera file {path}: XML with a DOCTYPE is not read")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise InputError(f"cannot parse camera file {path}: not valid XML ({exc})") from None
    if root.tag != "opencv_storage":
        raise InputError(f"cannot parse camera file {path}: the root is not <opencv_storage>")
    return {child.tag: _xml_node(path, child) for child in root}


def _xml_scalar(text: str) -> Any:
    t = text.strip()
    for conv in (int, float):
        try:
            return conv(t)
        except ValueError:
            pass
    if len(t) >= 2 and t[0] == t[-1] == '"':
        return t[1:-1]
    return t


def _xml_node(path: Path, el: Any) -> Any:
    children = list(el)
    if el.get("type_id") in ("opencv-matrix", "opencv-nd-matrix"):
        fields = {c.tag: (c.text or "") for c in children}
        node: dict[str, Any] = {k: _xml_scalar(v) for k, v in fields.items() if k != "data"}
        node["data"] = [_xml_scalar(x) for x in fields.get("data", "").split()]
        return _matrix(path, el.tag, node)
    if children:
        if all(c.tag == "_" for c in children):
            return [_xml_node(path, c) for c in children]
        return {c.tag: _xml_node(path, c) for c in children}
    words = (el.text or "").split()
    if len(words) > 1 and not (el.text or "").strip().startswith('"'):
        return [_xml_scalar(w) for w in words]
    return _xml_scalar(el.text or "")
