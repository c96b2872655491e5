"""The demo (README's first command) and the accuracy evaluation it prints."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.cli import main
from stvision.evaluate import compare_to_truth, nrmse_pct, read_table
from stvision.records import RESULT_COLUMNS, TRUTH_COLUMNS


def test_nrmse_is_eq17() -> None:
    r = np.array([0.0, 2.0, -4.0, 1.0])
    m = np.array([0.0, 1.0, -4.0, 2.0])
    assert nrmse_pct(r, m) == pytest.approx(100 * np.sqrt(2 / 4) / 4)
    assert np.isnan(nrmse_pct(np.zeros(3), np.ones(3)))


def _write(path, rows, cols) -> None:
    path.write_text(",".join(cols) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")


def test_compare_to_truth_against_known_errors(tmp_path) -> None:
    cols_t, cols_r = list(TRUTH_COLUMNS), list(RESULT_COLUMNS)
    t = np.arange(100) / 100
    x = 10 * np.sin(2 * np.pi * t)
    truth, res = [], []
    for i in range(100):
        truth.append([i, t[i], "ground", 0, 0, 0, 0, 0, 0])
        truth.append([i, t[i], "table", x[i], 0, 1, 0, 2, 0])
        res.append([i, t[i], "ground", 0, 0, "", "", "", "", 1])
        # +0.1 mm error in x on even frames, -0.1 on odd; frame 50 invalid and wildly off
        err = 0.1 if i % 2 == 0 else -0.1
        bad = 99.0 if i == 50 else 0.0
        res.append([i, t[i], "table", x[i] + err + bad, 0.0, "", "", "", "", 0 if i == 50 else 1])
    _write(tmp_path / "truth.csv", truth, cols_t)
    _write(tmp_path / "result.csv", res, cols_r)
    assert set(read_table(tmp_path / "truth.csv")) == {"ground", "table"}
    (acc,) = compare_to_truth(tmp_path / "result.csv", tmp_path / "truth.csv", {"table": 0.5})
    assert acc.target == "table" and acc.frames == 100
    assert acc.valid_share == pytest.approx(0.99)
    assert acc.rms_x_mm == pytest.approx(0.1) and acc.rms_y_mm == pytest.approx(0.0)
    assert acc.rms_px == pytest.approx(0.1 / np.sqrt(2) / 0.5)
    assert np.isnan(acc.nrmse_vel_pct)  # no estimate in the result: not invented


@pytest.mark.slow
def test_demo_runs_end_to_end_and_is_accurate(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    code = main(
        ["demo", "--out", str(out), "--duration-s", "1.5", "--fps", "60", "--sim-duration-s", "3"]
        + ["--calib-views", "6"]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "accuracy of the extraction" in text and "mrac" in text
    # the calibration step ran and was checked against the scene's camera
    assert "calibration against the camera that rendered the views" in text
    assert "effect of the calibration on displacement" in text
    assert (out / "camera.yaml").is_file() and len(
        list((out / "calibration-views").glob("*.png"))
    ) == 6
    # the video's place and size are said before it is written
    assert "the scene's video goes to" in text and "MB" in text
    for f in ("scene/video.mkv", "scene/truth.csv", "result.csv", "result.png", "result.mcap"):
        assert (out / f).is_file(), f
    rows = compare_to_truth(out / "result.csv", out / "scene" / "truth.csv")
    assert {r.target for r in rows} == {"table", "floor1", "floor2"}
    for r in rows:
        assert r.valid_share == 1.0
        assert r.rms_x_mm < 0.2 and r.rms_y_mm < 0.2  # tags ~2 mm/px: well under 0.1 px
