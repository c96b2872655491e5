"""State-estimation benchmark on the renderer's motion model.

Truth: the default synthetic scene (:class:`stvision.synth.scene.SceneSpec`, its motion
built by :func:`stvision.synth.render.build_motion`: the seeded table record and the
two-storey shear-frame floors, exact derivatives) sampled at the mid-exposure times of
60 / 120 / 240 fps renders of it. Measured: the x displacement plus white tracker-like
noise (0.02 mm typical, 0.1 mm hard; 0.01 and 0.03 mm at 120 fps in the full run).

Compared, by NRMSE of eq. (17) (RMS(ref - meas) / max|ref|, %):

- anchor: zero-phase 4th-order Butterworth low-pass at 20 Hz (``filtfilt``), then central
  differences (``(z[k+1] - z[k-1]) / 2T`` and ``(z[k+1] - 2 z[k] + z[k-1]) / T^2``);
- ours: :func:`stvision.estimate.smooth` with its defaults (model ``auto``: ``car`` or
  ``cj`` by likelihood, everything fitted from the data, sigma given);
- online: :class:`stvision.estimate.OnlineEstimator` (causal, model from the smoother);
- wiener: the zero-lag Wiener bound from the *true* spectrum (the truth made C2-periodic by
  removing a cubic, its periodogram smoothed over 3 bins; error spectrum
  ``w^2k (|1-H|^2 S + H^2 N)`` with ``H = S / (S + N)``): what the best linear
  time-invariant smoother knowing the truth's spectrum achieves. A target below it is out
  of reach of any such estimator;
- oracle TF (info rows): a zero-lag Wiener filter in the short-time Fourier domain with
  the *true local* spectrum: the truth and the measurement made periodic as for ``wiener``
  (the same cubic removed from both), differentiated spectrally to the quantity's order
  (which whitens the f^-4.. spectra, so the window's leakage from the strong low
  frequencies does not mask the crossover band), cut into circular Hann frames with 75 %
  overlap; per bin ``G = |X|^2 / (|X|^2 + E|N|^2)`` (``X`` the truth's frame spectrum,
  ``E|N|^2`` the exact expected noise power of that bin), applied to the measurement's
  frame spectrum, weighted overlap-add, NRMSE against the truth in the time domain. The
  lowest over frame lengths 0.5 / 0.75 / 1 / 1.5 s is reported (and which). An ideal
  time-varying mask that no estimator from the data can beat in practice: a target below
  it is out of reach of a local-spectrum (Wiener-type) smoother. For the table the
  error's split over 0-12 / 12-25 / > 25 Hz (our smoother's and the oracle's) is
  reported too;
- fusion: :func:`stvision.estimate.fuse` with a simulated 1 kHz accelerometer
  (100 ug/sqrt(Hz), 0.02 g bias, 0.5 mm/s^2/sqrt(s) drift, 7.3 ms clock offset estimated).

The 120 fps accuracy rows (the targets: ours at most half the anchor's NRMSE) are
evaluated over several noise seeds (:func:`seed_rows`: 8 quick, 10 full; each figure the
RMS over the seeds of the per-seed NRMSE, ``k/N seeds`` in the target text = on how many
seeds ours <= anchor/2; ``pass`` = RMS ours <= RMS anchor / 2): one draw moves a figure
by several percent, enough to flip a verdict near the target. The other rows use one
draw and say so ("seed 1").

Realistic inputs (:mod:`benchmarks.estimate_cases`, listed last): end to end from rendered
video (clean, hard and mp4v-compressed scenes, the Butterworth anchor on the same run's
measured positions), a vibration scene of small high-frequency motion (the measured
positions as anchor) and the recorded building video against independent dot centroids
(skipped without the shared datasets).

``python -m benchmarks.bench_estimate [--quick] [--seeds N] [--cases]`` prints the table
(``--cases``: the realistic inputs only).
"""

from __future__ import annotations

import sys
import time

import numpy as np

SIGNALS = ("table", "floor1", "floor2")


def scene_truth(fps_list=(60, 120, 240), fine_hz: float = 4000.0):
    """Truth of the default scene: per fps ``(t, {name: (x, v, a)})`` and a dense grid."""
    from stvision.synth.render import build_motion
    from stvision.synth.scene import SceneSpec

    base = SceneSpec()
    motion = build_motion(base)
    out = {}
    for fps in fps_list:
        spec = base.with_(fps=float(fps))
        t = np.asarray(spec.frame_time_s(np.arange(spec.frame_count)), dtype=float)
        out[fps] = (t, _kin(motion, t))
    tf = np.arange(0.0, base.duration_s, 1.0 / fine_hz)
    return out, (tf, _kin(motion, tf))


def _kin(motion, t):
    res = {}
    for name in SIGNALS:
        k = motion.kinematics(name, t)
        res[name] = (k.pos_mm[:, 0] - k.pos_mm[0, 0], k.vel_mm_s[:, 0], k.acc_mm_s2[:, 0])
    return res


def nrmse(ref, meas) -> float:
    """Eq. (17) in percent."""
    ref = np.asarray(ref)
    return float(100 * np.sqrt(np.mean((ref - meas) ** 2)) / np.max(np.abs(ref)))


def wiener_bound(t, x, v, a, sigma_mm: float, order: int, smooth_bins: int = 3) -> float:
    """RMS error of the zero-lag Wiener estimate of the ``order``-th derivative (see above)."""
    n = x.size
    T = float(t[1] - t[0])
    p, _ = _periodize(t, x, v, a)  # without the cubic of its jumps across the wrap
    X = np.fft.rfft(p)
    f = np.fft.rfftfreq(n, T)
    N = sigma_mm**2 * n
    S = np.abs(X) ** 2
    Ss = np.convolve(S, np.ones(smooth_bins) / smooth_bins, mode="same")
    H = Ss / (Ss + N)
    err = (2 * np.pi * f) ** (2 * order) * ((1 - H) ** 2 * S + H**2 * N)
    w = np.full(f.size, 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    return float(np.sqrt(np.sum(w * err)) / n)


ORACLE_FRAMES_S = (0.5, 0.75, 1.0, 1.5)
"""Frame lengths (s) tried by :func:`oracle_tf_bound` (the lowest error is reported)."""
BANDS_HZ = (12.0, 25.0)
"""Band edges of the error split (Hz): 0-12, 12-25, above 25."""


def _periodize(t, x, v, a):
    """The truth minus the cubic that makes it C2-periodic, and that cubic's 3 derivatives."""
    n = x.size
    T = float(t[1] - t[0])
    L = n * T
    j0 = x[-1] + v[-1] * T + 0.5 * a[-1] * T * T - x[0]
    j1 = v[-1] + a[-1] * T - v[0]
    j2 = a[-1] - a[0]
    g = j2 * L * L / 6
    b = (j1 * L - 3 * g) / 2
    c1 = j0 - b - g
    u = (t - t[0]) / L
    cub = c1 * u + b * u * u + g * u**3
    dcub = (c1 + 2 * b * u + 3 * g * u * u) / L
    ddcub = (2 * b + 6 * g * u) / L**2
    return x - cub, (cub, dcub, ddcub)


def _spectral_diff(y: np.ndarray, T: float, k: int) -> np.ndarray:
    """``k``-th derivative of the periodic sequence ``y`` (sampling step ``T``)."""
    n = y.size
    f = np.fft.rfftfreq(n, T)
    Y = np.fft.rfft(y) * (2j * np.pi * f) ** k
    if n % 2 == 0 and k % 2 == 1:
        Y[-1] = 0.0  # the Nyquist bin of an odd derivative is not real
    return np.fft.irfft(Y, n)


def _frame_noise(n: int, T: float, sigma_mm: float, k: int, win: np.ndarray) -> np.ndarray:
    """Exact expected ``|STFT|^2`` per bin of the ``k``-th (spectral) derivative of white
    noise of std ``sigma_mm`` on a circular record of ``n`` samples, window ``win``."""
    f = np.fft.rfftfreq(n, T)
    psd = sigma_mm**2 * (2 * np.pi * f) ** (2 * k)
    if n % 2 == 0 and k % 2 == 1:
        psd[-1] = 0.0
    c = np.fft.irfft(psd, n)  # circular autocovariance
    L = win.size
    lags = np.arange(-(L - 1), L)
    cw = np.correlate(win, win, "full")
    j = np.arange(L // 2 + 1)
    E = np.cos(2 * np.pi * j[:, None] * lags[None, :] / L)
    return E @ (c[lags % n] * cw)


def oracle_tf_estimate(t, x, v, a, z, sigma_mm: float, order: int, frame_s: float):
    """The oracle time-varying Wiener estimate of the ``order``-th derivative (see above)."""
    T = float(t[1] - t[0])
    n = x.size
    p, cubs = _periodize(t, x, v, a)
    pk = _spectral_diff(p, T, order)
    zk = _spectral_diff(z - cubs[0], T, order)
    L = max(8, 4 * int(round(frame_s / T / 4)))
    hop = L // 4
    win = np.hanning(L + 1)[:-1]  # periodic Hann
    idx = (np.arange(0, n, hop)[:, None] + np.arange(L)[None, :]) % n
    S = np.abs(np.fft.rfft(pk[idx] * win, axis=1)) ** 2
    N = _frame_noise(n, T, sigma_mm, order, win)
    G = S / (S + N[None, :])
    y = np.fft.irfft(G * np.fft.rfft(zk[idx] * win, axis=1), L, axis=1) * win
    out = np.zeros(n)
    nrm = np.zeros(n)
    np.add.at(out, idx, y)
    np.add.at(nrm, idx, np.broadcast_to(win**2, idx.shape))
    return out / nrm + cubs[order]


def oracle_tf_bound(t, x, v, a, z, sigma_mm: float, order: int):
    """``(nrmse %, frame_s, estimate)`` of the best oracle frame length."""
    ref = (x, v, a)[order]
    best = None
    for fr in ORACLE_FRAMES_S:
        est = oracle_tf_estimate(t, x, v, a, z, sigma_mm, order, fr)
        e = nrmse(ref, est)
        if best is None or e < best[0]:
            best = (e, fr, est)
    return best


def band_split(err: np.ndarray, T: float, edges=BANDS_HZ) -> list[float]:
    """Fractions of the error's energy (DFT, Parseval) in the bands cut at ``edges`` Hz."""
    n = err.size
    f = np.fft.rfftfreq(n, T)
    w = np.full(f.size, 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    E = w * np.abs(np.fft.rfft(err)) ** 2
    lims = [0.0, *edges, np.inf]
    return [
        float(np.sum(E[(f >= lo) & (f < hi)]) / np.sum(E))
        for lo, hi in zip(lims[:-1], lims[1:], strict=True)
    ]


def anchor(z: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Butterworth 20 Hz (4th order, filtfilt) then central differences."""
    from scipy import signal

    b, a = signal.butter(4, 20.0, fs=fps)
    zf = signal.filtfilt(b, a, z)
    T = 1.0 / fps
    v = np.empty_like(zf)
    v[1:-1] = (zf[2:] - zf[:-2]) / (2 * T)
    v[0], v[-1] = v[1], v[-2]
    acc = np.empty_like(zf)
    acc[1:-1] = (zf[2:] - 2 * zf[1:-1] + zf[:-2]) / T**2
    acc[0], acc[-1] = acc[1], acc[-2]
    return v, acc


def online(t, z, res, lag_frames: int = 0, passes: int = 3) -> tuple[np.ndarray, np.ndarray, float]:
    """Causal (or fixed-lag) estimates with the smoother's model, aligned to ``t``.

    Also times update + predict per frame in steady state (after 100 frames, so the
    one-off discretisations are excluded; best of ``passes`` passes, the machine is shared;
    the prediction horizon varies per frame like a wall-clock latency).
    """
    from stvision.estimate import OnlineEstimator
    from stvision.records import PlanePoint

    cov = np.eye(2) * float(np.nanmedian(res.sigma_mm)) ** 2
    pts = [PlanePoint(i, float(t[i]), "x", float(z[i]), 0.0, cov) for i in range(t.size)]
    horizon = 0.008 + 0.002 * np.random.default_rng(0).random(t.size)
    v = np.full(t.size, np.nan)
    a = np.full(t.size, np.nan)
    best = np.inf
    for _ in range(passes):
        est = OnlineEstimator.from_result(res, "x", lag_frames=lag_frames)
        for i, p in enumerate(pts):
            if i == 100:
                t0 = time.perf_counter()
            s = est.update(p)
            est.predict(p.t_s + horizon[i])
            j = i - lag_frames  # the lagged output refers to sample j
            if j >= 0:
                v[j] = s.vx_mm_s
                a[j] = s.ax_mm_s2
        best = min(best, (time.perf_counter() - t0) / (t.size - 100) * 1e6)
    return v, a, best


SEEDS_QUICK = 8
"""Noise seeds of the multi-seed 120 fps accuracy rows in the quick run."""
SEEDS_FULL = 10
"""Noise seeds of the multi-seed 120 fps accuracy rows in the full run."""
SEED0 = 101
"""First noise seed of the multi-seed rows (seeds ``SEED0 .. SEED0 + N - 1``; the quick
run's seeds are the first ones of the full run's)."""


def _models(names: list[str]) -> str:
    """``"car"`` if all the same, else ``"car 3, cj 1"``."""
    u, c = np.unique(names, return_counts=True)
    return str(u[0]) if u.size == 1 else ", ".join(f"{m} {k}" for m, k in zip(u, c, strict=True))


def seed_rows(truth, noises=(0.02, 0.1), n_seeds: int = SEEDS_QUICK, fps: int = 120) -> list[dict]:
    """The ``fps`` accuracy rows over ``n_seeds`` noise draws (the benchmark's primary rows).

    Per noise level, signal and seed the measurement is ``x + sigma * N(0, 1)`` drawn from
    ``np.random.default_rng((seed, round(1e4 * sigma), signal index))`` (independent draws,
    the same in the quick and the full run), seeds ``SEED0 ..``. Per seed, ours (smoother),
    online, anchor and the oracle TF bound are computed as in :func:`run`; each figure
    reported is the **RMS over the seeds of the per-seed NRMSE** (the same as the NRMSE of
    all seeds' errors pooled, since the truth, and so the normaliser, is common). The Wiener
    bound depends on the truth and sigma only (not on the draw): one value. ``passes`` = on
    how many seeds ``ours <= anchor / 2`` (that seed's anchor). ``pass`` = ``ours_rms <=
    anchor_rms / 2`` (and ``<= 5`` for the acceleration). ``ratio_range`` = min-max over the
    seeds of ``anchor / ours``.
    """
    from stvision.estimate import smooth

    rows: list[dict] = []
    if fps not in truth or n_seeds < 1:
        return rows
    t, tr = truth[fps]
    seeds = list(range(SEED0, SEED0 + n_seeds))
    for sig in noises:
        for i_name, name in enumerate(SIGNALS):
            x, vx, ax = tr[name]
            t0 = time.perf_counter()
            # per quantity (velocity, acceleration): per seed (ours, online, anchor, oracle)
            e = np.zeros((2, n_seeds, 4))
            frames = np.zeros((2, n_seeds))
            models = []
            bw = []
            for j, seed in enumerate(seeds):
                rng = np.random.default_rng((seed, round(sig * 1e4), i_name))
                z = x + sig * rng.standard_normal(t.size)
                va, aa = anchor(z, fps)
                res = smooth(t, z, sig)
                vo, ao, _ = online(t, z, res, passes=1)
                models.append(res.model)
                bw.append(float(np.median(res.bandwidth_hz)))
                for k, (ref, ours, anc, onl) in enumerate(
                    ((vx, res.v_mm_s, va, vo), (ax, res.a_mm_s2, aa, ao))
                ):
                    ob, fr, _ = oracle_tf_bound(t, x, vx, ax, z, sig, k + 1)
                    e[k, j] = (nrmse(ref, ours), nrmse(ref, onl), nrmse(ref, anc), ob)
                    frames[k, j] = fr
            eval_s = time.perf_counter() - t0
            for k, (qty, ref) in enumerate((("velocity", vx), ("acceleration", ax))):
                o, on, an, ob = np.sqrt(np.mean(e[k] ** 2, axis=0))
                wb = 100 * wiener_bound(t, x, vx, ax, sig, k + 1) / np.max(np.abs(ref))
                k_pass = int(np.sum(e[k, :, 0] <= e[k, :, 2] / 2))
                ratios = e[k, :, 2] / e[k, :, 0]
                target = "<= anchor/2"
                ok = o <= an / 2
                if qty == "acceleration":
                    target += ", <= 5"
                    ok = ok and o <= 5.0
                fr_u, fr_c = np.unique(frames[k], return_counts=True)
                rows.append(
                    {
                        "benchmark": "estimate",
                        "metric": f"{qty} NRMSE % ({name} {fps} fps, noise {sig} mm; "
                        f"RMS of {n_seeds} seeds)",
                        "signal": name,
                        "noise_mm": sig,
                        "quantity": qty,
                        "ours": round(float(o), 3),
                        "online": round(float(on), 3),
                        "anchor": round(float(an), 3),
                        "anchor_half": round(float(an) / 2, 3),
                        "wiener": round(float(wb), 3),
                        "oracle": round(float(ob), 3),
                        "passes": f"{k_pass}/{n_seeds}",
                        "ratio": round(float(an / o), 2),
                        "ratio_range": f"{ratios.min():.2f}-{ratios.max():.2f}",
                        "ours_per_seed": [round(float(v), 3) for v in e[k, :, 0]],
                        "anchor_per_seed": [round(float(v), 3) for v in e[k, :, 2]],
                        "oracle_frame_s": float(fr_u[np.argmax(fr_c)]),
                        "seeds": seeds,
                        "model": _models(models),
                        "bandwidth_hz": round(float(np.median(bw)), 1),
                        "eval_s": round(eval_s, 1),
                        "target": f"{target}; {k_pass}/{n_seeds} seeds",
                        "reachable": bool(wb <= an / 2),
                        "reachable_oracle": bool(ob <= an / 2),
                        "pass": bool(ok),
                    }
                )
    return rows


def lag_rows(truth, rng) -> list[dict]:
    """Online acceleration accuracy vs fixed lag (0, 1, 2, 4 frames) at 240 fps."""
    from stvision.estimate import smooth

    rows = []
    if 240 not in truth:
        return rows
    t, tr = truth[240]
    for sig in (0.02, 0.1):
        for name in SIGNALS:
            x, vx, ax = tr[name]
            z = x + sig * rng.standard_normal(t.size)
            res = smooth(t, z, sig)
            full = nrmse(ax, res.a_mm_s2)
            for lag in (0, 1, 2, 4):
                _, ao, per_us = online(t, z, res, lag)
                ok = slice(0, t.size - lag)
                rows.append(
                    {
                        "benchmark": "estimate",
                        "metric": f"online acceleration NRMSE % ({name} 240 fps, noise {sig} mm, "
                        f"lag {lag} frames = {1e3 * lag / 240:.1f} ms)",
                        "ours": round(nrmse(ax[ok], ao[ok]), 3),
                        "smoother": round(full, 3),
                        "us_per_step": round(per_us, 1),
                        "model": res.model,
                        "target": "report",
                        "pass": True,
                    }
                )
    return rows


def length_rows(lengths=(1000, 10000, 100000), fps: float = 120.0) -> list[dict]:
    """Smoother time per target (both axes, defaults) vs record length.

    Truth: floor 1 of the default scene's motion model (x moving, y still), lengthened to
    ``N / fps`` seconds, plus 0.02 mm white noise; sigma given (relative weights).
    """
    from stvision.estimate import smooth
    from stvision.synth.render import build_motion
    from stvision.synth.scene import SceneSpec

    rows = []
    for n in lengths:
        spec = SceneSpec().with_(fps=fps, duration_s=n / fps)
        motion = build_motion(spec)
        t = np.arange(n) / fps
        k = motion.kinematics("floor1", t)
        z = k.pos_mm[:, :2] - k.pos_mm[0, :2]
        z = z + 0.02 * np.random.default_rng(n).standard_normal(z.shape)
        t0 = time.perf_counter()
        res = smooth(t, z, 0.02)
        dt_s = time.perf_counter() - t0
        # stated target: <= 0.1 s at a few hundred samples, <= 5 s at 432 000; in between
        # (and beyond) the budget grows linearly from 0.1 s at 500 samples
        limit = 0.1 if n <= 500 else max(0.1, 5.0 * n / 432000)
        rows.append(
            {
                "benchmark": "estimate",
                "metric": f"smoother time per target, s ({n} samples at {fps:g} fps, 2 axes)",
                "ours": round(dt_s, 3),
                "model": res.model,
                "target": f"<= {limit:.3g} s",
                "pass": bool(dt_s <= limit),
            }
        )
    return rows


def _band_row(qty: str, case: str, err_ours, err_oracle, t) -> dict:
    """Info row: the error's energy split 0-12 / 12-25 / > 25 Hz, smoother and oracle."""
    T = float(t[1] - t[0])
    return {
        "benchmark": "estimate",
        "metric": f"{qty} error share 0-12/12-25/>25 Hz ({case}): smoother, oracle",
        "ours": "/".join(f"{b:.2f}" for b in band_split(err_ours, T)),
        "oracle": "/".join(f"{b:.2f}" for b in band_split(err_oracle, T)),
        "target": "info",
        "pass": True,
    }


def run(quick: bool = False, n_seeds: int | None = None, cases_only: bool = False) -> list[dict]:
    """Run the benchmark; rows per (fps, noise, signal, quantity) and for fusion and speed.

    The 120 fps accuracy rows are the multi-seed ones of :func:`seed_rows` (``n_seeds``
    draws, default :data:`SEEDS_QUICK` / :data:`SEEDS_FULL`), listed first. The other rows
    use one noise draw (the stream of ``default_rng(1)``, marked "seed 1"): the 60 / 240 fps
    accuracy rows of the full run, the table's error band split, the fusion, the lag and the
    speed rows. The seed-1 figures of the 120 fps cases are kept in the multi-seed rows
    (``ours_seed1``, ``anchor_seed1``; not printed) for comparison with earlier runs.
    """
    from benchmarks import estimate_cases
    from stvision.estimate import fuse, smooth
    from stvision.synth.accelerometer import simulate_accelerometer

    if cases_only:
        return estimate_cases.rows(quick)

    fps_list = (120, 240) if quick else (60, 120, 240)
    truth, (tf, fine) = scene_truth(fps_list)
    rng = np.random.default_rng(1)
    rows: list[dict] = []
    speeds = []
    cases = [(fps, s) for fps in fps_list for s in (0.02, 0.1) if not (quick and fps == 240)]
    if not quick:
        cases += [(120, 0.01), (120, 0.03)]
    seed_noises = tuple(sorted(s for fps, s in cases if fps == 120))
    seed1: dict[tuple, tuple[float, float]] = {}  # (noise, signal, quantity): (ours, anchor)
    vision_cache = {}
    for fps, sig in cases:
        multi = fps == 120 and sig in seed_noises  # covered by the multi-seed rows
        t, tr = truth[fps]
        for name in SIGNALS:
            x, vx, ax = tr[name]
            z = x + sig * rng.standard_normal(t.size)
            va, aa = anchor(z, fps)
            t0 = time.perf_counter()
            res = smooth(t, z, sig)
            dt_s = time.perf_counter() - t0
            vo, ao, per_us = online(t, z, res)
            speeds.append(per_us)
            if fps == 120 and sig == 0.02:
                vision_cache[name] = (t, z, res)
            case = f"{name} {fps} fps, noise {sig} mm; seed 1"
            for k, (qty, ref, ours, anc, onl) in enumerate(
                (
                    ("velocity", vx, res.v_mm_s, va, vo),
                    ("acceleration", ax, res.a_mm_s2, aa, ao),
                ),
                start=1,
            ):
                o, an, on = nrmse(ref, ours), nrmse(ref, anc), nrmse(ref, onl)
                if multi:
                    seed1[(sig, name, qty)] = (round(o, 3), round(an, 3))
                    if name == "table":
                        _, _, oe = oracle_tf_bound(t, x, vx, ax, z, sig, k)
                        rows.append(_band_row(qty, case, ours - ref, oe - ref, t))
                    continue
                wb = 100 * wiener_bound(t, x, vx, ax, sig, k) / np.max(np.abs(ref))
                target = "<= anchor/2"
                ok = o <= an / 2
                if qty == "acceleration" and fps == 120:
                    target += ", <= 5"
                    ok = ok and o <= 5.0
                rows.append(
                    {
                        "benchmark": "estimate",
                        "metric": f"{qty} NRMSE % ({case})",
                        "ours": round(o, 3),
                        "anchor": round(an, 3),
                        "online": round(on, 3),
                        "wiener": round(wb, 3),
                        "ratio": round(an / o, 2),
                        "model": res.model,
                        "bandwidth_hz": round(float(res.bandwidth_hz), 1),
                        "smooth_s": round(dt_s, 2),
                        "target": target,
                        "reachable": bool(wb <= an / 2),
                        "pass": bool(ok),
                    }
                )
                ob, fr, oe = oracle_tf_bound(t, x, vx, ax, z, sig, k)
                info = {
                    "benchmark": "estimate",
                    "metric": f"{qty} NRMSE % vs the oracle TF Wiener bound ({case}; best frame "
                    f"{fr:g} s)",
                    "ours": round(o, 3),
                    "oracle": round(ob, 3),
                    "anchor": round(an, 3),
                    "wiener": round(wb, 3),
                    "frame_s": fr,
                    "target": "info",
                    "reachable": bool(ob <= an / 2),
                    "pass": True,
                }
                rows.append(info)
                if name == "table":
                    rows.append(_band_row(qty, case, ours - ref, oe - ref, t))
    # fusion with a simulated accelerometer (120 fps, 0.02 mm)
    offset = 0.0073
    for k, name in enumerate(SIGNALS):
        t, z, vis = vision_cache[name]
        x, vx, ax = truth[120][1][name]
        xf, _, af = fine[name]
        ta, am = simulate_accelerometer(
            tf,
            af,
            rate_hz=1000.0,
            noise_density_mm_s2_rt_hz=1.0,
            bias_mm_s2=0.02 * 9806.65,
            bias_drift_mm_s2_rt_s=0.5,
            clock_offset_s=offset,
            seed=10 + k,
        )
        t0 = time.perf_counter()
        fu = fuse((t, z, 0.02), (ta, am), clock_offset_s="auto")
        dt_s = time.perf_counter() - t0
        tt = fu.t_s  # the times the estimates claim (camera clock, estimated offset)
        a_ref = np.interp(tt, tf, af)
        x_ref = np.interp(tt, tf, xf + (x[0] - np.interp(t[0], tf, xf)))
        ok = (tt > t[0]) & (tt < t[-1])
        fa = nrmse(a_ref[ok], fu.a_mm_s2[ok])
        # both estimates share the truth's origin (z = x + noise): compared as they are
        # (re-zeroing each on its first sample would add that one edge sample's error to
        # the whole record)
        fx = nrmse(x_ref[ok], fu.x_mm[ok])
        vis_a = nrmse(ax, vis.a_mm_s2)
        vx_ = nrmse(x, vis.x_mm)
        common = {
            "benchmark": "estimate",
            "clock_offset_err_ms": round(1e3 * (fu.clock_offset_s - offset), 3),
            "bias_err_mm_s2": round(float(np.median(fu.bias_mm_s2)) - 0.02 * 9806.65, 2),
            "fuse_s": round(dt_s, 2),
        }
        rows.append(
            {
                **common,
                "metric": f"fusion acceleration NRMSE % ({name}, 120 fps + 1 kHz accel)",
                "ours": round(fa, 3),
                "anchor": round(vis_a, 3),
                "target": "<= 2",
                "pass": bool(fa <= 2.0),
            }
        )
        rows.append(
            {
                **common,
                "metric": f"fusion displacement NRMSE % ({name}) vs vision alone",
                "ours": round(fx, 4),
                "anchor": round(vx_, 4),
                "target": "<= vision",
                "pass": bool(fx <= vx_),
            }
        )
    rows += lag_rows(truth, rng)
    n_seeds = (SEEDS_QUICK if quick else SEEDS_FULL) if n_seeds is None else n_seeds
    multi_rows = seed_rows(truth, seed_noises, n_seeds)
    for r in multi_rows:
        r["ours_seed1"], r["anchor_seed1"] = seed1[(r["noise_mm"], r["signal"], r["quantity"])]
    rows = multi_rows + rows
    rows += length_rows((240, 1000, 10000) if quick else (240, 1000, 10000, 100000))
    rows.append(
        {
            "benchmark": "estimate",
            "metric": "online update+predict, us per target, steady state (median over cases)",
            "ours": round(float(np.median(speeds)), 1),
            "target": "< 50",
            "pass": bool(np.median(speeds) < 50.0),
        }
    )
    return rows + estimate_cases.rows(quick)


def main(argv: list[str] | None = None) -> int:
    """``python -m benchmarks.bench_estimate [--quick] [--seeds N]``: print the table."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_estimate")
    ap.add_argument("--quick", action="store_true", help="smaller cases")
    ap.add_argument(
        "--seeds",
        type=int,
        default=None,
        help=f"noise seeds of the 120 fps accuracy rows (default {SEEDS_QUICK} quick, "
        f"{SEEDS_FULL} full)",
    )
    ap.add_argument("--cases", action="store_true", help="the realistic inputs only")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if args.seeds is not None and args.seeds < 1:
        ap.error("--seeds must be >= 1")
    rows = run(quick=args.quick, n_seeds=args.seeds, cases_only=args.cases)
    cols = ["metric", "ours", "online", "anchor", "anchor_half", "wiener", "oracle", "ratio"]
    cols += ["smoother", "us_per_step", "model", "target", "pass"]
    heads = [{"anchor_half": "anchor/2"}.get(c, c) for c in cols]
    w = [
        max(len(h), *(len(str(r.get(c, "-"))) for r in rows))
        for c, h in zip(cols, heads, strict=True)
    ]
    print("  ".join(c.ljust(n) for c, n in zip(heads, w, strict=True)))
    print("  ".join("-" * n for n in w))
    for r in rows:
        print("  ".join(str(r.get(c, "-")).ljust(n) for c, n in zip(cols, w, strict=True)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
