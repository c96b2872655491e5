"""`stvision extract` end to end on a small rendered scene, and its bad-input handling."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
import yaml

from stvision.camera import CameraModel
from stvision.cli import main
from stvision.sinks.csv import read_result_csv


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A 1 s, 30 fps, 480x320 scene from the renderer (reference + 3 moving tags)."""
    from stvision.synth.render import render_scene
    from stvision.synth.scene import SceneSpec

    d = tmp_path_factory.mktemp("scene")
    render_scene(
        SceneSpec(width=480, height=320, fps=30, duration_s=1.0, samples_per_px=2),
        d,
        progress=False,
    )
    return d


def args(scene, out, *extra):
    return [
        "extract",
        str(scene / "video.mkv"),
        "--camera",
        str(scene / "camera.yaml"),
        "--targets",
        str(scene / "targets.yaml"),
        "-o",
        str(out),
        *extra,
    ]


def one_line_error(capsys, code, match):
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "Traceback" not in err and len(err.splitlines()) == 1 and match in err, err
    return err


@pytest.mark.slow
def test_end_to_end_against_truth(scene, tmp_path, capsys):
    from stvision.recording import read_recording

    out = tmp_path / "r.csv"
    code = main(args(scene, out, "--plot", "--mcap", "--std"))
    text = capsys.readouterr().out
    assert code == 0
    assert "tracked 100.00 %" in text and "frames/s" in text
    assert re.search(r"estimator checks: \d of 8 target axes consistent with their data", text)
    res, tru = read_result_csv(out), read_result_csv(scene / "truth.csv")
    assert set(res) == set(tru)  # reference included, like truth.csv
    for name in ("table", "floor1", "floor2"):
        r, t = res[name], tru[name]
        assert np.all(r["frame"] == t["frame"]) and np.all(r["valid"] == 1)
        assert np.abs(t["x_mm"]).max() > 10
        err = np.hypot(r["x_mm"] - t["x_mm"], r["y_mm"] - t["y_mm"])
        assert np.sqrt(np.mean(err**2)) < 1.0  # 30 fps + heavy blur; mm, peak ~30-45 mm
        assert np.corrcoef(r["x_mm"], t["x_mm"])[0, 1] > 0.999
        assert np.isfinite(r["vx_mm_s"]).all()
    assert np.abs(res["ground"]["x_mm"]).max() < 0.3
    assert (tmp_path / "r.png").stat().st_size > 10000
    rec = read_recording(tmp_path / "r.mcap")
    # one message per frame and target (+ the plot-ready positions channel, one per frame)
    per = {}
    for m in rec.messages:
        per[rec.channels[m.channel_id].topic] = per.get(rec.channels[m.channel_id].topic, 0) + 1
    assert rec.complete and sum(n for t, n in per.items() if t.startswith("/stvision/")) == 30 * 4
    assert per["/stvision-view/positions"] == 30
    assert rec.metadata["geometry"]["geometry_mode"] == "reference"
    assert "camera" in rec.metadata and "targets" in rec.metadata
    # the self-checks per target axis, as in the summary
    est = rec.metadata["estimator"]
    assert est["estimated"] == "true"
    assert {f"{n}.{a}" for n in tru for a in "xy"} <= set(est)
    failed = {k for k in est["failed"].split(", ") if k}
    assert failed == set(re.findall(r"FAILED (\S+):", text))
    assert all(json.loads(est[k])["passed"] is (k not in failed) for k in est if "." in k)
    # --std: the standard deviations follow valid
    header = out.read_text().splitlines()[0].split(",")
    assert header[header.index("valid") + 1 :] == [
        "x_std_mm", "y_std_mm", "vx_std_mm_s", "vy_std_mm_s", "ax_std_mm_s2", "ay_std_mm_s2"
    ]  # fmt: skip


@pytest.mark.slow
def test_out_dir_parallel_jobs(scene, tmp_path, capsys):
    vids = []
    for n in ("a", "b"):
        p = tmp_path / f"{n}.mkv"
        shutil.copy(scene / "video.mkv", p)
        vids.append(str(p))
    code = main(
        [
            "extract",
            *vids,
            "--camera",
            str(scene / "camera.yaml"),
            "--targets",
            str(scene / "targets.yaml"),
            "--out-dir",
            str(tmp_path / "out"),
            "--jobs",
            "2",
            "--no-estimate",
            "--no-reference",
        ]
    )
    assert code == 0, capsys.readouterr()
    a = read_result_csv(tmp_path / "out" / "a.csv")
    b = read_result_csv(tmp_path / "out" / "b.csv")
    assert set(a) == {"table", "floor1", "floor2"}
    np.testing.assert_array_equal(a["table"]["x_mm"], b["table"]["x_mm"])
    assert np.all(np.isnan(a["table"]["vx_mm_s"]))  # not estimated: empty, never faked


def test_truncated_video_keeps_frames(scene, tmp_path, capsys, caplog):
    data = (scene / "video.mkv").read_bytes()
    v = tmp_path / "t.mkv"
    v.write_bytes(data[: int(len(data) * 0.6)])
    code = main(
        [
            "extract",
            str(v),
            "--camera",
            str(scene / "camera.yaml"),
            "--targets",
            str(scene / "targets.yaml"),
            "-o",
            str(tmp_path / "r.csv"),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    n = len(read_result_csv(tmp_path / "r.csv")["table"]["frame"])
    assert 5 < n < 30
    assert "last good frame" in out and "last good frame" in caplog.text


def test_bad_inputs(scene, tmp_path, capsys):
    out = tmp_path / "r.csv"
    # missing and unreadable video
    code = main(
        [
            "extract",
            str(tmp_path / "none.mkv"),
            "--camera",
            str(scene / "camera.yaml"),
            "--targets",
            str(scene / "targets.yaml"),
            "-o",
            str(out),
        ]
    )
    one_line_error(capsys, code, "not found")
    junk = tmp_path / "junk.mkv"
    junk.write_bytes(b"\x00junk" * 200)
    code = main(
        [
            "extract",
            str(junk),
            "--camera",
            str(scene / "camera.yaml"),
            "--targets",
            str(scene / "targets.yaml"),
            "-o",
            str(out),
        ]
    )
    one_line_error(capsys, code, "cannot open video")
    # camera resolution differs from the video
    cam = CameraModel.load(scene / "camera.yaml")
    K = cam.K.copy()
    CameraModel(640, 480, K, cam.dist).save(tmp_path / "cam640.yaml")
    code = main(
        [
            "extract",
            str(scene / "video.mkv"),
            "--camera",
            str(tmp_path / "cam640.yaml"),
            "--targets",
            str(scene / "targets.yaml"),
            "-o",
            str(out),
        ]
    )
    one_line_error(capsys, code, "camera file is for 640x480 images")
    # duplicate tag IDs / names
    t = yaml.safe_load((scene / "targets.yaml").read_text())
    dup = dict(t, targets=t["targets"] + [{"name": "floor3", "tag_id": 2, "size_mm": 150}])
    (tmp_path / "dup.yaml").write_text(yaml.safe_dump(dup))
    code = main(args(scene, out)[:4] + ["--targets", str(tmp_path / "dup.yaml"), "-o", str(out)])
    one_line_error(capsys, code, "duplicate tag_id 2")
    # a target never seen: named with its tag ID, the IDs seen listed
    miss = dict(t, targets=t["targets"] + [{"name": "floor9", "tag_id": 9, "size_mm": 150}])
    (tmp_path / "miss.yaml").write_text(yaml.safe_dump(miss))
    code = main(args(scene, out)[:4] + ["--targets", str(tmp_path / "miss.yaml"), "-o", str(out)])
    err = one_line_error(capsys, code, "'floor9' (tag_id 9) never seen")
    assert "IDs seen: 0, 1, 2, 3" in err
    # usage errors
    one_line_error(capsys, main(args(scene, out, "--rest-s", "2:1")), "--rest-s")
    one_line_error(
        capsys,
        main(args(scene, out)[:2] + ["--targets", str(scene / "targets.yaml"), "-o", str(out)]),
        "--camera",
    )
    one_line_error(
        capsys,
        main(
            ["extract", "a.mkv", "b.mkv", "--targets", str(scene / "targets.yaml"), "-o", str(out)]
        ),
        "--out-dir",
    )


def test_ctrl_c_writes_partial_csv_and_valid_mcap(scene, tmp_path, capsys, monkeypatch):
    import stvision.track as track
    from stvision.recording import read_recording

    real = track.make_tracker

    def interrupting(*a, **kw):
        tr = real(*a, **kw)
        inner = tr.track

        def track_(frame):
            if frame.index == 12:
                raise KeyboardInterrupt
            return inner(frame)

        tr.track = track_
        return tr

    monkeypatch.setattr(track, "make_tracker", interrupting)
    out = tmp_path / "r.csv"
    code = main(args(scene, out, "--mcap"))
    assert code == 130
    assert "INTERRUPTED" in capsys.readouterr().out
    assert len(read_result_csv(out)["table"]["frame"]) == 12
    rec = read_recording(tmp_path / "r.mcap")
    states = [m for m in rec.messages if rec.channels[m.channel_id].topic.startswith("/stvision/")]
    assert rec.complete and len(states) == 12 * 4


def test_scale_targets_without_camera(scene, tmp_path, capsys, caplog):
    t = yaml.safe_load((scene / "targets.yaml").read_text())
    items = [dict(x) for x in t["targets"]]
    for x in items:
        x.pop("role", None)
    (tmp_path / "s.yaml").write_text(
        yaml.safe_dump({"family": t["family"], "targets": items, "scale_mm_per_px": 2.0})
    )
    out = tmp_path / "r.csv"
    code = main(
        [
            "extract",
            str(scene / "video.mkv"),
            "--targets",
            str(tmp_path / "s.yaml"),
            "-o",
            str(out),
            "--positions",
            "measured",
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert "distortion ignored" in caplog.text
    res, tru = read_result_csv(out), read_result_csv(scene / "truth.csv")
    # ~2 mm/px in this scene: the scale result follows the motion roughly, x right, y up
    assert np.corrcoef(res["table"]["x_mm"], tru["table"]["x_mm"])[0, 1] > 0.99
