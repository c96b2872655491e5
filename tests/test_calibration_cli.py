"""Calibration reachable from the command line: board examples, synth-calib, compare."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from calib.boards import parse_board
from stvision.camera import CameraModel
from stvision.cli import build_parser, main
from stvision.commands.board import EXAMPLES
from stvision.commands.synth_calib import compare_cameras


@pytest.mark.parametrize("kind", sorted(EXAMPLES))
def test_board_examples_are_valid_board_files(kind, capsys) -> None:
    assert main(["board", "--example", kind]) == 0
    text = capsys.readouterr().out
    board = parse_board(yaml.safe_load(text), f"example {kind}")
    assert board.kind == kind
    # the example renders at print size: 300 dpi -> 11.81 px/mm
    img = board.render(300.0)
    w_mm, h_mm = board.size_mm
    assert img.shape[1] == pytest.approx(w_mm * 300 / 25.4, abs=1)
    assert img.shape[0] == pytest.approx(h_mm * 300 / 25.4, abs=1)


def test_board_help_shows_the_file_format() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    text = sub.choices["board"].format_help()
    for key in ("inner_corners", "square_mm", "marker_mm", "tag_mm", "--example"):
        assert key in text


def test_board_without_file_or_example_is_a_usage_error(capsys) -> None:
    assert main(["board"]) == 2
    assert "--example" in capsys.readouterr().err


def _truth_camera(path) -> CameraModel:
    cam = CameraModel(
        640, 480, [[560.0, 0, 322.0], [0, 561.0, 238.5], [0, 0, 1]], [-0.22, 0.08, 0.0, 0.0, 0.0]
    )
    cam.save(path)
    return cam


@pytest.mark.slow
def test_synth_calib_then_calibrate_recovers_the_rendering_camera(tmp_path, capsys) -> None:
    truth = _truth_camera(tmp_path / "truth.yaml")
    (tmp_path / "board.yaml").write_text(EXAMPLES["checkerboard"])
    views = tmp_path / "views"
    argv = ["synth-calib", "--board", str(tmp_path / "board.yaml"), "--camera"]
    argv += [str(tmp_path / "truth.yaml"), "--views", "10", "-o", str(views), "--seed", "3"]
    assert main(argv) == 0
    images = sorted(views.glob("view_*.png"))
    assert len(images) == 10
    poses = json.loads((views / "poses.json").read_text())
    assert len(poses["views"]) == 10 and all(v["points_in_view"] == 54 for v in poses["views"])
    # the folder's board file is the one given
    assert parse_board(yaml.safe_load((views / "board.yaml").read_text())).to_dict() == (
        parse_board(yaml.safe_load(EXAMPLES["checkerboard"])).to_dict()
    )
    out = tmp_path / "camera.yaml"
    argv = ["calibrate", "--board", str(views / "board.yaml"), "-o", str(out)]
    assert main(argv + [str(p) for p in images]) == 0
    cal = CameraModel.load(out)
    # within 0.1 % in focal length and 0.5 px in the principal point of the camera that
    # rendered the views (an independent truth: the renderer traces rays through it)
    assert abs(cal.fx / truth.fx - 1) < 1e-3 and abs(cal.fy / truth.fy - 1) < 1e-3
    assert abs(cal.cx - truth.cx) < 0.5 and abs(cal.cy - truth.cy) < 0.5
    assert abs(cal.dist[0] - truth.dist[0]) < 0.01
    capsys.readouterr()
    assert main(["synth-calib", "--check", str(out), str(views)]) == 0
    text = capsys.readouterr().out
    assert "fx" in text and "k1" in text and "scale error" in text


def test_compare_cameras_against_a_known_focal_error() -> None:
    t = CameraModel(1000, 800, [[800.0, 0, 500], [0, 800.0, 400], [0, 0, 1]], np.zeros(5))
    c = CameraModel(1000, 800, [[804.0, 0, 501], [0, 800.0, 400], [0, 0, 1]], np.zeros(5))
    e = compare_cameras(c, t)
    assert e["fx"] == pytest.approx(4.0) and e["fx_pct"] == pytest.approx(0.5)
    assert e["cx"] == pytest.approx(1.0) and e["fy"] == 0 and e["k1"] == 0
    # a 0.5 % longer focal length reads 0.5 % shorter distances in the image plane: the
    # normalised step of one pixel is 1/fx
    assert e["scale_pct"] == pytest.approx(100 * (1 - 800 / 804), rel=1e-6)


def test_synth_calib_refuses_missing_options(tmp_path, capsys) -> None:
    assert main(["synth-calib", "--views", "3"]) == 2
    assert "--board is required" in capsys.readouterr().err


def _csv(path, cols, rows) -> None:
    path.write_text(",".join(cols) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")


def test_compare_command_prints_accuracy_and_the_time_offset(tmp_path, capsys) -> None:
    from stvision.records import RESULT_COLUMNS, TRUTH_COLUMNS

    t = np.arange(50) / 100
    x = 5 * np.sin(2 * np.pi * 2 * t)
    truth, res = [], []
    for i in range(50):
        truth.append([i, t[i] + 0.002, "ground", 0, 0, 0, 0, 0, 0])
        truth.append([i, t[i] + 0.002, "table", x[i], 0, 0, 0, 0, 0])
        res.append([i, t[i], "table", x[i] + (0.05 if i % 2 else -0.05), 0, "", "", "", "", 1])
    _csv(tmp_path / "truth.csv", TRUTH_COLUMNS, truth)
    _csv(tmp_path / "result.csv", RESULT_COLUMNS, res)
    (tmp_path / "scene.json").write_text(
        json.dumps({"pixel_footprint": {"table": {"mm_per_px": 0.5}}})
    )
    assert main(["compare", str(tmp_path / "result.csv"), str(tmp_path / "truth.csv")]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("table"))
    assert line.split()[1] == "100.0" and float(line.split()[2]) == pytest.approx(0.05)
    assert float(line.split()[4]) == pytest.approx(0.05 / np.sqrt(2) / 0.5, rel=1e-3)
    assert "+2.000 ms" in out
    assert (
        main(["compare", str(tmp_path / "result.csv"), str(tmp_path / "truth.csv"), "--json"]) == 0
    )
    data = json.loads(capsys.readouterr().out)
    assert data["time_offset_s"] == pytest.approx(0.002)
    assert data["targets"][0]["rms_x_mm"] == pytest.approx(0.05)


def test_compare_refuses_unrelated_files(tmp_path, capsys) -> None:
    from stvision.records import RESULT_COLUMNS, TRUTH_COLUMNS

    _csv(tmp_path / "t.csv", TRUTH_COLUMNS, [[0, 0.0, "a", 1, 0, 0, 0, 0, 0]])
    _csv(tmp_path / "r.csv", RESULT_COLUMNS, [[0, 0.0, "b", 1, 0, "", "", "", "", 1]])
    assert main(["compare", str(tmp_path / "r.csv"), str(tmp_path / "t.csv")]) == 2
    assert "no moving target" in capsys.readouterr().err


@pytest.mark.slow
def test_the_readme_calibration_steps_on_real_photos(shared_dir, tmp_path, monkeypatch) -> None:
    """The README's steps (board --example, calibrate ... photos/*.jpg) on OpenCV's real
    chessboard photos, against OpenCV's own published calibration of them."""
    import shutil

    import cv2

    src = shared_dir / "datasets" / "real" / "opencv-chessboard-left"
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in sorted(src.glob("left*.jpg")):
        shutil.copy(p, photos / p.name)
    monkeypatch.chdir(tmp_path)
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["board", "--example", "checkerboard"]) == 0
    (tmp_path / "board.yaml").write_text(buf.getvalue())
    images = [str(p.relative_to(tmp_path)) for p in sorted(photos.glob("*.jpg"))]
    assert main(["calibrate", "--board", "board.yaml", "-o", "camera.yaml", *images]) == 0
    cal = CameraModel.load(tmp_path / "camera.yaml")
    fs = cv2.FileStorage(str(src / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    fs.release()
    # OpenCV's sample fixed the aspect ratio and used its own corners: agree within 1 %
    assert abs(cal.fx / K[0, 0] - 1) < 0.01 and abs(cal.fy / K[1, 1] - 1) < 0.01
    assert abs(cal.cx - K[0, 2]) < 5 and abs(cal.cy - K[1, 2]) < 5
