"""Offline extraction benchmark: ``stvision extract`` against the anchor script.

Scenes (rendered by :mod:`stvision.synth` into a cache folder, ``$STVISION_BENCH_DIR`` or
a temporary one): 1280x720, 120 fps, the default oblique distorted camera, a reference tag
and three moving tags (table, floor1, floor2) with an earthquake-like motion.

- ``clean``: ~75 px tags (150 mm), noise sigma 1.5, exposure 0.5 frame.
- ``hard``: ~38 px tags (75 mm), noise sigma 3, exposure 1.0 frame (long blur), lighting
  drift 10 %, floor1 occluded for 0.4 s; ``hard-mp4v``: the same frames mp4v-compressed.
- ``clean-ffv1``: the ``clean`` frames in lossless FFV1 instead of uncompressed AVI.

Containers: ``clean`` and ``hard`` are written as uncompressed 8-bit grey AVI (``Y800``),
the export format of lab high-speed cameras, which decodes at memory speed, so the wall
times compare the processing. FFV1 is lossless too but its range coder decodes 720p with
noise sigma 1.5 at only ~80-100 frames/s on both cores: decoding alone then takes more than
a third of the anchor's wall time, and ``clean-ffv1`` shows that decode-bound case (its
"decode time alone" row).

Anchor (implemented here, run on the same video file): full-frame apriltag detection on
every frame (the binding's defaults: decimate 2, no blur, refine_edges), tag centre = mean of
its four corners, reference-tag pose by ``solvePnP`` (IPPE_SQUARE with the distortion) in
every frame, ray-plane intersection of the centre ray; displacement relative to frame 0.

Ours: ``stvision extract`` through the CLI's entry point in this process (neither side pays
the interpreter's start-up) with the default settings (smoothed positions), serial and with
``--jobs 2`` (the video split into two segments tracked in two processes; files shorter than
2 x 240 frames are not split).

Metrics, over the moving targets and the frames both the method and the truth call valid:
displacement RMS error per axis ``sqrt(mean((ex^2 + ey^2) / 2))`` in mm and in
px-equivalent (divided by the scene's mm per px at each target); wall time; tracking rate
(ours, excluding decode) and the decode rate of the video alone; frames wrongly reported
valid inside the occlusion window.

``python -m benchmarks.bench_extract [--quick]`` prints the table.
"""

from __future__ import annotations

import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SCENES = ("clean", "hard", "hard-mp4v", "clean-ffv1")
_CODECS = {"clean": "raw", "hard": "raw", "hard-mp4v": "mp4v", "clean-ffv1": "ffv1"}


def video_of(scene: Path) -> Path:
    """The scene's video file (``video.avi``, ``.mkv`` or ``.mp4``)."""
    return next(
        scene / f"video.{e}" for e in ("avi", "mkv", "mp4") if (scene / f"video.{e}").exists()
    )


def _spec(name: str, duration_s: float):
    from stvision.synth.scene import SceneSpec

    if name == "clean":
        return SceneSpec(duration_s=duration_s, noise_sigma=1.5, seed=11)
    return SceneSpec(
        duration_s=duration_s,
        noise_sigma=3.0,
        tag_mm=75.0,
        exposure=1.0,
        gain_drift=0.10,
        occlusions=(("floor1", 0.3 * duration_s, 0.3 * duration_s + 0.4),),
        seed=12,
    )


def render(name: str, root: Path, duration_s: float) -> Path:
    """Render scene ``name`` into ``root/<name>-<duration>`` once (cached)."""
    from stvision.synth.render import VIDEO_NAMES, render_scene

    base = name.split("-")[0]
    codec = _CODECS[name]
    d = root / f"{name}-{duration_s:g}s"
    if not (d / VIDEO_NAMES[codec]).exists():
        render_scene(_spec(base, duration_s), d, codec=codec, progress=False)
    return d


# ------------------------------------------------------------------------------ anchor
def anchor(scene: Path) -> dict[str, Any]:
    """The anchor script: full-frame detection, corner means, per-frame solvePnP."""
    import apriltag
    import cv2

    from stvision.camera import CameraModel
    from stvision.geometry import (
        PlaneMapper,
        PlanePose,
        choose_axes,
        order_corners,
        tag_object_points,
    )
    from stvision.targets import load_targets

    t0 = time.perf_counter()
    cam = CameraModel.load(scene / "camera.yaml")
    cfg = load_targets(scene / "targets.yaml")
    ref = cfg.reference
    det = apriltag.apriltag(cfg.family)
    video = video_of(scene)
    cap = cv2.VideoCapture(str(video))
    names = [t.name for t in cfg.moving]
    ids = {t.tag_id: t.name for t in cfg.targets}
    obj = tag_object_points(ref.size_mm)
    rows: list[np.ndarray] = []
    t_det = 0.0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        found = {}
        td = time.perf_counter()
        dets = det.detect(grey)
        t_det += time.perf_counter() - td
        for d in dets:
            if d["id"] in ids:
                found[ids[d["id"]]] = np.asarray(d["lb-rb-rt-lt"], float) - 0.5
        out = np.full((len(names), 2), np.nan)
        if ref.name in found:
            c = order_corners(found[ref.name])
            okp, rv, tv = cv2.solvePnP(obj, c, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if okp:
                R_tag = cv2.Rodrigues(rv)[0]
                tv = tv.ravel()
                pose = PlanePose(R_tag @ choose_axes(R_tag, tv), tv)
                m = PlaneMapper(cam, pose)
                for j, n in enumerate(names):
                    if n in found:
                        out[j] = m.map_px(found[n].mean(axis=0, keepdims=True))[0]
        rows.append(out)
    cap.release()
    xy = np.array(rows)
    valid = np.all(np.isfinite(xy), axis=2)
    first = np.array(
        [
            xy[np.flatnonzero(valid[:, j])[0], j] if valid[:, j].any() else [0, 0]
            for j in range(len(names))
        ]
    )
    return {
        "names": names,
        "xy": xy - first[None],
        "valid": valid,
        "wall_s": time.perf_counter() - t0,
        "frames": len(rows),
        "detect_fps": len(rows) / t_det if t_det else float("nan"),
    }


# ------------------------------------------------------------------------------ ours
def ours(scene: Path, out: Path, jobs: int = 1) -> dict[str, Any]:
    """``stvision extract`` on the scene, in this process like the anchor (so neither pays
    the interpreter's start-up), with ``--jobs`` segments."""
    import contextlib
    import io

    from stvision.cli import main
    from stvision.sinks.csv import read_result_csv

    video = video_of(scene)
    argv = [
        "extract",
        str(video),
        "--camera",
        str(scene / "camera.yaml"),
        "--targets",
        str(scene / "targets.yaml"),
        "-o",
        str(out),
        "--no-reference",
        "--jobs",
        str(jobs),
    ]
    buf = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(buf):
        code = main(argv)
    wall = time.perf_counter() - t0
    if code != 0:
        raise RuntimeError(f"stvision extract failed with exit status {code}")

    class _P:
        stdout = buf.getvalue()

    p = _P()
    m = re.search(r"tracking ([\d.]+) frames/s, decode ([\d.]+) frames/s", p.stdout)
    res = read_result_csv(out)
    names = list(res)
    xy = np.stack([np.column_stack([res[n]["x_mm"], res[n]["y_mm"]]) for n in names], axis=1)
    valid = np.stack([res[n]["valid"] == 1 for n in names], axis=1)
    return {
        "names": names,
        "xy": xy,
        "valid": valid,
        "wall_s": wall,
        "track_fps": float(m.group(1)) if m else float("nan"),
        "frames": xy.shape[0],
    }


def decode_rate(scene: Path) -> float:
    import cv2

    video = video_of(scene)
    cap = cv2.VideoCapture(str(video))
    n = 0
    t0 = time.perf_counter()
    while cap.grab():
        cap.retrieve()
        n += 1
    cap.release()
    return n / (time.perf_counter() - t0)


def errors(scene: Path, r: dict[str, Any]) -> dict[str, float]:
    """RMS per-axis error (mm, px-equivalent) vs truth, and false-valid frames."""
    from stvision.sinks.csv import read_result_csv

    tru = read_result_csv(scene / "truth.csv")
    info = json.loads((scene / "scene.json").read_text())
    occl = info["spec"].get("occlusions", [])
    e2_mm, e2_px, false_valid, share = [], [], 0, []
    for j, n in enumerate(r["names"]):
        t = tru[n]
        N = min(len(t["frame"]), r["xy"].shape[0])
        txy = np.column_stack([t["x_mm"], t["y_mm"]])[:N]
        ok = r["valid"][:N, j]
        share.append(float(np.mean(ok)))
        for name, a, b in occl:
            if name == n:
                inside = (t["time_s"][:N] >= a) & (t["time_s"][:N] <= b)
                false_valid += int(np.count_nonzero(ok & inside))
                ok = ok & ~inside
        e = r["xy"][:N, j][ok] - txy[ok]
        mmpp = float(info["pixel_footprint"][n]["mm_per_px"])
        e2 = np.sum(e**2, axis=1) / 2
        e2_mm.append(e2)
        e2_px.append(e2 / mmpp**2)
    return {
        "rms_mm": float(np.sqrt(np.mean(np.concatenate(e2_mm)))),
        "rms_px": float(np.sqrt(np.mean(np.concatenate(e2_px)))),
        "false_valid": false_valid,
        "valid_share": float(np.min(share)),
    }


def _row(benchmark: str, metric: str, ours: Any, anchor: Any, target: str, passed: Any) -> dict:
    """One row of the benchmark table."""
    return {
        "benchmark": benchmark,
        "metric": metric,
        "ours": ours,
        "anchor": anchor,
        "target": target,
        "pass": passed,
    }


def _scene_rows(
    name: str,
    a: dict[str, Any],
    o: dict[str, Any],
    o2: dict[str, Any],
    dec: float,
    ea: dict[str, float],
    eo: dict[str, float],
) -> list[dict]:
    """The rows of one scene: anchor ``a``, ours serial ``o`` and with 2 jobs ``o2``, the
    decode rate alone, the anchor's and our errors."""
    anchor_fps = a["detect_fps"]  # full-frame detection only, excluding decode
    clean = name == "clean"
    b = f"extract/{name}"
    return [
        _row(
            b,
            "displacement RMS error (mm)",
            eo["rms_mm"],
            ea["rms_mm"],
            "<= anchor",
            eo["rms_mm"] <= ea["rms_mm"],
        ),
        _row(
            b,
            "displacement RMS error (px-equivalent)",
            eo["rms_px"],
            ea["rms_px"],
            "<= 0.01 and <= anchor" if clean else "<= anchor",
            eo["rms_px"] <= ea["rms_px"] and (not clean or eo["rms_px"] <= 0.01),
        ),
        _row(b, "min share of frames valid", eo["valid_share"], ea["valid_share"], "", None),
        _row(
            b,
            "frames valid inside occlusion",
            eo["false_valid"],
            ea["false_valid"],
            "0",
            eo["false_valid"] == 0,
        ),
        _row(
            b,
            "wall time (s)",
            o["wall_s"],
            a["wall_s"],
            "<= anchor / 3",
            o["wall_s"] <= a["wall_s"] / 3,
        ),
        _row(
            b,
            "wall time (s), --jobs 2 (segments in 2 processes)",
            o2["wall_s"],
            a["wall_s"],
            "<= anchor / 3",
            o2["wall_s"] <= a["wall_s"] / 3,
        ),
        # the whole run's tracking, its start-up included (first detections, the reference
        # tag's model fits over 30 frames: ~0.4 s of a 480-frame clip); the steady-state
        # rate and its target: `python -m benchmarks --only track`
        _row(
            b,
            "tracking rate excl. decode, start-up included (frames/s; anchor: detection)",
            o["track_fps"],
            anchor_fps,
            "report (steady state: bench_track)",
            True,
        ),
        _row(b, "decode rate alone (frames/s)", dec, None, "", None),
        _row(
            b,
            "decode time alone (s) against the anchor's wall time",
            a["frames"] / dec,
            a["wall_s"],
            "info (> anchor / 3: decode-bound)",
            None,
        ),
    ]


def run(quick: bool = False) -> list[dict]:
    """Run the benchmark; one row per scene and metric."""
    root = Path(
        os.environ.get("STVISION_BENCH_DIR")
        or Path(tempfile.gettempdir()) / "stvision-bench-extract"
    )
    root.mkdir(parents=True, exist_ok=True)
    duration = 4.0 if quick else 8.0
    rows: list[dict] = []
    for name in SCENES:
        scene = render(name, root, duration)
        a = anchor(scene)
        o = ours(scene, scene / "ours.csv")
        o2 = ours(scene, scene / "ours-jobs2.csv", jobs=2)
        dec = decode_rate(scene)
        rows += _scene_rows(name, a, o, o2, dec, errors(scene, a), errors(scene, o))
    return rows


if __name__ == "__main__":
    from benchmarks.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
