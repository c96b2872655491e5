"""time_s is the mid-exposure time when the exposure is known (the truth's convention), and
the summary says what it is when it is not."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.camera import CameraModel
from stvision.cli import main
from stvision.commands.compare import time_offset_s
from stvision.errors import InputError
from stvision.sources import exposure_shift, open_source


def _cam(**meta) -> CameraModel:
    return CameraModel(64, 48, np.diag([50.0, 50.0, 1.0]), np.zeros(5), meta=meta)


def test_exposure_shift_from_the_camera_file_and_the_option() -> None:
    assert exposure_shift(_cam()).shift_s == 0.0 and exposure_shift(_cam()).exposure_s is None
    assert "not known" in exposure_shift(_cam()).note()
    assert exposure_shift(_cam(exposure_s=0.004)).shift_s == pytest.approx(0.002)
    assert exposure_shift(_cam(exposure_s=0.004, timestamp_at="exposure_end")).shift_s == (
        pytest.approx(-0.002)
    )
    assert exposure_shift(_cam(exposure_s=0.004, timestamp_at="mid_exposure")).shift_s == 0.0
    # the option wins over the file
    s = exposure_shift(_cam(exposure_s=0.004), exposure_ms=10.0)
    assert s.shift_s == pytest.approx(0.005) and "--exposure-ms" in s.note()
    assert exposure_shift(None, exposure_ms=2.0).shift_s == pytest.approx(0.001)
    with pytest.raises(InputError, match="timestamp_at"):
        exposure_shift(_cam(exposure_s=0.004, timestamp_at="sometime"))
    with pytest.raises(InputError, match="exposure-ms"):
        exposure_shift(None, exposure_ms=-1.0)
    with pytest.raises(InputError, match="exposure_s"):
        exposure_shift(_cam(exposure_s="fast"))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("exposure") / "scene"
    argv = [
        "synth",
        "-o",
        str(out),
        "--duration-s",
        "2.05",
        "--fps",
        "240",
        "--exposure-fraction",
        "1.0",
    ]
    assert main(argv + ["--resolution", "640x360", "--no-progress", "--codec", "raw"]) == 0
    return out


@pytest.mark.slow
def test_video_stamps_are_exposure_starts_and_the_shift_makes_them_mid_exposure(scene) -> None:
    """The renderer's video is stamped at i / fps (exposure start); its truth at mid-exposure
    (i / fps + exposure / (2 fps)): 2.083 ms later at 240 frames/s with a full-frame exposure."""
    import csv

    with (scene / "truth.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["target"] == "table"][:10]
    truth_t = np.array([float(r["time_s"]) for r in rows])
    with open_source(scene / "video.avi") as src:
        raw = np.array([fr.t_s for _, fr in zip(range(10), src, strict=False)])
    assert np.allclose(truth_t - raw, 1 / 480, atol=2e-6)  # exposure start vs mid-exposure
    shift = exposure_shift(CameraModel.load(scene / "camera.yaml"))
    assert shift.shift_s == pytest.approx(1 / 480)
    with open_source(scene / "video.avi", t_offset_s=shift.shift_s) as src:
        mid = np.array([fr.t_s for _, fr in zip(range(10), src, strict=False)])
    assert np.allclose(mid, truth_t, atol=2e-6)


@pytest.mark.slow
@pytest.mark.parametrize("jobs", [1, 2])
def test_extracted_time_s_matches_the_truth(scene, tmp_path, capsys, jobs) -> None:
    out = tmp_path / "r.csv"
    argv = ["extract", str(scene / "video.avi"), "--camera", str(scene / "camera.yaml")]
    argv += ["--targets", str(scene / "targets.yaml"), "-o", str(out), "--jobs", str(jobs)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "time_s: mid-exposure = stamps +2.083 ms" in text
    assert abs(time_offset_s(out, scene / "truth.csv")) < 2e-6


@pytest.mark.slow
def test_a_camera_file_without_exposure_keeps_the_stamps_and_says_so(scene, tmp_path, capsys):
    cam = CameraModel.load(scene / "camera.yaml")
    meta = {k: v for k, v in cam.meta.items() if k not in ("exposure_s", "timestamp_at")}
    old = tmp_path / "old-camera.yaml"
    CameraModel(cam.width, cam.height, cam.K, cam.dist, cam.model, meta=meta).save(old)
    out = tmp_path / "r.csv"
    argv = ["extract", str(scene / "video.avi"), "--camera", str(old)]
    assert main(argv + ["--targets", str(scene / "targets.yaml"), "-o", str(out)]) == 0
    assert "taken as mid-exposure (the exposure is not known" in capsys.readouterr().out
    # results users already have do not change: the stamps as before
    assert time_offset_s(out, scene / "truth.csv") == pytest.approx(1 / 480, abs=2e-6)
