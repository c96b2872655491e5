"""The estimator on realistic inputs, for :mod:`benchmarks.bench_estimate`.

Three groups of rows, each with its comparison measured in the same run:

End to end from rendered video
    Scenes rendered by :mod:`stvision.synth` (1280x720, 120 fps, a reference tag and three
    moving tags, earthquake-like table motion; cached in ``$STVISION_BENCH_DIR`` or a
    temporary folder): ``clean`` (noise sigma 1.5, uncompressed 8-bit AVI), ``hard``
    (~37 px tags, noise 3, full-interval blur, lighting drift, an occlusion; uncompressed)
    and ``mp4v`` (the renderer's defaults through OpenCV's MPEG-4 part 2 encoder, the
    lossy case of ``stvision synth --codec mp4v``), several seeds each. The installed
    OpenCV has no H.264 writer (its FFmpeg build lacks libx264), so there is no H.264 row.
    Each scene runs :func:`stvision.pipeline.run_offline` with its defaults (what
    ``stvision extract`` writes); the anchor is a 4th-order zero-phase Butterworth
    low-pass at 20 Hz and central differences on the *same run's* measured positions.
    NRMSE of eq. (17) of velocity and acceleration against the renderer's exact truth
    (x, the axis of motion), per seed and the RMS over seeds; ±2 sigma coverage of
    position (offset removed: both are displacements from different first samples),
    velocity and acceleration by the reported standard deviations, over all valid
    samples; the axes that failed their self-checks.
A vibration scene (truth plus white noise, not rendered: a renderer that resolves
    0.01 px is a study of its own)
    100 fps, 10 s: sinusoids at 5 / 20 / 35 / 45 Hz, random vibration of a lightly damped
    mode (damping 2 %) at 12 / 38 Hz, and band-limited random motion 5-50 Hz; RMS
    0.01 / 0.03 / 0.1 px; white tracker noise 0.001 / 0.003 / 0.01 px with its sigma
    given. Share of the signal's standard deviation kept, correlation with the truth,
    and RMS error over the measured positions' (``err/meas``); the Wiener bound of the
    correlation (the best linear smoother knowing both spectra) beside it.
The recorded building video (skipped without the shared datasets)
    ``stvision.pipeline.run_offline`` on the 582 frames (20 frames/s, the targets file in
    ``datasets/``) with its defaults; each dot's default output and measured position
    against an independent darkness-weighted centroid
    (:func:`benchmarks.bench_track.dark_centroids`), per dot the RMS and the largest
    deviation (after its median offset).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

SCENE_KINDS = ("clean", "hard", "mp4v")
_CODEC = {"clean": "raw", "hard": "raw", "mp4v": "mp4v"}
MOVING = ("table", "floor1", "floor2")


def bench_root() -> Path:
    """The cache folder of rendered scenes."""
    root = Path(
        os.environ.get("STVISION_BENCH_DIR")
        or Path(tempfile.gettempdir()) / "stvision-bench-estimate"
    )
    root.mkdir(parents=True, exist_ok=True)
    return root


def scene_spec(kind: str, seed: int, duration_s: float):
    """The :class:`~stvision.synth.scene.SceneSpec` of a scene kind and seed."""
    from stvision.synth.scene import SceneSpec

    if kind == "clean":
        return SceneSpec(duration_s=duration_s, noise_sigma=1.5, seed=seed)
    if kind == "hard":
        return SceneSpec(
            duration_s=duration_s,
            noise_sigma=3.0,
            tag_mm=75.0,
            exposure=1.0,
            gain_drift=0.10,
            occlusions=(("floor1", 0.3 * duration_s, 0.3 * duration_s + 0.4),),
            seed=seed,
        )
    if kind == "mp4v":
        return SceneSpec(duration_s=duration_s, seed=seed)
    raise ValueError(f"unknown scene kind {kind!r}")


def render(kind: str, seed: int, duration_s: float, root: Path | None = None) -> Path:
    """Render a scene once into the cache folder; returns its folder."""
    from stvision.synth.render import VIDEO_NAMES, render_scene

    d = (root or bench_root()) / f"{kind}-s{seed}-{duration_s:g}s"
    if not (d / VIDEO_NAMES[_CODEC[kind]]).exists():
        render_scene(scene_spec(kind, seed, duration_s), d, codec=_CODEC[kind], progress=False)
    return d


# ------------------------------------------------------------------ end to end from video
def butterworth_anchor(z: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Butterworth 20 Hz (4th order, ``filtfilt``), then central differences (the ends
    repeat their neighbours); NaN samples are bridged linearly for the filter."""
    from scipy import signal

    z = np.asarray(z, dtype=float)
    ok = np.isfinite(z)
    k = np.arange(z.size)
    zf = signal.filtfilt(*signal.butter(4, 20.0, fs=fps), np.interp(k, k[ok], z[ok]))
    T = 1.0 / fps
    v = np.empty_like(zf)
    v[1:-1] = (zf[2:] - zf[:-2]) / (2 * T)
    v[0], v[-1] = v[1], v[-2]
    acc = np.empty_like(zf)
    acc[1:-1] = (zf[2:] - 2 * zf[1:-1] + zf[:-2]) / T**2
    acc[0], acc[-1] = acc[1], acc[-2]
    return v, acc


def extract_scene(scene: Path):
    """:func:`stvision.pipeline.run_offline` on the scene's video with its defaults (what
    ``stvision extract`` writes, without the files); returns the result and the time the
    estimator took (s)."""
    from stvision.camera import CameraModel
    from stvision.pipeline import ExtractOptions, run_offline
    from stvision.sources import open_source
    from stvision.targets import load_targets
    from stvision.track import make_tracker

    video = next(
        scene / f"video.{e}" for e in ("avi", "mkv", "mp4") if (scene / f"video.{e}").exists()
    )
    cam = CameraModel.load(scene / "camera.yaml")
    cfg = load_targets(scene / "targets.yaml")
    with open_source(str(video), grey=True) as src:
        res = run_offline(src, make_tracker(cfg, camera=cam), cfg, cam, options=ExtractOptions())
    return res, float(res.timing_s.get("estimate", float("nan")))


def scene_metrics(scene: Path, res) -> dict[str, dict]:
    """Per moving target: NRMSE (%) of ours and the anchor for velocity and acceleration
    (x), and the +-2 sigma hits and counts of position, velocity and acceleration."""
    from stvision.sinks.csv import read_result_csv
    from stvision.stats import nrmse_pct

    truth = read_result_csv(scene / "truth.csv")
    fps = 1.0 / float(np.median(np.diff(res.t_s)))
    out = {}
    for j, name in enumerate(res.names):
        if name not in MOVING:
            continue
        tr = truth[name]
        st = res.state
        ok = st["valid"][:, j] & np.isfinite(st["vx_mm_s"][:, j])
        va, aa = butterworth_anchor(res.measured_mm[:, j, 0], fps)
        x = st["x_mm"][:, j]
        ex = x - tr["x_mm"]
        ex = ex - np.mean(ex[ok])
        errs = (ex, st["vx_mm_s"][:, j] - tr["vx_mm_s"], st["ax_mm_s2"][:, j] - tr["ax_mm_s2"])
        sds = (st["std"][:, j, 0], st["std"][:, j, 2], st["std"][:, j, 4])
        hits = [
            int(np.count_nonzero(np.abs(e[ok]) <= 2 * s[ok]))
            for e, s in zip(errs, sds, strict=True)
        ]
        out[name] = {
            "v": nrmse_pct(tr["vx_mm_s"][ok], st["vx_mm_s"][ok, j]),
            "a": nrmse_pct(tr["ax_mm_s2"][ok], st["ax_mm_s2"][ok, j]),
            "v_anchor": nrmse_pct(tr["vx_mm_s"][ok], va[ok]),
            "a_anchor": nrmse_pct(tr["ax_mm_s2"][ok], aa[ok]),
            "hits": hits,
            "n": int(np.count_nonzero(ok)),
            "valid_share": float(np.mean(st["valid"][:, j])),
        }
    return out
