"""MCAP sink and recording helpers: content, crash tolerance (SIGKILL), recover."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from stvision.cli import main
from stvision.recording import (
    JsonDecoderFactory,
    iter_result_rows,
    read_messages,
    read_metadata,
    read_recording,
    recover,
)
from stvision.records import Feedback, Observation, State, nan_state
from stvision.sinks.base import Sink
from stvision.sinks.mcap import STATE_SCHEMA, McapSink, topic_for

NAMES = ["table", "floor1"]


def _feedback(i: int, capture: bool = True) -> tuple[Feedback, dict[str, Observation]]:
    t = 0.01 * i
    states = {
        "table": State(
            i,
            t,
            "table",
            np.sin(t),
            -2.0 * t,
            np.cos(t),
            -2.0,
            -np.sin(t),
            0.0,
            np.arange(6) * 0.1 + i,
            True,
        ),
        "floor1": nan_state(i, t, "floor1") if i % 3 == 0 else State(i, t, "floor1", t, t),
    }
    corners = np.array([[1.0, 2.0], [3.0, 2.0], [3.0, 4.0], [1.0, 4.0]]) + i
    obs = {
        "table": Observation(i, t, "table", 2.0 + i, 3.0, corners_px=corners, quality=50.0),
        "floor1": Observation(i, t, "floor1", float("nan"), float("nan"), valid=False),
    }
    cap = 1_000_000_000 + i * 4_166_667 if capture else 0
    return Feedback(i, i, t, states, cap, cap + 1000 if capture else 0), obs


@pytest.mark.slow
def test_roundtrip_fields_schema_metadata(tmp_path: Path) -> None:
    from jsonschema import validate
    from mcap.reader import make_reader

    p = tmp_path / "a.mcap"
    meta = {"camera": {"image_width": "1280"}, "targets": {"names": "table,floor1"}}
    with McapSink(p, NAMES, metadata=meta) as sink:
        assert isinstance(sink, Sink)
        for i in range(50):
            fb, obs = _feedback(i)
            sink.write(fb, obs if i % 2 else None)
    with open(p, "rb") as f:  # a complete file: the seeking reader and its summary work
        reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])
        summary = reader.get_summary()
        assert summary.statistics.message_count == 100
        topics = sorted(c.topic for c in summary.channels.values())
        assert topics == sorted(topic_for(n) for n in NAMES)
        got = list(reader.iter_decoded_messages())
    assert len(got) == 100
    for schema, channel, message, obj in got:
        assert schema.encoding == "jsonschema"
        validate(obj, json.loads(schema.data))
        i = obj["frame"]
        fb, obs = _feedback(i)
        st = fb.states[obj["target"]]
        # log times on the Unix epoch: the monotonic capture time (kept as a field) plus the
        # offset recorded in the "clock" metadata
        off = sink.mono_to_log_ns
        assert message.log_time == fb.t_capture_ns + off
        assert message.publish_time == fb.t_publish_ns + off
        assert obj["t_capture_ns"] == fb.t_capture_ns
        assert channel.topic == topic_for(obj["target"])
        for k in ("x_mm", "y_mm", "vx_mm_s", "vy_mm_s", "ax_mm_s2", "ay_mm_s2"):
            v = getattr(st, k)
            assert (obj[k] is None) == (not math.isfinite(v))
            if obj[k] is not None:
                assert obj[k] == pytest.approx(v, abs=1e-12)
        assert obj["valid"] == st.valid
        if obj["target"] == "table":
            assert obj["ax_std_mm_s2"] == pytest.approx(0.4 + i)
        if i % 2:  # observations given
            o = obs[obj["target"]]
            assert obj["obs_valid"] == o.valid
            if obj["target"] == "table":
                assert obj["u_px"] == pytest.approx(2.0 + i)
                assert np.allclose(obj["corners_px"], o.corners_px)
            else:
                assert obj["u_px"] is None and obj["corners_px"] is None
        else:
            assert "u_px" not in obj
    md = read_metadata(p)
    assert md["camera"] == {"image_width": "1280"} and "stvision" in md
    assert md["stvision"]["targets"] == "table,floor1"
    assert STATE_SCHEMA["required"][0] == "target"


def test_log_time_falls_back_to_t_s(tmp_path: Path) -> None:
    p = tmp_path / "b.mcap"
    with McapSink(p, NAMES) as sink:
        for i in range(5):
            sink.write(_feedback(i, capture=False)[0])
    times = [(t, m["t_s"]) for _, t, m in read_messages(p)]
    assert len(times) == 10
    for t_ns, t_s in times:
        assert t_ns == round(t_s * 1e9)


def test_result_rows_layout(tmp_path: Path) -> None:
    p = tmp_path / "c.mcap"
    with McapSink(p, NAMES) as sink:
        for i in range(7):
            sink.write(_feedback(i)[0])
    rows = list(iter_result_rows(p))
    assert [(r["frame"], r["target"]) for r in rows] == [(i, n) for i in range(7) for n in NAMES]
    r3 = [r for r in rows if r["frame"] == 3 and r["target"] == "floor1"][0]
    assert r3["valid"] == 0 and math.isnan(r3["x_mm"])


def test_truncation_anywhere_reads_a_prefix(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    with McapSink(full, NAMES, chunk_size=2048) as sink:
        for i in range(300):
            sink.write(*_feedback(i))
    data = full.read_bytes()
    ref = [(m["frame"], m["target"]) for _, _, m in read_messages(full)]
    assert len(ref) == 600
    rng = np.random.default_rng(1)
    cuts = sorted(set(rng.integers(40, len(data), 25).tolist()))
    prev = -1
    for cut in cuts:
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        rec = read_recording(p)  # never raises on damage
        assert not rec.complete
        got = [(m["frame"], m["target"]) for _, _, m in read_messages(p)]
        assert got == ref[: len(got)]  # an exact prefix
        assert len(got) >= prev  # longer cut, never fewer messages
        prev = len(got)
        # a cut close to the end (inside the summary) keeps every message
        if cut > len(data) - 200:
            assert len(got) == 600
    # recovering a cut file gives a complete file that the seeking reader accepts
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: len(data) // 2])
    rep = recover(p, tmp_path / "rec.mcap")
    assert not rep.was_complete and rep.messages > 100
    rec2 = read_recording(tmp_path / "rec.mcap")
    assert rec2.complete and len(rec2.messages) == rep.messages
    assert read_metadata(tmp_path / "rec.mcap")["stvision"]["targets"] == "table,floor1"


_CHILD = textwrap.dedent(
    """
    import sys, numpy as np
    from stvision.records import Feedback, State
    from stvision.sinks.mcap import McapSink
    names = ["a", "b", "c", "d"]
    sink = McapSink(sys.argv[1], names)
    i = 0
    while True:
        st = {n: State(i, i / 240, n, 0.1 * i, 0.2, 1.0, 2.0, 3.0, 4.0, np.full(6, 0.01))
              for n in names}
        sink.write(Feedback(i, i, i / 240, st, 10**9 + i, 10**9 + i + 5))
        print(i, flush=True)
        i += 1
    """
)


@pytest.mark.slow
def test_sigkill_loses_at_most_one_chunk(tmp_path: Path) -> None:
    p = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(p)], stdout=subprocess.PIPE, text=True
    )
    last = -1
    try:
        deadline = time.monotonic() + 300  # a safety net: 1500 frames take ~1 s
        for line in proc.stdout:
            last = int(line)
            if last >= 1500 or time.monotonic() > deadline:
                break
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
    assert last >= 1500
    # the recording in progress is NAME.part; NAME appears only when it is complete
    assert not p.exists()
    p = p.with_name(p.name + ".part")
    # mcap's own non-seeking reader reads the complete chunks
    from mcap.reader import NonSeekingReader

    n_native = 0
    with open(p, "rb") as f:
        try:
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n_native += 1
        except Exception:
            pass  # it raises at the damaged tail, after yielding the complete chunks
    frames = [m["frame"] for _, _, m in read_messages(p)]
    assert n_native == len(frames)
    msg_bytes = len(b'{"target":"a","seq":1500,"frame":1500,"t_s":6.25}') * 6
    per_chunk = 32 * 1024 // msg_bytes + 4
    written = 4 * (last + 1)
    assert len(frames) >= written - 4 * per_chunk, (len(frames), written)
    assert sorted(set(frames)) == list(range(max(frames) + 1))
    # stvision recover (CLI) makes it complete; exit 0
    out = tmp_path / "fixed.mcap"
    assert main(["recover", str(p), "-o", str(out)]) == 0
    rec = read_recording(out)
    assert rec.complete and len(rec.messages) == len(frames)


def test_recover_cli_errors(tmp_path: Path, capsys) -> None:
    assert main(["recover", str(tmp_path / "none.mcap"), "-o", str(tmp_path / "o.mcap")]) == 2
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert main(["recover", str(bad), "-o", str(tmp_path / "o.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("error" in e for e in err)
    good = tmp_path / "g.mcap"
    with McapSink(good, NAMES) as s:
        s.write(_feedback(0)[0])
    assert main(["recover", str(good), "-o", str(good), "--force"]) == 2
    assert read_recording(good).complete  # input untouched
