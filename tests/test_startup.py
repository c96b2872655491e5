"""The measurement path imports what it needs only: `stvision extract` never loads plotting,
the renderer, the controller or the cluster client unless asked for them."""

from __future__ import annotations

import subprocess
import sys

import pytest

from stvision.cli import main

PROBE = """
import sys
from stvision.cli import main
code = main(sys.argv[1:])
heavy = ("matplotlib", "stvision.synth", "controller", "distributed", "dask", "foxglove")
loaded = sorted({m.split(".")[0] if not m.startswith("stvision.") else ".".join(m.split(".")[:2])
                 for m in sys.modules if m.startswith(heavy)})
print("LOADED|%d|%s" % (code, ",".join(loaded)))
"""


@pytest.mark.slow
def test_extract_loads_no_plotting_renderer_or_controller(tmp_path) -> None:
    scene = tmp_path / "scene"
    argv = ["synth", "-o", str(scene), "--duration-s", "0.2", "--fps", "60"]
    assert main([*argv, "--resolution", "640x360", "--no-progress"]) == 0
    args = ["extract", str(scene / "video.mkv"), "--camera", str(scene / "camera.yaml")]
    args += ["--targets", str(scene / "targets.yaml"), "-o", str(tmp_path / "r.csv")]
    out = subprocess.run(
        [sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=300
    ).stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("LOADED"))
    _, code, loaded = line.split("|")
    assert code == "0" and loaded == "", loaded
    # --plot asks for plotting: then (and only then) matplotlib is loaded
    out = subprocess.run(
        [sys.executable, "-c", PROBE, *args, "--force", "--plot", str(tmp_path / "r.png")],
        capture_output=True,
        text=True,
        timeout=300,
    ).stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("LOADED"))
    _, code, loaded = line.split("|")
    assert code == "0" and "matplotlib" in loaded.split(",")
