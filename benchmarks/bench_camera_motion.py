"""Camera motion compensation: a shaking camera measured with and without it.

Scenes (rendered by :mod:`stvision.synth` into a cache folder, ``$STVISION_BENCH_DIR`` or a
temporary one; uncompressed 8-bit grey AVI): 1280x720, 120 fps, 120 mm tags, noise sigma
1.5, the default oblique distorted camera, table and two floors with an earthquake-like
motion; the camera shakes 0.3 mrad and 0.3 mm RMS per axis (a tripod resonance of 5-15 Hz
plus a slow sway, :mod:`stvision.synth.shake`) or stands still; one reference tag
(``ground``) or three (``ground`` and two more spread over the view, ``--references 2``).

Comparison, measured in the same run on the same video: the same extraction with the
compensation off (``--camera-motion off``), i.e. one plane pose for the whole video (the
method before camera motion compensation). Ours: ``stvision extract`` defaults (the
compensation ``auto``, smoothed positions) through the Python API in this process.

Metrics over each target's valid frames against the renderer's world-coordinate truth:
displacement RMS error per axis ``sqrt(mean((ex^2 + ey^2) / 2))`` (mm, and px-equivalent on
the still scenes); acceleration NRMSE (eq. 17: ``100 RMS(a - a_true) / max|a_true|``, x);
the residual camera motion after compensation (the fixed references' own displacement, which
should be zero, and the estimated camera rotation against the renderer's); wall time of the
extraction with the compensation on against off (the reference tags tracked by translation,
as before); live, the frame-available -> datagram-sent latency at 240 fps with 4 tags and 2
more references, the compensation on against off (``benchmarks/bench_live.py`` style).

``python -m benchmarks.bench_camera_motion [--quick]`` prints the table.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SCENES = ("shake-1ref", "shake-3ref", "still-1ref", "still-3ref")
FLOORS = ("floor1", "floor2")
LIVE_FPS = 240.0
MOVING = ("table", "floor1", "floor2")


def _spec(name: str, duration_s: float):
    from stvision.synth.scene import SceneSpec
    from stvision.synth.shake import ShakeSpec

    shake = ShakeSpec(0.3, 0.3) if name.startswith("shake") else ShakeSpec()
    return SceneSpec(
        duration_s=duration_s,
        tag_mm=120.0,
        noise_sigma=1.5,
        seed=31,
        shake=shake,
        extra_references=2 if name.endswith("3ref") else 0,
    )


def render(name: str, root: Path, duration_s: float) -> Path:
    """Render scene ``name`` into ``root/<name>-<duration>`` once (cached)."""
    from stvision.synth.render import render_scene

    d = root / f"{name}-{duration_s:g}s"
    if not (d / "video.avi").exists():
        render_scene(_spec(name, duration_s), d, codec="raw", progress=False)
    return d


def extract(scene: Path, mode: str, tracker_options: dict | None = None) -> dict[str, Any]:
    """One offline extraction (Python API, this process) and its wall time."""
    from stvision.camera import CameraModel
    from stvision.pipeline import ExtractOptions, run_offline
    from stvision.sources import open_source
    from stvision.targets import load_targets
    from stvision.track import make_tracker

    cam = CameraModel.load(scene / "camera.yaml")
    cfg = load_targets(scene / "targets.yaml")
    t0 = time.perf_counter()
    with open_source(str(scene / "video.avi"), grey=True) as src:
        res = run_offline(
            src,
            make_tracker(cfg, camera=cam, **(tracker_options or {})),
            cfg,
            cam,
            options=ExtractOptions(camera_motion=mode),
            source_name=src.name,
        )
    return {"res": res, "wall_s": time.perf_counter() - t0}


def errors(scene: Path, res: Any) -> dict[str, dict[str, float]]:
    """Per target: displacement RMS (mm, px-equivalent) and acceleration NRMSE (%)."""
    from stvision.sinks.csv import read_result_csv
    from stvision.stats import nrmse_pct

    tru = read_result_csv(scene / "truth.csv")
    info = json.loads((scene / "scene.json").read_text())
    st = res.state
    out = {}
    for j, n in enumerate(res.names):
        t = tru[n]
        N = min(len(t["frame"]), res.n_frames)
        txy = np.column_stack([t["x_mm"], t["y_mm"]])[:N]
        xy = np.column_stack([st["x_mm"][:N, j], st["y_mm"][:N, j]])
        ok = st["valid"][:N, j] & np.isfinite(xy).all(axis=1)
        e = xy[ok] - txy[ok]
        rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1) / 2)))
        a = st["ax_mm_s2"][:N, j]
        oka = ok & np.isfinite(a)
        acc = nrmse_pct(t["ax_mm_s2"][:N][oka], a[oka]) if n in MOVING else float("nan")
        mmpp = float(info["pixel_footprint"][n]["mm_per_px"])
        out[n] = {"rms_mm": rms, "rms_px": rms / mmpp, "acc_nrmse_pct": float(acc)}
    return out


def rotation_error(scene: Path, res: Any) -> tuple[float, float]:
    """RMS error of the estimated camera rotation (mrad, all axes) and the true RMS."""
    meta = res.metadata
    if meta.get("camera_motion_compensated") != "true":
        return float("nan"), float("nan")
    truth = np.loadtxt(scene / "camera_motion.csv", delimiter=",", skiprows=1)[:, 2:5]
    truth = truth - truth[:30].mean(axis=0)
    got = np.array([float(v) for v in meta["camera_motion_rotation_mrad_rms"].split()])
    true_rms = truth.std(axis=0)
    return float(np.sqrt(np.mean((got - true_rms) ** 2))), float(np.sqrt(np.mean(true_rms**2)))


def _row(b: str, metric: str, ours: Any, anchor: Any, target: str, ok: Any) -> dict:
    return {
        "benchmark": b,
        "metric": metric,
        "ours": ours,
        "anchor": anchor,
        "target": target,
        "pass": ok,
    }


def _scene_rows(name: str, on: dict, off: dict, still: dict | None) -> list[dict]:
    b = f"camera-motion/{name}"
    eo, ea = on["err"], off["err"]
    rows = [
        _row(
            b,
            "camera motion (ours)",
            on["res"].metadata.get("camera_motion", ""),
            "",
            "report",
            True,
        )
    ]
    one = name.endswith("1ref")
    for n in MOVING:
        if name.startswith("shake"):
            lim = 0.03 if (n == "table" or not one) else 0.1
            rows.append(
                _row(
                    b,
                    f"{n} displacement RMS (mm)",
                    eo[n]["rms_mm"],
                    ea[n]["rms_mm"],
                    f"<= {lim}",
                    eo[n]["rms_mm"] <= lim,
                )
            )
        else:
            ok = eo[n]["rms_mm"] <= 1.1 * ea[n]["rms_mm"]
            rows.append(
                _row(
                    b,
                    f"{n} displacement RMS (mm), compensation off beside",
                    eo[n]["rms_mm"],
                    ea[n]["rms_mm"],
                    "<= 1.1 x off (unchanged)",
                    ok,
                )
            )
            rows.append(
                _row(
                    b,
                    f"{n} displacement RMS (px-equivalent)",
                    eo[n]["rms_px"],
                    ea[n]["rms_px"],
                    "<= 0.01",
                    eo[n]["rms_px"] <= 0.01,
                )
            )
    for n in MOVING if not one else FLOORS:
        if name.startswith("shake"):
            if one:
                tgt, ok = "<= 5 %", eo[n]["acc_nrmse_pct"] <= 5.0
            else:
                s = still[n]["acc_nrmse_pct"] if still else float("nan")
                tgt, ok = f"<= 2 x still ({2 * s:.3g} %)", eo[n]["acc_nrmse_pct"] <= 2 * s
            rows.append(
                _row(
                    b,
                    f"{n} acceleration NRMSE (%)",
                    eo[n]["acc_nrmse_pct"],
                    ea[n]["acc_nrmse_pct"],
                    tgt,
                    ok,
                )
            )
        else:
            rows.append(
                _row(
                    b,
                    f"{n} acceleration NRMSE (%), compensation off beside",
                    eo[n]["acc_nrmse_pct"],
                    ea[n]["acc_nrmse_pct"],
                    "<= 1.1 x off",
                    eo[n]["acc_nrmse_pct"] <= 1.1 * ea[n]["acc_nrmse_pct"] + 1e-9,
                )
            )
    refs = [n for n in eo if n not in MOVING]
    if name.startswith("shake"):
        res_on = float(np.sqrt(np.mean([eo[n]["rms_mm"] ** 2 for n in refs])))
        res_off = float(np.sqrt(np.mean([ea[n]["rms_mm"] ** 2 for n in refs])))
        rows.append(
            _row(
                b,
                "residual camera motion: fixed references' displacement RMS (mm)",
                res_on,
                res_off,
                "report (0: none left)",
                True,
            )
        )
        err, true = on["rot_err"]
        rows.append(
            _row(
                b,
                "camera rotation RMS, estimate minus renderer's (mrad)",
                err,
                f"true {true:.3g} mrad",
                "report",
                True,
            )
        )
    return rows


def _speed_rows(scene: Path) -> list[dict]:
    """Wall time with the compensation on against off with translation-tracked references
    (the method before it), the better of two runs each."""
    on = min(extract(scene, "auto")["wall_s"] for _ in range(2))
    before = min(
        extract(scene, "off", {"reference_warp": "translation"})["wall_s"] for _ in range(2)
    )
    return [
        _row(
            "camera-motion/speed",
            f"offline extraction wall time (s), {scene.name}",
            on,
            before,
            "<= 1.15 x off",
            on <= 1.15 * before,
        )
    ]


def _live_run(images, cam, cfg, duration_s: float, mode: str) -> Any:
    """One live run (UDP to a loopback socket, no recording); its report."""
    import socket

    from stvision.live import run_live
    from stvision.pipeline.live import live_tracker_options
    from stvision.synth.sources import synthetic_camera
    from stvision.track import make_tracker

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    try:
        return run_live(
            synthetic_camera(images, LIVE_FPS, n_frames=int(duration_s * LIVE_FPS)),
            make_tracker(cfg, camera=cam, refine=False, **live_tracker_options(cfg)),
            cfg,
            cam,
            publish=f"udp://127.0.0.1:{rx.getsockname()[1]}",
            estimator_kwargs={"rate_hz": LIVE_FPS, "bandwidth_hz": LIVE_FPS / 6},
            camera_motion=mode,
        )
    finally:
        rx.close()


def _live_rows(quick: bool) -> list[dict]:
    """Live latency at 240 fps, 4 tags + 2 more references, shaking camera, on vs off."""
    from stvision.synth.shake import ShakeSpec
    from stvision.synth.sources import periodic_synthetic_clip

    cycle = 48 if quick else 120
    duration = 4.0 if quick else 10.0
    images, cam, cfg, _ = periodic_synthetic_clip(
        fps=LIVE_FPS,
        cycle_frames=cycle,
        amplitude_mm=5.0,
        extra_references=2,
        shake=ShakeSpec(0.3, 0.3),
    )
    on, off = (_live_run(images, cam, cfg, duration, m) for m in ("auto", "off"))
    b = "camera-motion/live 720p 4 tags + 2 refs"
    lo, lf = on.latency_ms, off.latency_ms
    return [
        _row(b, "camera motion (ours)", on.camera_motion, "", "report", True),
        _row(
            b,
            "frame available -> datagram sent, median ms (anchor: compensation off)",
            round(lo["median"], 3),
            round(lf["median"], 3),
            "<= 2",
            lo["median"] <= 2.0,
        ),
        _row(
            b,
            "frame available -> datagram sent, p99 ms",
            round(lo["p99"], 3),
            round(lf["p99"], 3),
            "<= 5",
            lo["p99"] <= 5.0,
        ),
        _row(
            b,
            "frames dropped after the start-up",
            on.dropped_frames,
            off.dropped_frames,
            "0",
            on.dropped_frames == 0,
        ),
    ]


def run(quick: bool = False) -> list[dict]:
    """Run the benchmark; one row per scene and metric."""
    root = Path(
        os.environ.get("STVISION_BENCH_DIR")
        or Path(tempfile.gettempdir()) / "stvision-bench-camera-motion"
    )
    root.mkdir(parents=True, exist_ok=True)
    duration = 4.0 if quick else 8.0
    runs: dict[str, dict] = {}
    for name in SCENES:
        scene = render(name, root, duration)
        on, off = extract(scene, "auto"), extract(scene, "off")
        on["err"], off["err"] = errors(scene, on["res"]), errors(scene, off["res"])
        on["rot_err"] = rotation_error(scene, on["res"]) if name.startswith("shake") else None
        runs[name] = {"scene": scene, "on": on, "off": off}
    rows: list[dict] = []
    for name in SCENES:
        still = (
            runs[name.replace("shake", "still")]["on"]["err"] if name.startswith("shake") else None
        )
        rows += _scene_rows(name, runs[name]["on"], runs[name]["off"], still)
    rows += _speed_rows(runs["shake-3ref"]["scene"])
    rows += _live_rows(quick)
    return rows


if __name__ == "__main__":
    from benchmarks.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
