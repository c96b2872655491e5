"""The estimator on realistic inputs, for :mod:`benchmarks.bench_estimate`.

Three groups of rows, each with its comparison measured in the same run:

End to end from rendered video
    Scenes rendered by :mod:`stvision.synth` (1280x720, 120 fps, a reference tag and three
    moving tags, earthquake-like table motion; cached in ``$STVISION_BENCH_DIR`` or a
    temporary folder): ``clean`` (noise sigma 1.5, uncompressed 8-bit AVI), ``hard``
    (~37 px tags, noise 3, full-interval blur, lighting drift, an occlusion; uncompressed)
    and ``mp4v`` (the renderer's defaults through OpenCV's MPEG-4 part 2 encoder, the
    lossy case of ``stvision synth --codec mp4v``), 3 seeds x 12 s each (``--quick``: 1
    seed x 6 s). The installed OpenCV has no H.264 writer (its FFmpeg build lacks
    libx264), so there is no H.264 row.
    Each scene runs :func:`stvision.pipeline.run_offline` with its defaults (what
    ``stvision extract`` writes); the anchor is a 4th-order zero-phase Butterworth
    low-pass at 20 Hz and central differences on the *same run's* measured positions.
    NRMSE of eq. (17) of velocity and acceleration against the renderer's exact truth
    (x, the axis of motion), per seed and the RMS over seeds; ±2 sigma coverage of
    position (offset removed: both are displacements from different first samples),
    velocity and acceleration by the reported standard deviations, over all valid
    samples; the axes that failed their self-checks. Where the default compensated a
    camera motion (the rendered camera is still), the figures with ``--camera-motion off``
    follow as diagnostics: what the compensation costs.
A vibration scene (truth plus white noise, not rendered: a renderer that resolves
    0.01 px is a study of its own)
    100 fps, 10 s: sinusoids at 5 / 20 / 35 / 45 Hz, random vibration of a lightly damped
    mode (damping 2 %) at 12 / 38 Hz, and band-limited random motion 5-48 Hz; RMS
    0.01 / 0.03 / 0.1 px; white tracker noise 0.001 / 0.003 / 0.01 px with its sigma
    given (``--quick``: RMS 0.01 / 0.1, noise 0.001 / 0.01). Per signal kind, over the
    cases with SNR (RMS / noise) >= 3: the lowest correlation with the truth (the measured
    positions' in that case as the anchor), the lowest share of the signal kept (the
    regression gain of the output on the truth); over all cases the largest RMS error
    over the measured positions'; the oracle Wiener bound of the correlation (the smoother
    knowing the truth's periodogram) beside it.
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


def extract_scene(scene: Path, camera_motion: str = "auto"):
    """:func:`stvision.pipeline.run_offline` on the scene's video with its defaults (what
    ``stvision extract`` writes, without the files; ``camera_motion`` as ``--camera-motion``);
    returns the result and the time the estimator took (s)."""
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
        opts = ExtractOptions(camera_motion=camera_motion)
        res = run_offline(src, make_tracker(cfg, camera=cam), cfg, cam, options=opts)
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


def _rms(a) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float("nan")


def _failed(res) -> list[str]:
    return [k for k, _ in res.failed_axes()]


def e2e_rows(quick: bool) -> list[dict]:
    """Rows of the end-to-end scenes (see module docstring): per scene kind, target and
    quantity the RMS over seeds of ours and the anchor; the coverage per kind."""
    seeds = (1,) if quick else (1, 2, 3)
    duration_s = 6.0 if quick else 12.0
    rows: list[dict] = []
    for kind in SCENE_KINDS:
        per_seed, times, failed, cm_off = [], [], [], []
        for seed in seeds:
            scene = render(kind, seed, duration_s)
            res, t_est = extract_scene(scene)
            per_seed.append(scene_metrics(scene, res))
            times.append(t_est)
            failed += [f"s{seed}:{k}" for k in _failed(res)]
            if res.camera_motion is not None and getattr(res.camera_motion, "active", False):
                # the rendered camera is still: what the compensation costs
                off, _ = extract_scene(scene, camera_motion="off")
                cm_off.append(scene_metrics(scene, off))
        label = f"{kind}, {len(seeds)} seed{'s' if len(seeds) > 1 else ''} x {duration_s:g} s"
        rows += _e2e_quantity_rows(kind, label, per_seed, "")
        if cm_off:
            rows += _e2e_quantity_rows(
                kind, label, cm_off, f"; camera-motion compensation off ({len(cm_off)} seeds)"
            )
        rows.append(_coverage_row(kind, label, per_seed, failed, times))
    return rows


def _e2e_quantity_rows(kind: str, label: str, per_seed: list[dict], note: str) -> list[dict]:
    rows = []
    for name in MOVING:
        for q, qty in (("v", "velocity"), ("a", "acceleration")):
            ours = _rms([m[name][q] for m in per_seed])
            anc = _rms([m[name][f"{q}_anchor"] for m in per_seed])
            lim = 1.0 if name == "table" else 0.7
            target = f"<= {lim:g} x anchor" + (", <= 5 %" if q == "a" else "")
            ok = ours <= lim * anc and (q == "v" or ours <= 5.0)
            if note:
                target, ok = "diagnostic", True
            rows.append(
                {
                    "benchmark": "estimate",
                    "metric": f"video {label}: {name} {qty} NRMSE %{note}",
                    "ours": round(ours, 3),
                    "anchor": round(anc, 3),
                    "ratio": round(ours / anc, 2) if anc > 0 else float("nan"),
                    "per_seed": [round(m[name][q], 3) for m in per_seed],
                    "target": target,
                    "pass": bool(ok),
                }
            )
    return rows


def _coverage_row(kind: str, label: str, per_seed, failed, times) -> dict:
    hits = np.zeros(3)
    n = 0
    for m in per_seed:
        for name in MOVING:
            hits += np.asarray(m[name]["hits"], dtype=float)
            n += m[name]["n"]
    cov = 100 * hits / max(n, 1)
    return {
        "benchmark": "estimate",
        "metric": f"video {label}: +-2 sigma coverage % of position / velocity / acceleration "
        "(moving targets)",
        "ours": " / ".join(f"{c:.1f}" for c in cov),
        "failed_axes": failed,
        "estimate_s": round(float(np.mean(times)), 2),
        "target": "90-99 each",
        "pass": bool(np.all((cov >= 90) & (cov <= 99))),
    }


# ------------------------------------------------------------------ vibration scene
VIB_FPS = 100.0
VIB_DURATION_S = 10.0
VIB_SIGNALS = (
    "sine 5 Hz",
    "sine 20 Hz",
    "sine 35 Hz",
    "sine 45 Hz",
    "mode 12 Hz",
    "mode 38 Hz",
    "random 5-50 Hz",
)


def vibration_signal(kind: str, n: int, fs: float, rng: np.random.Generator) -> np.ndarray:
    """A unit-RMS vibration record of ``n`` samples at ``fs``: a sinusoid (random phase),
    the response of a lightly damped mode (2 %) to white noise, or band-limited random
    motion (white noise through a 4th-order zero-phase Butterworth band-pass 5-48 Hz)."""
    from scipy import signal

    t = np.arange(n) / fs
    if kind.startswith("sine"):
        f = float(kind.split()[1])
        x = np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    elif kind.startswith("mode"):
        f = float(kind.split()[1])
        wT, zeta = 2 * np.pi * f / fs, 0.02
        r = np.exp(-zeta * wT)
        a = [1.0, -2 * r * np.cos(wT * np.sqrt(1 - zeta**2)), r * r]
        x = signal.lfilter([1.0], a, rng.standard_normal(n + 2000))[2000:]
    else:
        sos = signal.butter(4, [5.0, 48.0], btype="bandpass", fs=fs, output="sos")
        x = signal.sosfiltfilt(sos, rng.standard_normal(n + 400))[200:-200]
    x = x - x.mean()
    return x / np.sqrt(np.mean(x * x))


def wiener_corr_bound(x: np.ndarray, sigma: float) -> float:
    """Correlation with the truth of the oracle Wiener smoother that knows the truth's
    periodogram ``P`` (per DFT bin ``H = P / (P + N)``, white noise ``N = sigma^2``):
    ``sqrt(sum P^2 / (P + N) / sum P)``."""
    P = np.abs(np.fft.rfft(x)) ** 2 / x.size
    N = sigma**2
    return float(np.sqrt(np.sum(P * P / (P + N)) / np.sum(P)))


def _vib_case(kind, rms, sig, seed):
    from stvision.estimate import smooth

    rng = np.random.default_rng(seed)
    n = int(VIB_FPS * VIB_DURATION_S)
    t = np.arange(n) / VIB_FPS
    x = rms * vibration_signal(kind, n, VIB_FPS, rng)
    z = x + sig * rng.standard_normal(n)
    r = smooth(t, z, sig, report=False)
    est = np.asarray(r.x_mm, dtype=float)
    ok = np.isfinite(est)
    e, xm = est[ok], x[ok]
    return {
        "corr": float(np.corrcoef(e, xm)[0, 1]),
        "corr_meas": float(np.corrcoef(z[ok], xm)[0, 1]),
        "kept": float(np.dot(e, xm) / np.dot(xm, xm)),  # regression gain on the truth
        "err_ratio": _rms(e - xm) / _rms(z[ok] - xm),
        "bound": wiener_corr_bound(x, sig),
        "passed": bool(np.all(r.checks.passed)) if r.checks is not None else None,
        "fallback": str(r.checks.fallback[0]) if r.checks is not None else "",
    }


def vibration_rows(quick: bool) -> list[dict]:
    """Per signal kind: over the cases of signal RMS x noise with SNR >= 3, the lowest
    correlation with the truth (and the measured positions' there), the lowest share of
    the signal kept, the largest error over the measured positions' (over all cases)."""
    rmss = (0.01, 0.1) if quick else (0.01, 0.03, 0.1)
    sigs = (0.001, 0.01) if quick else (0.001, 0.003, 0.01)
    rows = []
    for i, kind in enumerate(VIB_SIGNALS):
        cases = [
            (rms, sig, _vib_case(kind, rms, sig, 100 * i + 10 * a + b))
            for a, rms in enumerate(rmss)
            for b, sig in enumerate(sigs)
        ]
        good = [c for c in cases if c[0] / c[1] >= 3]
        worst = min(good, key=lambda c: c[2]["corr"])
        corr, kept = worst[2]["corr"], min(c[2]["kept"] for c in good)
        err = max(c[2]["err_ratio"] for c in cases)
        rows.append(
            {
                "benchmark": "estimate",
                "metric": f"vibration {kind} at {VIB_FPS:g} fps: lowest correlation with "
                "truth (SNR >= 3; anchor: measured positions)",
                "ours": round(corr, 4),
                "anchor": round(worst[2]["corr_meas"], 4),
                "wiener": round(worst[2]["bound"], 4),
                "worst_case": f"rms {worst[0]:g}, noise {worst[1]:g}",
                "kept_min": round(kept, 3),
                "err_over_measured_max": round(err, 3),
                "fallbacks": sum(1 for c in cases if c[2]["fallback"]),
                "target": ">= 0.97, kept >= 0.95, err <= measured",
                "pass": bool(corr >= 0.97 and kept >= 0.95 and err <= 1.0),
            }
        )
    return rows


# ------------------------------------------------------------------ recorded building video
def building_dir() -> Path:
    """The recorded building video's folder (``shared/datasets`` beside the repository)."""
    return Path(__file__).resolve().parents[2] / "shared" / "datasets" / "building-model-4storey"


def building_rows(quick: bool) -> list[dict]:
    """Default output and measured positions of each dot against an independent
    darkness-weighted centroid: the worst RMS and the worst single deviation over dots
    (each after its median offset)."""
    import glob

    from benchmarks.bench_track import dark_centroids
    from stvision.pipeline import ExtractOptions, run_offline
    from stvision.sources import open_source
    from stvision.targets import load_targets
    from stvision.track import make_tracker

    video = building_dir()
    if not (video / "frames").is_dir():
        return [
            {
                "benchmark": "estimate",
                "metric": "recorded building video: skipped (no shared datasets)",
                "ours": None,
                "target": "-",
                "pass": True,
            }
        ]
    repo = Path(__file__).resolve().parents[1]
    cfg = load_targets(repo / "datasets" / "building-model-4storey.targets.yaml")
    files = sorted(glob.glob(str(video / "frames" / "*.jpg")))
    with open_source(str(video / "frames"), fps=20.0, grey=True) as src:
        res = run_offline(src, make_tracker(cfg), cfg, None, options=ExtractOptions())
    uv = res.observation_store.view("uv")[: len(files)].astype(float)
    Q = dark_centroids(files[: uv.shape[0]], uv)
    dq = Q - Q[0]
    st = res.state
    out_px = np.stack([st["x_mm"], -st["y_mm"]], axis=-1)  # scale 1 px per unit, y up
    meas_px = res.measured_mm * np.array([1.0, -1.0])
    stats = {}
    for lab, d in (("default", out_px), ("measured", meas_px)):
        e = d - dq
        e = e - np.nanmedian(e, axis=0)
        dev = np.linalg.norm(e, axis=-1)
        rms = np.sqrt(np.nanmean(dev**2, axis=0))
        stats[lab] = (rms, np.nanmax(dev, axis=0))
    names = res.names
    rows = []
    for k, (what, lim) in enumerate((("RMS", 0.2), ("largest", 0.6))):
        ours, meas = stats["default"][k], stats["measured"][k]
        j = int(np.nanargmax(ours))
        rows.append(
            {
                "benchmark": "estimate",
                "metric": f"recorded building video ({len(files)} frames, 20 fps): worst dot "
                f"{what} deviation px from an independent centroid (anchor: measured)",
                "ours": round(float(ours[j]), 3),
                "anchor": round(float(np.nanmax(meas)), 3),
                "worst_dot": names[j],
                "failed_axes": len(_failed(res)),
                "target": f"<= {lim:g}",
                "pass": bool(ours[j] <= lim),
            }
        )
    return rows


def rows(quick: bool = False) -> list[dict]:
    """All rows of this module (see module docstring)."""
    return e2e_rows(quick) + vibration_rows(quick) + building_rows(quick)
