"""Property-based tests of the file parsers: camera, targets, board and motion (AT2, CSV).

Random bytes, and random mutations of valid files (a character replaced, deleted or inserted,
a number replaced by an extreme or non-numeric value), must give either a clear error (a
:class:`~stvision.errors.UserError`, never another exception) or a valid result: every number
finite and inside the parser's documented bounds.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from calib.boards import MAX_MM, MAX_PER_SIDE, load_board
from controller.motions import DT_RANGE_S, MAX_ABS, load_record
from stvision.camera import CameraModel
from stvision.errors import UserError
from stvision.targets import load_targets

_DIR = Path(tempfile.mkdtemp(prefix="stvision-fuzz-"))
FUZZ = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)

CAMERA_FS = """%YAML:1.0
---
image_width: 640
image_height: 360
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 512., 0., 323.2, 0., 512., 177.1, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.1, 0.04, 0.0006, -0.0004, 0. ]
distortion_model: pinhole
rms_px: 0.31
"""

CAMERA_ROS = """image_width: 640
image_height: 480
camera_name: cam
camera_matrix: {rows: 3, cols: 3, data: [536, 0, 342, 0, 536, 235, 0, 0, 1]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [-0.266, -0.0386, 0.00178, -0.00028, 0.238]}
rms_px: 0.39
std_intrinsics: {fx: 0.5, fy: 0.5, cx: 0.4, cy: 0.4}
"""

TARGETS = """family: tag36h11
targets:
  - {name: ground, tag_id: 0, size_mm: 150.0, role: reference}
  - {name: table, tag_id: 1, size_mm: 150.0}
  - {name: f1_left, template: {center_px: [148, 190], size_px: 48}, kind: dot}
  - {name: beam, template: {center_px: [300, 20], size_px: 24}, axes: [y]}
"""

BOARDS = (
    "{kind: checkerboard, inner_corners: [9, 6], square_mm: 30}\n",
    "{kind: charuco, squares: [8, 6], square_mm: 40, marker_mm: 30, dictionary: DICT_5X5_100}\n",
    "{kind: aprilgrid, tags: [6, 6], tag_mm: 60, spacing: 0.3, family: tag36h11}\n",
)

AT2 = (
    "PEER NGA STRONG MOTION DATABASE RECORD\nTEST 1999, STATION, 0\n"
    "ACCELERATION TIME SERIES IN UNITS OF G\nNPTS=   20, DT=   .0100 SEC\n"
    + "\n".join(
        " ".join(f"{0.01 * math.sin(0.3 * (5 * i + j)):.6f}" for j in range(5)) for i in range(4)
    )
    + "\n"
)

CSV = "time_s,acc_g\n" + "".join(
    f"{0.005 * i:.3f},{0.02 * math.sin(i / 3):.5f}\n" for i in range(40)
)

#: replacement texts for a number or a character: extremes, non-numbers, YAML specials
_NASTY = (
    ".nan",
    ".inf",
    "-.inf",
    "nan",
    "1e308",
    "-1e308",
    "1e-300",
    "0",
    "-1",
    "7.5",
    "1e6",
    "abc",
    "",
    "[",
    "]",
    "{",
    "}",
    ":",
    ",",
    "'",
    '"',
    "!!binary",
    "*x",
    "&x",
    "\x00",
    "\n",
    "9" * 40,
    "-0",
    "0x10",
    "true",
    "null",
    "~",
)


def _write(name: str, data: bytes) -> Path:
    p = _DIR / name
    p.write_bytes(data)
    return p


@hs.composite
def mutated(draw, text: str) -> bytes:
    """``text`` with 1..4 random edits (replace a span, delete, insert), as bytes."""
    s = text
    for _ in range(draw(hs.integers(1, 4))):
        i = draw(hs.integers(0, max(0, len(s) - 1)))
        j = min(len(s), i + draw(hs.integers(0, 6)))
        repl = draw(hs.one_of(hs.sampled_from(_NASTY), hs.text(max_size=4)))
        s = s[:i] + repl + s[j:]
    raw = s.encode("utf-8", "surrogatepass")
    if draw(hs.booleans()) and raw:  # sometimes a flipped byte as well
        k = draw(hs.integers(0, len(raw) - 1))
        raw = raw[:k] + bytes([raw[k] ^ draw(hs.integers(1, 255))]) + raw[k + 1 :]
    return raw


def _camera_ok(cam: CameraModel) -> None:
    assert 1 <= cam.width <= 100_000 and 1 <= cam.height <= 100_000
    assert np.all(np.isfinite(cam.K)) and cam.fx > 0 and cam.fy > 0
    assert np.all(np.isfinite(cam.dist))
    assert cam.rms_px is None or (math.isfinite(cam.rms_px) and cam.rms_px >= 0)
    for v in (cam.std_intrinsics or {}).values():
        assert math.isfinite(v) and v >= 0
    # a loaded lens maps the image corners one-to-one and finitely
    corners = np.array([[0, 0], [cam.width - 1, cam.height - 1]], float)
    if cam.model == "pinhole":
        assert np.all(np.isfinite(cam.undistort(corners)))


def _load_camera(data: bytes, suffix: str = ".yaml") -> None:
    p = _write("camera" + suffix, data)
    try:
        cam = CameraModel.load(p)
    except UserError:
        return
    _camera_ok(cam)


def test_the_valid_files_are_valid() -> None:
    """The seeds of the mutations parse (else the mutation tests would test nothing)."""
    _camera_ok(CameraModel.load(_write("c1.yaml", CAMERA_FS.encode())))
    _camera_ok(CameraModel.load(_write("c2.yaml", CAMERA_ROS.encode())))
    assert len(load_targets(_write("t.yaml", TARGETS.encode())).targets) == 4
    for k, b in enumerate(BOARDS):
        assert load_board(_write(f"b{k}.yaml", b.encode())).min_corners > 0
    assert load_record(_write("m.AT2", AT2.encode())).values.size == 20
    assert load_record(_write("m.csv", CSV.encode())).values.size == 40


@FUZZ
@given(hs.binary(max_size=600))
def test_camera_random_bytes(data: bytes) -> None:
    _load_camera(data)
    _load_camera(b"%YAML:1.0\n" + data)


@FUZZ
@given(mutated(CAMERA_FS))
def test_camera_filestorage_mutations(data: bytes) -> None:
    _load_camera(data)


@FUZZ
@given(mutated(CAMERA_ROS))
def test_camera_ros_mutations(data: bytes) -> None:
    _load_camera(data)


@FUZZ
@given(
    hs.lists(
        hs.one_of(
            hs.floats(allow_nan=True, allow_infinity=True),
            hs.floats(-2.0, 2.0),
        ),
        min_size=4,
        max_size=8,
    ).filter(lambda d: len(d) in (4, 5, 8))
)
def test_camera_any_distortion_loads_only_as_a_plausible_lens(dist: list[float]) -> None:
    """Any coefficient vector: refused, or a lens that maps the image one-to-one."""
    text = CAMERA_ROS.replace(
        "{rows: 1, cols: 5, data: [-0.266, -0.0386, 0.00178, -0.00028, 0.238]}",
        f"{{rows: 1, cols: {len(dist)}, data: [{', '.join(repr(d) for d in dist)}]}}",
    )
    text = text.replace("nan", ".nan").replace("inf", ".inf")
    p = _write("dist.yaml", text.encode())
    try:
        cam = CameraModel.load(p)
    except UserError:
        return
    _camera_ok(cam)
    grid = np.stack(np.meshgrid(np.linspace(0, 639, 7), np.linspace(0, 479, 7)), -1).reshape(-1, 2)
    back = cam.distort(cam.undistort(grid))
    assert np.max(np.abs(back - grid)) <= 0.05


def _load_targets(data: bytes) -> None:
    p = _write("targets.yaml", data)
    try:
        cfg = load_targets(p)
    except UserError:
        return
    assert cfg.targets and len(set(cfg.names)) == len(cfg.names)
    for t in cfg.targets:
        assert t.name.strip() and not any(c in t.name for c in "\n\r\t\x00")
        if t.size_mm is not None:
            assert 0 < t.size_mm <= 10_000
        if t.center_px is not None:
            assert all(math.isfinite(c) for c in t.center_px)
            assert isinstance(t.size_px, int) and t.size_px >= 8
    assert cfg.scale_mm_per_px is None or 0 < cfg.scale_mm_per_px <= 10_000


@FUZZ
@given(hs.binary(max_size=400))
def test_targets_random_bytes(data: bytes) -> None:
    _load_targets(data)


@FUZZ
@given(mutated(TARGETS))
def test_targets_mutations(data: bytes) -> None:
    _load_targets(data)


def _load_board(data: bytes) -> None:
    p = _write("board.yaml", data)
    try:
        board = load_board(p)
    except UserError:
        return
    ids, pts = board.object_points()
    assert ids.size == pts.shape[0] > 0 and np.all(np.isfinite(pts))
    w, h = board.size_mm
    assert 0 < w and 0 < h and math.isfinite(w * h)
    d = board.to_dict()
    for key in ("inner_corners", "squares", "tags"):
        if key in d:
            assert all(isinstance(v, int) and 1 <= v <= MAX_PER_SIDE for v in d[key])
    for key in ("square_mm", "marker_mm", "tag_mm"):
        if key in d:
            assert 0 < d[key] <= MAX_MM


@FUZZ
@given(hs.binary(max_size=300))
def test_board_random_bytes(data: bytes) -> None:
    _load_board(data)


@FUZZ
@given(hs.sampled_from(BOARDS).flatmap(mutated))
def test_board_mutations(data: bytes) -> None:
    _load_board(data)


def _load_motion(data: bytes, suffix: str) -> None:
    p = _write("motion" + suffix, data)
    try:
        rec = load_record(p)
    except UserError:
        return
    assert rec.values.size >= 1 and np.all(np.abs(rec.values) <= MAX_ABS[rec.unit])
    assert DT_RANGE_S[0] <= rec.dt_s <= DT_RANGE_S[1]


@FUZZ
@given(hs.binary(max_size=500), hs.sampled_from([".AT2", ".csv", ".VT2"]))
def test_motion_random_bytes(data: bytes, suffix: str) -> None:
    _load_motion(data, suffix)


@FUZZ
@given(mutated(AT2))
def test_motion_at2_mutations(data: bytes) -> None:
    _load_motion(data, ".AT2")


@FUZZ
@given(mutated(CSV))
def test_motion_csv_mutations(data: bytes) -> None:
    _load_motion(data, ".csv")


@pytest.fixture(scope="module", autouse=True)
def _cleanup():
    yield
    import shutil

    shutil.rmtree(_DIR, ignore_errors=True)
