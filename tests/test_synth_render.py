"""End-to-end tests of `stvision synth`: files, contracts, and an independent tag detector."""

from __future__ import annotations

import csv
import json
import logging

import numpy as np
import pytest

from stvision.camera import CameraModel
from stvision.cli import main
from stvision.records import Frame
from stvision.synth.render import TRUTH_COLUMNS, SynthSource, iter_frames, render_scene
from stvision.synth.scene import SceneSpec
from stvision.targets import load_targets

log = logging.getLogger(__name__)
apriltag = pytest.importorskip("apriltag")


def detect(img: np.ndarray) -> dict[int, np.ndarray]:
    """Tag id -> (4, 2) corners in OpenCV's pixel convention (apriltag reports +0.5)."""
    det = apriltag.apriltag("tag36h11", decimate=1.0, blur=0.0, refine_edges=True)
    return {int(d["id"]): np.asarray(d["lb-rb-rt-lt"], float) - 0.5 for d in det.detect(img)}


def match_corners(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Residuals of detected corners to the nearest true corner (order-free)."""
    d = np.linalg.norm(found[:, None, :] - truth[None, :, :], axis=2)
    idx = d.argmin(axis=1)
    assert sorted(idx) == [0, 1, 2, 3]
    return found - truth[idx]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    spec = SceneSpec(
        duration_s=0.5, fps=60.0, seed=11, noise_sigma=1.0, occlusions=(("floor1", 0.2, 0.3),)
    )
    src = SynthSource(spec)
    paths = render_scene(spec, out, source=src, progress=False)
    return spec, src, paths


@pytest.mark.slow
def test_files_and_contracts(rendered):
    spec, src, paths = rendered
    for key in ("video", "truth", "camera", "targets", "scene"):
        assert paths[key].is_file()
    assert paths["video"].name == "video.mkv"
    with paths["truth"].open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0].keys()) == TRUTH_COLUMNS
    names = ["ground", "table", "floor1", "floor2"]
    assert len(rows) == spec.frame_count * len(names)
    assert [r["target"] for r in rows[:4]] == names
    frames = np.array([int(r["frame"]) for r in rows]).reshape(-1, 4)
    assert np.array_equal(frames[:, 0], np.arange(spec.frame_count))
    t = np.array([float(r["time_s"]) for r in rows]).reshape(-1, 4)[:, 0]
    # mid-exposure: i / fps + exposure / (2 fps)
    expect = np.arange(spec.frame_count) / spec.fps + spec.exposure / (2 * spec.fps)
    assert np.allclose(t, expect, atol=1e-9)
    xy = np.array([[float(r["x_mm"]), float(r["y_mm"])] for r in rows]).reshape(-1, 4, 2)
    assert np.all(xy[:, 0] == 0)  # reference at zero
    assert np.all(xy[0] == 0)  # relative to frame 0
    assert np.abs(xy[:, 3, 0]).max() > 0.1  # the top floor moves
    cam = CameraModel.load(paths["camera"])
    assert (cam.width, cam.height) == (spec.width, spec.height)
    assert np.allclose(cam.K, src.scene.camera.K) and np.allclose(cam.dist, spec.dist)
    cfg = load_targets(paths["targets"])
    assert cfg.reference.name == "ground" and cfg.reference.tag_id == 0
    assert [t.name for t in cfg.moving] == ["table", "floor1", "floor2"]
    assert all(t.size_mm == spec.tag_mm for t in cfg.targets)
    info = json.loads(paths["scene"].read_text())
    assert info["frames"] == spec.frame_count
    assert 60 < info["pixel_footprint"]["table"]["tag_edge_px"] < 90


@pytest.mark.slow
def test_video_is_lossless_and_detector_agrees_with_truth_through_files(rendered):
    """Truth + camera.yaml + scene.json reproduce the tags the detector finds in video.mkv."""
    import cv2

    spec, src, paths = rendered
    cam = CameraModel.load(paths["camera"])
    info = json.loads(paths["scene"].read_text())
    rvec = np.array(info["camera_pose"]["rvec"])
    tvec = np.array(info["camera_pose"]["tvec_mm"])
    cfg = load_targets(paths["targets"])
    with paths["truth"].open() as fh:
        rows = list(csv.DictReader(fh))
    cap = cv2.VideoCapture(str(paths["video"]))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == spec.frame_count
    res, seen = [], {}
    for i in range(spec.frame_count):
        ok, img = cap.read()
        assert ok
        grey = img[..., 0] if img.ndim == 3 else img
        if i in (0, 9):  # lossless: identical to the in-memory render
            assert np.array_equal(grey, src.frame(i)[0].image)
        if i % 3:
            continue
        found = detect(np.ascontiguousarray(grey))
        for t in cfg.targets:
            r = next(r for r in rows if int(r["frame"]) == i and r["target"] == t.name)
            c = (
                np.array(info["layout_mm"][t.name])
                + np.array(info["frame0_displacement_mm"][t.name])
                + [float(r["x_mm"]), float(r["y_mm"])]
            )
            h = t.size_mm / 2
            P = np.column_stack([c + np.array([[-h, h], [h, h], [h, -h], [-h, -h]]), np.zeros(4)])
            truth = cam.project_world(P, rvec, tvec)
            t_start = float(r["time_s"]) - spec.exposure_s / 2
            t_end = t_start + spec.exposure_s
            seen[(i, t.name)] = t.tag_id in found
            if t.name == "floor1" and t_end >= 0.2 and t_start <= 0.3:  # exposure overlaps
                if t_start >= 0.2 and t_end <= 0.3:  # wholly inside the occlusion
                    assert t.tag_id not in found, f"occluded {t.name} found in frame {i}"
                continue
            assert t.tag_id in found, f"{t.name} not found in frame {i}"
            res.append(match_corners(found[t.tag_id], truth))
    res = np.concatenate(res)
    rms = float(np.sqrt((res**2).sum(axis=1).mean()))
    log.info("detector corner RMS vs truth (noise 1, motion blur): %.4f px", rms)
    assert rms < 0.1
    assert np.abs(res.mean(axis=0)).max() < 0.05  # no convention offset (0.5 px, order)
    assert not seen[(12, "floor1")] and seen[(0, "floor1")] and seen[(21, "floor1")]


@pytest.mark.slow
def test_detector_accuracy_on_clean_renders():
    spec = SceneSpec(duration_s=1.5, noise_sigma=0.0, gain_drift=0.0, seed=2)
    src = SynthSource(spec)
    ids = dict(spec.targets)
    res = []
    for i in (0, 90, 150):
        frame, _ = src.frame(i)
        found = detect(frame.image)
        t0 = spec.frame_time_s(i)
        for name, tag_id in ids.items():
            truth = src.scene.tag_corners_px(name, src.displacement_mm(name, t0)[0])
            res.append(match_corners(found[tag_id], truth))
    res = np.concatenate(res)
    rms = float(np.sqrt((res**2).sum(axis=1).mean()))
    log.info("detector corner RMS vs truth (clean): %.4f px", rms)
    assert rms < 0.06


@pytest.mark.slow
def test_iter_frames_and_determinism():
    spec = SceneSpec(width=640, height=360, duration_s=0.1, fps=50.0, seed=3)
    a = list(iter_frames(spec))
    b = list(iter_frames(spec))
    assert len(a) == spec.frame_count == 5
    for (fa, ra), (fb, rb) in zip(a, b, strict=True):
        assert isinstance(fa, Frame) and fa.image.dtype == np.uint8
        assert fa.t_s == pytest.approx(spec.frame_time_s(fa.index))
        assert np.array_equal(fa.image, fb.image) and ra == rb
    c = next(iter_frames(spec.with_(seed=4), start=2))
    assert c[0].index == 2 and not np.array_equal(c[0].image, a[2][0].image)


@pytest.mark.slow
def test_cli_synth(tmp_path, capsys):
    motion = tmp_path / "m.csv"
    t = np.arange(0, 1.0, 0.005)
    motion.write_text("time_s,disp_mm\n" + "".join(f"{a:.3f},{5 * np.sin(6 * a):.6f}\n" for a in t))
    out = tmp_path / "out"
    rc = main(
        [
            "synth",
            "--out",
            str(out),
            "--duration-s",
            "0.1",
            "--fps",
            "30",
            "--resolution",
            "640x360",
            "--motion",
            str(motion),
            "--codec",
            "mp4v",
            "--no-progress",
            "--occlude",
            "table:0:0.05",
            "--size-mm",
            "120",
        ]
    )
    assert rc == 0
    assert (out / "video.mp4").is_file() and (out / "truth.csv").is_file()
    with (out / "truth.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["target"] == "table"]
    # truth follows the CSV motion (relative to frame 0), with exact velocity
    ts = np.array([float(r["time_s"]) for r in rows])
    x = np.array([float(r["x_mm"]) for r in rows])
    v = np.array([float(r["vx_mm_s"]) for r in rows])
    assert np.allclose(x, 5 * np.sin(6 * ts) - 5 * np.sin(6 * ts[0]), atol=1e-4)
    assert np.allclose(v, 30 * np.cos(6 * ts), atol=1e-2)
    assert load_targets(out / "targets.yaml").by_name("table").size_mm == 120.0
    for bad in (
        ["--resolution", "12x"],
        ["--occlude", "table:1"],
        ["--occlude", "x:0:1"],
        ["--exposure-fraction", "2"],
        ["--motion", str(tmp_path / "none.csv")],
        ["--fps", "-1"],
        ["--size-mm", "900"],
    ):
        capsys.readouterr()
        try:
            code = main(["synth", "--out", str(tmp_path / "bad"), *bad])
        except SystemExit as exc:  # a number out of range: a usage error of the parser
            code = exc.code
        assert code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err


def test_raw_codec_is_lossless_grey(tmp_path):
    """``codec="raw"``: an uncompressed grey AVI whose decoded frames equal the rendered ones."""
    from stvision.errors import UserError
    from stvision.sources import VideoSource

    spec = SceneSpec(duration_s=0.1, fps=60.0, seed=5, width=320, height=240)
    src = SynthSource(spec)
    paths = render_scene(spec, tmp_path, codec="raw", source=src, progress=False)
    assert paths["video"].name == "video.avi"
    assert paths["video"].stat().st_size >= spec.frame_count * spec.width * spec.height
    decoded = list(VideoSource(paths["video"], grey=True))
    assert len(decoded) == spec.frame_count
    for i, fr in enumerate(decoded):
        assert fr.image.shape == (spec.height, spec.width)
        assert np.array_equal(fr.image, src.frame(i)[0].image)
    with pytest.raises(UserError, match="codec must be one of"):
        render_scene(spec, tmp_path / "x", codec="h264", progress=False)
