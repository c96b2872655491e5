"""Foxglove-ready outputs: MCAP on the Unix epoch, plot-ready positions, frame images with
the tracked targets, the live WebSocket view (on 127.0.0.1 only)."""

from __future__ import annotations

import base64
import json
import time

import numpy as np
import pytest

from stvision.cli import main
from stvision.recording import iter_result_rows, read_metadata, read_recording
from stvision.records import Feedback, Frame, Observation, State
from stvision.sinks import foxglove_msgs as fx
from stvision.sinks.mcap import McapSink, topic_for

NAMES = ["table", "floor1"]


def _fb(i: int) -> Feedback:
    t = i / 100
    st = {n: State(i, t, n, 1.0 + i, -2.0, 3.0, 4.0, 5.0, 6.0, np.ones(6)) for n in NAMES}
    cap = time.monotonic_ns()
    return Feedback(i, i, t, st, cap, cap + 500_000)


def _by_topic(path):
    rec = read_recording(path)
    out: dict[str, list] = {}
    for m in rec.messages:
        ch = rec.channels[m.channel_id]
        out.setdefault(ch.topic, []).append((m, json.loads(m.data), rec.schemas[ch.schema_id]))
    return out


def test_log_times_are_unix_epoch_with_the_monotonic_time_kept(tmp_path) -> None:
    before = time.time_ns() - time.monotonic_ns()
    with McapSink(tmp_path / "a.mcap", NAMES, positions=True) as sink:
        for i in range(20):
            sink.write(_fb(i))
    after = time.time_ns() - time.monotonic_ns()
    topics = _by_topic(tmp_path / "a.mcap")
    off = int(read_metadata(tmp_path / "a.mcap")["clock"]["monotonic_to_unix_ns"])
    assert min(before, after) - 1_000_000 <= off <= max(before, after) + 1_000_000
    for m, msg, _ in topics[topic_for("table")]:
        assert m.log_time == msg["t_capture_ns"] + off
        # an epoch time of today, not seconds since boot
        assert abs(m.log_time - time.time_ns()) < 60e9
    # the result rows read as before (the new channel is skipped)
    rows = list(iter_result_rows(tmp_path / "a.mcap"))
    assert len(rows) == 40 and {r["target"] for r in rows} == set(NAMES)


def test_positions_channel_is_plot_ready_and_valid(tmp_path) -> None:
    from jsonschema import validate

    with McapSink(tmp_path / "p.mcap", NAMES, positions=True) as sink:
        for i in range(5):
            sink.write(_fb(i))
    topics = _by_topic(tmp_path / "p.mcap")
    pos = topics[fx.TOPIC_POSITIONS]
    assert len(pos) == 5
    for m, msg, schema in pos:
        assert schema.name == "stvision.Positions"
        validate(msg, json.loads(schema.data))
        i = msg["frame"]
        assert msg["targets"]["table"]["x_mm"] == pytest.approx(1.0 + i)
        assert msg["targets"]["floor1"]["valid"] is True
        ts = msg["timestamp"]
        assert ts["sec"] * 1_000_000_000 + ts["nsec"] == m.log_time


def test_annotations_convert_pixel_conventions_and_mark_lost_targets() -> None:
    corners = np.array([[10.0, 20.0], [30.0, 20.0], [30.0, 40.0], [10.0, 40.0]])
    obs = {
        "table": Observation(0, 0.0, "table", 20.0, 30.0, corners_px=corners),
        "floor1": Observation(0, 0.0, "floor1", np.nan, np.nan, valid=False),
    }
    msg = fx.annotations_message(obs, NAMES, 5, scale=0.5)
    (loop,) = msg["points"]
    assert loop["type"] == 2  # LINE_LOOP
    # OpenCV centre-of-pixel -> Foxglove corner-of-pixel (+0.5), then scaled
    assert [(p["x"], p["y"]) for p in loop["points"]] == [
        ((u + 0.5) * 0.5, (v + 0.5) * 0.5) for u, v in corners
    ]
    assert msg["circles"][0]["position"] == {"x": 10.25, "y": 15.25}
    texts = {t["text"] for t in msg["texts"]}
    assert texts == {"table", "floor1: lost"}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("fox") / "scene"
    argv = ["synth", "-o", str(out), "--duration-s", "1", "--fps", "60", "--no-progress"]
    assert main(argv + ["--resolution", "960x540", "--codec", "raw"]) == 0
    return out


@pytest.mark.slow
def test_extract_records_images_whose_outlines_are_where_the_tags_are(scene, tmp_path) -> None:
    """The annotation outlines are checked against a second method: AprilTag detection
    (the apriltag library) in the recorded JPEG itself."""
    import apriltag
    import cv2
    from jsonschema import validate

    rec = tmp_path / "r.mcap"
    argv = ["extract", str(scene / "video.avi"), "--camera", str(scene / "camera.yaml")]
    argv += ["--targets", str(scene / "targets.yaml"), "-o", str(tmp_path / "r.csv")]
    assert main(argv + ["--mcap", str(rec), "--mcap-images", "4"]) == 0
    topics = _by_topic(rec)
    images, anns = topics[fx.TOPIC_IMAGE], topics[fx.TOPIC_ANNOTATIONS]
    assert len(images) == len(anns) == 4  # 1 s at 4 per second
    det = apriltag.apriltag("tag36h11", threads=1)
    for (mi, img, si), (ma, ann, sa) in zip(images, anns, strict=True):
        assert si.name == "foxglove.CompressedImage" and sa.name == "foxglove.ImageAnnotations"
        validate(img, json.loads(si.data))
        validate(ann, json.loads(sa.data))
        assert mi.log_time == ma.log_time
        im = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), 0)
        assert im.shape == (540, 960)
        found = [np.asarray(d["lb-rb-rt-lt"], float) for d in det.detect(im)]
        assert len(ann["points"]) == 4 == len(found)
        for loop in ann["points"]:
            pts = np.array([[p["x"], p["y"]] for p in loop["points"]])
            # the apriltag binding's corners use Foxglove's convention (pixel corners at
            # integers): the same numbers, whatever the corner order
            d = min(np.abs(np.sort(pts, axis=0) - np.sort(f, axis=0)).max() for f in found)
            assert d < 0.6


def _wait_subscribed(view, n: int, timeout_s: float = 20.0) -> None:
    """Until the server has the client's ``n`` subscriptions (a loaded machine is slow)."""
    t_end = time.monotonic() + timeout_s
    while view.subscribed() < n and time.monotonic() < t_end:
        time.sleep(0.02)
    assert view.subscribed() >= n


def test_live_view_serves_the_channels_on_loopback() -> None:
    pytest.importorskip("foxglove")
    from stvision.sinks.foxglove_ws import FoxgloveLive, ProbeClient

    view = FoxgloveLive(NAMES, port=0, images_hz=25.0, states_hz=0)
    try:
        assert view.url.startswith("ws://127.0.0.1:")
        with ProbeClient(view.port) as client:
            t_end = time.monotonic() + 5
            while len(client.channels) < 6 and time.monotonic() < t_end:
                time.sleep(0.02)
            topics = {c["topic"] for c in client.channels.values()}
            assert {topic_for(n) for n in NAMES} | set(fx.SCHEMAS) <= topics
            _wait_subscribed(view, len(client.channels))  # the subscriptions reach the server
            img = np.tile(np.arange(64, dtype=np.uint8), (48, 1))
            for i in range(40):
                fb = _fb(i)
                obs = {n: Observation(i, fb.t_s, n, 10.0, 10.0) for n in NAMES}
                view.write(fb, obs)
                view.offer_frame(Frame(i, fb.t_s, img))
                time.sleep(0.005)
            view.log_event("WARNING", "falling behind: a test")
            assert client.wait_for(topic_for("table"), 40)
            assert client.wait_for(fx.TOPIC_IMAGE, 5) and client.wait_for(fx.TOPIC_LOG, 1)
            msg = json.loads(client.last[topic_for("table")])
            assert msg["frame"] == 39 and msg["x_mm"] == pytest.approx(40.0)
            assert abs(client.log_times[topic_for("table")] - time.time_ns()) < 60e9
            im = json.loads(client.last[fx.TOPIC_IMAGE])
            dec = np.frombuffer(base64.b64decode(im["data"]), np.uint8)
            import cv2

            assert cv2.imdecode(dec, 0).shape == (48, 64)
            assert json.loads(client.last[fx.TOPIC_LOG])["level"] == 3
    finally:
        view.close()


@pytest.mark.slow
def test_live_cli_with_foxglove_and_recorded_images(tmp_path, capsys) -> None:
    pytest.importorskip("foxglove")
    rec = tmp_path / "run.mcap"
    argv = ["live", "--source", "synthetic", "--synthetic-size", "640x360", "--max-frames"]
    argv += ["240", "--record", str(rec), "--mcap-images", "10", "--foxglove", "127.0.0.1:0"]
    assert main(argv) == 0
    assert "live view ws://127.0.0.1:" in capsys.readouterr().err
    topics = _by_topic(rec)
    assert len(topics[fx.TOPIC_IMAGE]) >= 5 and len(topics[fx.TOPIC_ANNOTATIONS]) >= 5
    assert len(topics[fx.TOPIC_POSITIONS]) == 240


def test_live_view_sends_states_at_most_states_hz() -> None:
    pytest.importorskip("foxglove")
    from stvision.sinks.foxglove_ws import FoxgloveLive, ProbeClient

    view = FoxgloveLive(NAMES, port=0, images_hz=0, states_hz=60.0)
    try:
        with ProbeClient(view.port) as client:
            t_end = time.monotonic() + 5
            while len(client.channels) < 6 and time.monotonic() < t_end:
                time.sleep(0.02)
            _wait_subscribed(view, len(client.channels))
            for i in range(240):  # one second of a 240 frames/s stream
                t = i / 240
                st = {n: State(i, t, n, 1.0, 2.0) for n in NAMES}
                view.write(Feedback(i, i, t, st, time.monotonic_ns()))
            assert client.wait_for(topic_for("table"), 60)
            time.sleep(0.3)
            assert client.counts[topic_for("table")] == 60
            assert client.counts[fx.TOPIC_POSITIONS] == 60
    finally:
        view.close()


def test_foxglove_address_errors(capsys) -> None:
    from stvision.sinks.foxglove_ws import parse_host_port

    assert parse_host_port("9000") == ("127.0.0.1", 9000)
    assert parse_host_port(":9000") == ("127.0.0.1", 9000)
    assert parse_host_port("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_host_port("[::1]:9000") == ("::1", 9000)
    assert main(["live", "--source", "synthetic", "--foxglove", "host:port"]) == 2
    assert "--foxglove" in capsys.readouterr().err
    assert main(["live", "--source", "synthetic", "--mcap-images", "2"]) == 2
    assert "--record" in capsys.readouterr().err


def test_pre_encoded_image_message_is_the_same_json() -> None:
    data = bytes(range(256)) * 3
    assert json.loads(fx.image_message_json(data, 1_500_000_123)) == fx.image_message(
        data, 1_500_000_123
    )
