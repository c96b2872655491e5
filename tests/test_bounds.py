"""Bad numbers and bad files: each is a clear one-line error (exit 2) naming the option, file
or field, or a warning where the input is usable; never an internal error, a hang or a silently
wrong result. The cases of docs/reliability.md ("Bounds and clear errors")."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from calib import boards
from calib.boards import load_board, parse_board, rasterize
from controller.motions import Record, load_record, prepare
from loop.commands._case import check_case_size
from stvision.camera import CameraModel
from stvision.cli import main
from stvision.errors import UserError
from stvision.records import Feedback, State
from stvision.sinks.csv import CsvSink, read_result_csv
from stvision.targets import load_targets
from stvision.validate import MemoryLimitError, arg_float, check_memory, finite, integer

K = np.array([[512.0, 0.0, 323.2], [0.0, 512.0, 177.1], [0.0, 0.0, 1.0]])
DIST = [-0.1, 0.04, 0.0006, -0.0004, 0.0]

ROS = """image_width: 640
image_height: 360
camera_name: cam
camera_matrix: {rows: 3, cols: 3, data: [512, 0, 323.2, 0, 512, 177.1, 0, 0, 1]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [-0.1, 0.04, 0.0006, -0.0004, 0]}
rms_px: 0.3
std_intrinsics: {fx: 0.5, fy: 0.5}
"""

TARGETS = """family: tag36h11
targets:
  - {name: ground, tag_id: 0, size_mm: 150.0, role: reference}
  - {name: table, tag_id: 1, size_mm: 150.0}
"""


def _usage_error(argv: list[str], capsys) -> str:
    """Run the CLI expecting exit status 2; the one-line message."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "internal error" not in err and "Traceback" not in err
    return err.splitlines()[-1]


# ----------------------------------------------------------------------------- validate
def test_validate_rules() -> None:
    assert finite("--x", 3, 0, 5) == 3.0
    for bad in (math.nan, math.inf, -1.0, 6.0, "3", True, None, 10**400):
        with pytest.raises(UserError, match="--x must be a finite number in"):
            finite("--x", bad, 0, 5)
    assert integer("n", 7.0, 2) == 7  # an integral float is that integer
    with pytest.raises(UserError, match=r"n must be an integer in \[2, 500\], got 7.5"):
        integer("n", 7.5, 2, 500)  # never truncated to 7
    parse = arg_float(0, 10_000, lo_open=True, unit="frames/s")
    assert parse("240") == 240.0
    import argparse

    for text in ("nan", "inf", "0", "-3", "1e6", "abc"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"in \(0, 10000\] frames/s"):
            parse(text)


def test_memory_refusal_says_how_much(monkeypatch) -> None:
    monkeypatch.setenv("STVISION_MEMORY_LIMIT_GB", "2")
    check_memory("a small thing", 1.9e9)
    with pytest.raises(
        MemoryLimitError, match=r"would need about 23.8 GB of memory \(limit 2.0 GB"
    ):
        check_memory("a big thing", 23.8e9)
    monkeypatch.setenv("STVISION_MEMORY_LIMIT_GB", "nan")
    with pytest.raises(UserError, match="STVISION_MEMORY_LIMIT_GB"):
        check_memory("x", 1.0)


# ----------------------------------------------------------------------------- camera
def _cam_file(tmp_path: Path, text: str, name: str = "cam.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _fs_text(tmp_path: Path) -> str:
    """A valid OpenCV FileStorage camera file, as the project writes it."""
    text = CameraModel(640, 360, K, np.asarray(DIST)).save(tmp_path / "good.yaml").read_text()
    assert "data: [ 512., 0.," in text
    return text


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda t: t.replace("data: [ 512., 0.,", "data: [ .nan, 0.,"),
            "camera_matrix fx is not finite",
        ),
        (lambda t: t.replace("rows: 1\n   cols: 5", "rows: 1\n   cols: 6"), "malformed matrix"),
        (lambda t: t.replace("-1.0000000000000001e-01", ".nan"), "distortion coefficient k1"),
        (lambda t: t.replace("-1.0000000000000001e-01", ".inf"), "distortion coefficient k1"),
        (
            lambda t: t.replace("-1.0000000000000001e-01", "1.0e6"),
            r"k1 must be a finite number in \[",
        ),
        (
            lambda t: t.replace("distortion_model: pinhole", "distortion_model: kb4"),
            "unknown distortion_model 'kb4'",
        ),
        (
            lambda t: t.replace("image_width: 640", 'image_width: "wide"'),
            "'image_width' must be a number",
        ),
        (lambda t: "%YAML:1.0\n{{{{ ]]] garbage: : :\n", "cannot parse camera file"),
    ],
)
def test_camera_filestorage_errors_name_the_file_and_field(tmp_path, edit, message) -> None:
    text = _fs_text(tmp_path)
    if "-1.0000000000000001e-01" not in text:  # how cv2 writes -0.1 differs between versions
        text = text.replace("-0.10000000000000001", "-1.0000000000000001e-01")
    p = _cam_file(tmp_path, edit(text))
    with pytest.raises(UserError, match=message) as exc:
        CameraModel.load(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("image_width: 640", "image_width: wide", "'image_width' must be a number, got 'wide'"),
        ("rms_px: 0.3", "rms_px: small", "'rms_px' must be a number, got 'small'"),
        ("fx: 0.5", "fx: abc", "'std_intrinsics.fx' must be a number"),
        ("plumb_bob", "kannala_brandt", "unknown distortion_model 'kannala_brandt'"),
        (
            "data: [-0.1, 0.04, 0.0006, -0.0004, 0]",
            "data: [-0.1, 0.04, 0.0006, -0.0004]",
            "has 4 values, rows x cols = 1x5",
        ),
        ("rows: 3, cols: 3", "rows: 3, cols: 4", "has 9 values, rows x cols = 3x4"),
        ("data: [512, 0, 323.2", "data: [.nan, 0, 323.2", "camera_matrix fx is not finite"),
        ("0, 0, 1]}", "0, 0, 2]}", r"must be \[\[fx, skew, cx\], \[0, fy, cy\], \[0, 0, 1\]\]"),
    ],
)
def test_camera_ros_errors(tmp_path, old, new, message) -> None:
    assert old in ROS
    p = _cam_file(tmp_path, ROS.replace(old, new))
    with pytest.raises(UserError, match=message):
        CameraModel.load(p)


def test_camera_binary_and_empty_files(tmp_path) -> None:
    p = tmp_path / "bin.yaml"
    p.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(UserError, match="is not a text file"):
        CameraModel.load(p)
    p.write_bytes(b"")
    with pytest.raises(UserError, match="is empty"):
        CameraModel.load(p)


def test_missing_distortion_is_a_warning_and_reads_as_an_ideal_lens(tmp_path, caplog) -> None:
    text = "\n".join(ln for ln in ROS.splitlines() if not ln.startswith("distortion_coeff"))
    cam = CameraModel.load(_cam_file(tmp_path, text))
    assert not np.any(cam.dist)
    assert any("no distortion_coefficients" in r.getMessage() for r in caplog.records)
    # an ideal lens: undistortion is the pinhole inverse exactly
    uv = np.array([[10.0, 20.0], [600.0, 340.0]])
    xy = cam.undistort(uv)
    assert np.allclose(xy, (uv - [323.2, 177.1]) / 512.0)


@pytest.mark.parametrize(
    ("k1", "message"),
    [
        # r_d = r (1 + k1 r^2) with k1 = 1000: the local magnification at the image corner
        # (1 + 3 k1 r^2)^(1/2) (1 + k1 r^2)^(1/2) is over 10x
        (1000.0, "magnify the image"),
        # k1 = -1: r (1 - r^2) turns back at r = 0.58, inside the image: not one-to-one
        (-1.0, "not one-to-one"),
    ],
)
def test_implausible_lens_is_refused(tmp_path, k1, message) -> None:
    text = ROS.replace("data: [-0.1, 0.04, 0.0006, -0.0004, 0]", f"data: [{k1}, 0, 0, 0, 0]")
    with pytest.raises(UserError, match=message):
        CameraModel.load(_cam_file(tmp_path, text))
    # the analytic magnification at the worst corner, for k1 = 1000 (independent of the code)
    if k1 > 0:
        ud = np.hypot(323.2, 177.1) / 512.0  # distorted normalised radius at pixel (0, 0)
        r = np.roots([k1, 0, 1, -ud]).real.max()  # r (1 + k1 r^2) = ud
        assert math.sqrt((1 + 3 * k1 * r * r) * (1 + k1 * r * r)) > 10


def test_real_calibration_passes_the_lens_check(shared_dir) -> None:
    p = shared_dir / "datasets/real/opencv-chessboard-left/left_intrinsics.yml"
    if not p.is_file():
        pytest.skip("left_intrinsics.yml not available")
    cam = CameraModel.load(p)  # strong barrel (k1 = -0.27, k3 = 0.24): a real lens
    assert cam.dist.size == 5 and cam.width == 640


def test_cli_camera_error_is_one_line_exit_2(tmp_path, capsys) -> None:
    cam = _cam_file(tmp_path, ROS.replace("rms_px: 0.3", "rms_px: small"))
    tg = tmp_path / "t.yaml"
    tg.write_text(TARGETS)
    line = _usage_error(
        ["extract", str(tmp_path / "v.mkv"), "--camera", str(cam), "--targets", str(tg), "-o",
         str(tmp_path / "r.csv")],
        capsys,
    )  # fmt: skip
    assert "rms_px" in line and str(cam) in line


# ----------------------------------------------------------------------------- targets
@pytest.mark.parametrize(
    ("line", "message"),
    [
        (
            "  - {name: dot1, template: {center_px: [.nan, 3], size_px: 16}}",
            "template.center_px must be a finite",
        ),
        (
            "  - {name: dot1, template: {center_px: [1e300, 3], size_px: 16}}",
            "template.center_px must be a finite",
        ),
        ("  - {name: f2, tag_id: 2, size_mm: .inf}", "size_mm must be a finite number in"),
        ("  - {name: f2, tag_id: 2, size_mm: .nan}", "size_mm must be a finite number in"),
        ('  - {name: "f\\n2", tag_id: 2, size_mm: 150}', "contains a control character"),
        (
            "  - {name: dot1, template: {center_px: [5, 3], size_px: 16.5}}",
            "size_px must be an integer",
        ),
    ],
)
def test_targets_field_errors(tmp_path, line, message) -> None:
    p = tmp_path / "t.yaml"
    p.write_text(TARGETS + line + "\n")
    with pytest.raises(UserError, match=message) as exc:
        load_targets(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_names_with_commas_and_quotes_round_trip_through_the_result_csv(tmp_path) -> None:
    names = ["ta,ble", 'floor "1"', "plain"]
    with CsvSink(tmp_path / "r.csv", names) as sink:
        for i in range(3):
            st = {n: State(i, i / 10, n, 1.5, -2.0, 0, 0, 0, 0, np.zeros(6)) for n in names}
            sink.write(Feedback(i, i, i / 10, st))
    back = read_result_csv(tmp_path / "r.csv")
    assert list(back) == names
    for n in names:
        assert np.array_equal(back[n]["frame"], [0, 1, 2])
        assert np.allclose(back[n]["x_mm"], 1.5) and np.allclose(back[n]["y_mm"], -2.0)


# ----------------------------------------------------------------------------- boards
@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"kind": "checkerboard", "inner_corners": [9, 6], "square_mm": math.nan},
            "square_mm must be a finite",
        ),
        (
            {"kind": "checkerboard", "inner_corners": [9, 6], "square_mm": 1e300},
            "square_mm must be a finite",
        ),
        (
            {"kind": "checkerboard", "inner_corners": [7.5, 5], "square_mm": 30},
            "cols must be an integer in",
        ),
        (
            {"kind": "checkerboard", "inner_corners": [100000, 100000], "square_mm": 1},
            "must be an integer in",
        ),
        (
            {
                "kind": "checkerboard",
                "inner_corners": [9, 6],
                "square_mm": 30,
                "margin_mm": math.inf,
            },
            "margin_mm",
        ),
        (
            {"kind": "charuco", "squares": [8, 6], "square_mm": 40, "marker_mm": math.nan},
            "marker_mm",
        ),
        ({"kind": "aprilgrid", "tags": [6, 6], "tag_mm": 60, "spacing": math.nan}, "spacing"),
        ({"kind": "checkerboard", "inner_corners": [9, 6], "square_mm": "abc"}, "must be a number"),
    ],
)
def test_board_field_errors(data, message) -> None:
    with pytest.raises(UserError, match=message) as exc:
        parse_board(data, "b.yaml")
    assert str(exc.value).startswith("b.yaml: ")


def test_board_numbers_written_with_an_exponent_still_read(tmp_path) -> None:
    p = tmp_path / "b.yaml"
    p.write_text(
        "{kind: checkerboard, inner_corners: [9, 6], square_mm: 3e1}\n"
    )  # YAML 1.1: a string
    b = load_board(p)
    assert b.square_mm == 30.0 and b.inner_corners == (9, 6)


def test_rasterize_in_bands_has_the_exact_area_coverage(monkeypatch) -> None:
    """A black rectangle from 0.25 to 6.5 px (x) and 0.5 to 9.75 px (y) on white: the
    pixels it partly covers have the covered fraction, whatever the band size."""
    monkeypatch.setattr(boards, "_BAND_BYTES", 8 * 12 * 3)  # bands of a few rows
    img = rasterize([(0.25, 0.5, 6.5, 9.75, 0.0)], 8.0, 11.0, 1.0)
    fx = np.clip(np.minimum(np.arange(8) + 1, 6.5) - np.maximum(np.arange(8), 0.25), 0, 1)
    fy = np.clip(np.minimum(np.arange(11) + 1, 9.75) - np.maximum(np.arange(11), 0.5), 0, 1)
    assert np.allclose(img, 255.0 * (1.0 - np.outer(fy, fx)), atol=1e-4)


def test_rendering_beyond_the_memory_limit_says_how_much(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("STVISION_MEMORY_LIMIT_GB", "1")
    b = tmp_path / "b.yaml"
    b.write_text("{kind: checkerboard, inner_corners: [9, 6], square_mm: 300}\n")
    # 3.6 x 2.7 m at 2400 dpi: 340 157 x 255 118 px, about 5 bytes each
    line = _usage_error(["board", str(b), "-o", str(tmp_path / "b.png"), "--dpi", "2400"], capsys)
    assert "would need about" in line and "GB of memory" in line
    need_gb = float(line.split("would need about ")[1].split(" GB")[0])
    assert 5 * 340157 * 255118 / 1e9 <= need_gb < 1.2 * 5 * 340157 * 255118 / 1e9
    assert not (tmp_path / "b.png").exists()


# ----------------------------------------------------------------------------- motions
def test_motion_file_errors(tmp_path) -> None:
    at2 = tmp_path / "dt.AT2"
    at2.write_text(
        "PEER\nx\nACCELERATION TIME SERIES IN UNITS OF G\nNPTS=  10, DT= 1e-9 SEC\n"
        + "0.01 0.02 0.0 0.01 0.0\n" * 2
    )
    with pytest.raises(UserError, match=r"DT= 1e-09 s is out of range"):
        load_record(at2)
    big = tmp_path / "big.csv"
    big.write_text(
        "time_s,acc_g\n" + "".join(f"{0.01 * i},{(-1) ** i * 1e308}\n" for i in range(50))
    )
    with pytest.raises(UserError, match=r"big.csv:2: value 1e\+308 g is not finite or beyond"):
        load_record(big)
    nan_t = tmp_path / "t.csv"
    nan_t.write_text("time_s,disp_mm\n0,0\n0.01,1\nnan,2\n0.03,3\n")
    with pytest.raises(UserError, match=r"t.csv:4: time_s nan is not finite"):
        load_record(nan_t)
    binary = tmp_path / "b.csv"
    binary.write_bytes(b"\x80\x81\xfe" * 50)
    with pytest.raises(UserError):
        load_record(binary)


def test_a_record_too_short_for_the_control_rate_is_an_error() -> None:
    rec = Record("short", 1e-5, np.sin(np.arange(20) / 3.0) * 0.1, "g")  # 0.19 ms
    with pytest.raises(UserError, match="less than 4 control periods"):
        prepare(rec, dt_s=1e-3)


def test_record_length_and_memory_are_checked_before_the_run(monkeypatch) -> None:
    monkeypatch.setenv("STVISION_MEMORY_LIMIT_GB", "8")
    long_rec = Record("m_2M", 0.005, np.zeros(2_000_000), "g")  # 10 000 s
    with pytest.raises(UserError, match="lasts 10000 s"):
        check_case_size(long_rec, 1000.0)
    check_case_size(long_rec, 1000.0, duration_s=60.0)  # a part of it is fine
    rec = Record("synthetic", 0.005, np.zeros(4001), "g")  # 20 s
    with pytest.raises(MemoryLimitError, match=r"2.1e\+07 samples\) would need about 10.7 GB"):
        check_case_size(rec, 1e6)  # (20 + 1) s x 1e6 Hz x 500 B + 150 MB


def test_simulate_refuses_before_running(capsys, monkeypatch) -> None:
    monkeypatch.setenv("STVISION_MEMORY_LIMIT_GB", "0.5")
    line = _usage_error(["simulate", "--rate-hz", "100000", "--specimen", "bare"], capsys)
    assert "would need about" in line and "--rate-hz" in line


# ----------------------------------------------------------------------------- options
@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["live", "--source", "synthetic", "--fps", "nan"], "--fps"),
        (["live", "--source", "synthetic", "--fps", "0"], "--fps"),
        (["live", "--source", "synthetic", "--fps", "1e6", "--duration-s", "2"], "--fps"),
        (["live", "--source", "synthetic", "--duration-s", "nan"], "--duration-s"),
        (["live", "--source", "synthetic", "--latency-offset-s", "nan"], "--latency-offset-s"),
        (["live", "--source", "synthetic", "--coast-s", "-1"], "--coast-s"),
        (["live", "--source", "synthetic", "--coast-s", "nan"], "--coast-s"),
        (["live", "--source", "synthetic", "--bandwidth", "-3"], "--bandwidth"),
        (["listen", "udp://127.0.0.1:0", "-o", "x.csv", "--duration-s", "nan"], "--duration-s"),
        (["synth", "-o", "d", "--seed", "-1"], "--seed"),
        (["synth", "-o", "d", "--f1-hz", "1e6"], "--f1-hz"),
        (["synth", "-o", "d", "--noise-grey", "nan"], "--noise-grey"),
        (["simulate", "--seed", "-1"], "--seed"),
        (["simulate", "--rate-hz", "1e7"], "--rate-hz"),
        (["simulate", "--rate-hz", "nan"], "--rate-hz"),
        (["simulate", "--peak-disp-mm", "1e-12"], "--peak-disp-mm"),
        (
            ["tags", "--ids", "0-3", "--size-mm", "50", "-o", "t.png", "--columns", "-2"],
            "--columns",
        ),
        (["tags", "--ids", "0-3", "--size-mm", "1e6", "-o", "t.png"], "--size-mm"),
        (["board", "b.yaml", "-o", "b.png", "--dpi", "1e6"], "--dpi"),
        (["extract", "v.mkv", "--targets", "t.yaml", "-o", "r.csv", "--jobs", "0"], "--jobs"),
        (["calibrate", "x.png", "--board", "b.yaml", "-o", "c.yaml", "--every", "0"], "--every"),
    ],
)
def test_bad_options_are_usage_errors_naming_the_option(argv, option, capsys) -> None:
    line = _usage_error(argv, capsys)
    assert f"argument {option}" in line and "must be" in line


@pytest.mark.slow
def test_run_level_option_errors(tmp_path, capsys) -> None:
    line = _usage_error(
        [
            "live",
            "--source",
            "synthetic",
            "--fps",
            "240",
            "--bandwidth",
            "200",
            "--duration-s",
            "1",
        ],
        capsys,
    )
    assert "--bandwidth 200 Hz must be below half the frame rate" in line
    line = _usage_error(
        ["tags", "--ids", "0-999999999", "--size-mm", "50", "-o", str(tmp_path / "t.png")], capsys
    )
    assert "--ids" in line


# ----------------------------------------------------------------------------- live
def _clip():
    from stvision.synth.sources import periodic_synthetic_clip

    return periodic_synthetic_clip(fps=240, cycle_frames=8, width=320, height=240, amplitude_mm=5)


@pytest.mark.slow
def test_duration_is_honoured_when_no_frame_arrives() -> None:
    """A source that stops delivering (a camera unplugged): the run ends at --duration, not
    when (if ever) the next frame comes; and a camera at 1e6 frames/s (the pacing loop
    cannot keep up) ends on time too."""
    from stvision.live import run_live
    from stvision.synth.sources import synthetic_camera
    from stvision.track import make_tracker

    images, cam, tg, _ = _clip()

    def stops_after_20_frames():
        yield from synthetic_camera(images, 240.0, n_frames=20)
        for _ in range(200):  # 20 s of silence, then the source ends
            time.sleep(0.1)

    rep = run_live(
        stops_after_20_frames(), make_tracker(tg, camera=cam), tg, cam,
        publish="udp://127.0.0.1:9", duration_s=1.0,
    )  # fmt: skip
    assert rep.ended_by.startswith("duration (no frame for the last")
    assert 0 < rep.frames <= 20
    rep = run_live(
        synthetic_camera(images, 1e6), make_tracker(tg, camera=cam), tg, cam,
        publish="udp://127.0.0.1:9", duration_s=1.0,
    )  # fmt: skip
    assert rep.ended_by.startswith("duration")


def test_latency_counts_only_datagrams_that_went_out() -> None:
    """Nobody listens on the port (every other send is refused): latency is measured for
    the datagrams sent, never from an earlier send (which gave negative latencies)."""
    from stvision.live import run_live
    from stvision.synth.sources import synthetic_camera
    from stvision.track import make_tracker

    images, cam, tg, _ = _clip()
    rep = run_live(
        synthetic_camera(images, 240.0, n_frames=120), make_tracker(tg, camera=cam), tg, cam,
        publish="udp://127.0.0.1:9",
    )  # fmt: skip
    assert rep.datagrams_dropped > 0
    assert rep.latency_ms["n"] <= rep.datagrams_sent
    assert rep.latency_ms["n"] == 0 or rep.latency_ms["mean"] > 0


def test_a_forged_sequence_number_does_not_count_as_loss() -> None:
    """One datagram from another socket with a sequence number 10^6 ahead: rejected as from
    another sender; the loss stays 0 (it was "lost 99.92 %")."""
    import socket

    from stvision import protocol as P
    from stvision.feedback_client import FeedbackReceiver
    from stvision.sinks.udp import UdpSink

    names = ["floor1"]

    def fb(i: int) -> Feedback:
        s = State(i, i / 240, "floor1", 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.full(6, 0.1))
        return Feedback(i, i, i / 240, {"floor1": s}, time.monotonic_ns())

    with FeedbackReceiver() as rx:
        forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with UdpSink(f"udp://127.0.0.1:{rx.address[1]}", names, final_datagrams=0) as real:
            for i in range(40):
                real.write(fb(i))
                if i == 20:
                    forged = P.Encoder(names, session=real.encoder.session).encode(fb(10**6))
                    forger.sendto(forged, rx.address)
            got = []
            while (g := rx.recv(timeout_s=0.3)) is not None:
                got.append(g[0])
        forger.close()
    assert [d.seq for d in got] == list(range(40))
    assert rx.stats.lost == 0 and rx.stats.loss_pct == 0.0


def test_live_warns_when_no_target_is_ever_tracked(tmp_path, capsys) -> None:
    import cv2

    video = tmp_path / "noise.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 240), False)
    rng = np.random.default_rng(0)
    for _ in range(70):
        w.write(rng.integers(0, 255, (240, 320), dtype=np.uint8))
    w.release()
    cam = CameraModel(320, 240, [[256, 0, 160], [0, 256, 120], [0, 0, 1]], np.zeros(5))
    cam.save(tmp_path / "c.yaml")
    (tmp_path / "t.yaml").write_text(TARGETS)
    code = main(
        ["live", "--source", str(video), "--camera", str(tmp_path / "c.yaml"), "--targets",
         str(tmp_path / "t.yaml"), "--publish", "udp://127.0.0.1:9"]
    )  # fmt: skip
    err = capsys.readouterr().err
    assert code == 0
    assert "warning: no target tracked in the first 60 frames" in err
