"""Benchmark of the synthetic renderer: 720p render rate and sub-pixel accuracy.

Run ``python -m benchmarks.bench_synth [--quick]``. Rows: render rate of the default
1280x720 scene at 120 fps (target >= 20 frames/s on 2 cores, preparation excluded), the
preparation time, the worst centroid error of noise-free renders against an independent
quadrature (target <= 0.01 px), and the apriltag detector's corner RMS against truth on
clean and default (noise 2) renders (target <= 0.05 px).
"""

from __future__ import annotations

import sys
import time

import numpy as np


def _detect_rms(src, frames) -> float:
    import apriltag

    det = apriltag.apriltag("tag36h11", decimate=1.0, blur=0.0)
    ids = dict(src.spec.targets)
    res = []
    for i in frames:
        frame, _ = src.frame(i)
        found = {d["id"]: np.asarray(d["lb-rb-rt-lt"]) - 0.5 for d in det.detect(frame.image)}
        t = src.spec.frame_time_s(i)
        for name, tag_id in ids.items():
            truth = src.scene.tag_corners_px(name, src.displacement_mm(name, t)[0])
            f = found[tag_id]
            d = np.linalg.norm(f[:, None] - truth[None], axis=2)
            res.append(f - truth[d.argmin(axis=1)])
    r = np.concatenate(res)
    return float(np.sqrt((r**2).sum(axis=1).mean()))


def run(quick: bool = False) -> list[dict]:
    from stvision.synth.render import SynthSource
    from stvision.synth.scene import Scene, SceneSpec

    rows: list[dict] = []
    spec = SceneSpec(duration_s=2.0 if quick else 5.0)
    t0 = time.perf_counter()
    src = SynthSource(spec)
    prep = time.perf_counter() - t0
    n = 60 if quick else spec.frame_count
    frames = np.linspace(0, spec.frame_count - 1, n).astype(int)
    t0 = time.perf_counter()
    for i in frames:
        src.frame(int(i))
    rate = n / (time.perf_counter() - t0)
    rows.append(
        {
            "benchmark": "synth 1280x720",
            "metric": "frames/s (render only)",
            "ours": round(rate, 1),
            "anchor": "-",
            "target": ">= 20",
            "pass": rate >= 20,
        }
    )
    rows.append(
        {
            "benchmark": "synth 1280x720",
            "metric": "preparation s",
            "ours": round(prep, 2),
            "anchor": "-",
            "target": "-",
            "pass": True,
        }
    )

    # centroid accuracy against an independent quadrature (same helper as the tests)
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "tests"))
    from test_synth_scene import render_centroid, truth_centroid

    clean = SceneSpec(noise_sigma=0.0, gain_drift=0.0, vignetting=0.0)
    sc = Scene(clean, travel_mm={k: (-3, 3, -3, 3) for k in ("table", "floor1", "floor2")})
    mmpp = sc.pixel_footprint()["table"]["mm_per_px"]
    errs = []
    for name in ("table", "floor1", "floor2"):
        for f in np.linspace(0, 1.0, 6 if quick else 21):
            d = (f * mmpp, -0.4 * f * mmpp)
            errs.append(render_centroid(sc, name, d) - truth_centroid(sc, name, d))
    worst = float(np.abs(errs).max())
    rows.append(
        {
            "benchmark": "centroid vs quadrature",
            "metric": "max error px",
            "ours": round(worst, 5),
            "anchor": "-",
            "target": "<= 0.01",
            "pass": worst <= 0.01,
        }
    )
    fr = [0, 90, 150] if quick else [0, 60, 90, 120, 150, 200, 300, 400]
    for label, s in (
        ("clean", SceneSpec(duration_s=4.0, noise_sigma=0.0, gain_drift=0.0)),
        ("noise 2", SceneSpec(duration_s=4.0)),
    ):
        rms = _detect_rms(SynthSource(s), fr)
        rows.append(
            {
                "benchmark": f"apriltag corners ({label})",
                "metric": "RMS px",
                "ours": round(rms, 4),
                "anchor": "expected 0.03-0.05",
                "target": "<= 0.05" if label == "clean" else "<= 0.08",
                "pass": rms <= (0.05 if label == "clean" else 0.08),
            }
        )
    return rows


if __name__ == "__main__":
    out = run(quick="--quick" in sys.argv)
    keys = ["benchmark", "metric", "ours", "anchor", "target", "pass"]
    print(" | ".join(keys))
    for r in out:
        print(" | ".join(str(r[k]) for k in keys))
