"""`stvision simulate` with specimen files, mismatch factors, feedback kinds and --compare."""

from __future__ import annotations

import json

import pytest

from stvision.cli import main

GOOD = """name: lab-frame
floors:
  - {mass_kg: 120, stiffness_N_m: 2.0e5, damping_ratio: 0.02}
  - {mass_kg: 100, stiffness_N_m: 150e3, damping_ratio: 0.02}
  - {mass_kg: 80, stiffness_N_m: 1E5, damping_ratio: 0.02}
"""


def _first_mode_hz() -> float:
    """The file's frame, built directly (the modes do not depend on the damping)."""
    from controller.specimen import ShearFrame

    return float(ShearFrame((120.0, 100.0, 80.0), (2e5, 150e3, 1e5), (0.0,) * 3).modes_hz()[0])


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_bad_specimen_file_is_one_line_naming_the_field(tmp_path, capsys):
    p = tmp_path / "frame.yaml"
    p.write_text("floors:\n  - {mass_kg: 100, stiffness_N_m: -3, damping_ratio: 0.02}\n")
    code, _, err = _run(["simulate", "--specimen", str(p), "--duration-s", "1"], capsys)
    assert code == 2
    assert "floors[0].stiffness_N_m" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("opt", ["--stiffness-factor", "--damping-factor", "--mass-factor"])
def test_mismatch_factors_are_bounded(opt, capsys):
    for bad in ("0", "-1", "nan", "1e9"):
        code, _, err = _run(["simulate", opt, bad], capsys)
        assert code == 2 and opt in err


@pytest.mark.slow
def test_specimen_file_runs_with_one_state_per_floor(tmp_path, capsys):
    """A three-storey file: the timeseries has the three floors, the MRAC weights three
    floors, and the printed header names the frame and its modes."""
    p = tmp_path / "frame.yaml"
    p.write_text(GOOD)
    out_dir = tmp_path / "run"
    code, out, err = _run(
        [
            "simulate",
            "--specimen",
            str(p),
            "--stiffness-factor",
            "1.5",
            "--duration-s",
            "4",
            "--peak-disp-mm",
            "10",
            "-o",
            str(out_dir),
        ],
        capsys,
    )
    assert code == 0, err
    assert "lab-frame: 3 floor(s)" in out
    header = (out_dir / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert {"a1_mm_s2", "a2_mm_s2", "a3_mm_s2", "w_floor3", "m3_hat_kg"} <= set(header)
    m = json.loads((out_dir / "metrics.json").read_text())
    assert m["stiffness_factor"] == 1.5 and m["specimen"] == "lab-frame"
    # the plant's modes are those of the file's frame with the stiffness x1.5
    assert m["specimen_modes_hz"][0] == pytest.approx(_first_mode_hz() * 1.5**0.5, rel=1e-6)


@pytest.mark.slow
def test_deprecated_noise_option_says_so_in_one_line(capsys):
    code, out, err = _run(
        ["simulate", "--noise", "none", "--duration-s", "2", "--peak-disp-mm", "10"], capsys
    )
    assert code == 0, err
    notes = [ln for ln in err.splitlines() if "deprecated" in ln]
    assert len(notes) == 1 and "--feedback ideal" in notes[0]
    assert "ideal sensors (no noise, no delay)" in out
