"""State-estimation benchmark (issue 5): velocity and acceleration from measured displacement.

Truth: a band-limited, earthquake-like table motion (white noise through a Kanai-Tajimi
filter, 2.5 Hz / 0.6, a 0.3 Hz high-pass and a 15 Hz 4th-order low-pass for the table's
band, a build-up / strong / decay envelope, PGA 3500 mm/s^2, drift-free double
integration in the frequency domain) and the absolute response of a two-storey shear
frame on it (equal masses and storey stiffnesses, first mode 3.0 Hz, second 7.85 Hz, 2 %
modal damping), computed at 4800 Hz. Measured: the displacement sampled at 60 / 120 /
240 fps with white noise of 0.02 mm (a typical vision tracker) or 0.1 mm (hard scene).

Compared, by NRMSE of eq. (17) (RMS(ref - meas) / max|ref|, %):

- anchor: zero-phase 4th-order Butterworth low-pass at 20 Hz (``filtfilt``), then central
  differences (``(z[k+1] - z[k-1]) / 2T`` and ``(z[k+1] - 2 z[k] + z[k-1]) / T^2``);
- ours: :func:`stvision.estimate.smooth` (constant-jerk model, ML noise, RTS smoother);
- online: :class:`stvision.estimate.OnlineEstimator` (causal, q from the smoother's ML);
- fusion: :func:`stvision.estimate.fuse` with a simulated 1 kHz accelerometer
  (100 ug/sqrt(Hz), 0.02 g bias, 0.5 mm/s^2/sqrt(s) drift, 7.3 ms clock offset estimated).

``python -m benchmarks.bench_estimate [--quick]`` prints the table.
"""

from __future__ import annotations

import sys
import time

import numpy as np

FS_FINE = 4800.0
SIGNALS = ("table", "floor1", "floor2")


def table_motion(duration_s: float, seed: int, pga_mm_s2: float = 3500.0):
    """Band-limited earthquake-like table motion on a 4800 Hz grid: t, d, v, a."""
    from scipy import signal

    fs = FS_FINE
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * fs))
    t = np.arange(n) / fs
    wg, zg = 2 * np.pi * 2.5, 0.6
    kt = signal.lti([2 * zg * wg, wg**2], [1, 2 * zg * wg, wg**2])
    _, a, _ = signal.lsim(kt, rng.standard_normal(n), t)
    a = signal.sosfilt(signal.butter(2, 0.3, "highpass", fs=fs, output="sos"), a)
    a = signal.sosfilt(signal.butter(4, 15.0, "lowpass", fs=fs, output="sos"), a)
    tt = t - 1.0
    dur = duration_s - 2.0
    env = np.clip(tt / 2.0, 0, 1) ** 2 * np.where(
        tt < 0.4 * dur, 1.0, np.exp(-(tt - 0.4 * dur) / (0.15 * dur))
    )
    env[(tt < 0) | (tt > dur)] = 0.0
    a = a * env
    N = 2 * n
    f = np.fft.rfftfreq(N, 1 / fs)
    w = 2 * np.pi * f
    A = np.fft.rfft(a, N)
    hp = 1.0 / (1.0 + (0.1 / np.maximum(f, 1e-12)) ** 8)
    D = np.zeros_like(A)
    D[1:] = -A[1:] * hp[1:] / w[1:] ** 2
    d = np.fft.irfft(D, N)[:n]
    v = np.fft.irfft(1j * w * D, N)[:n]
    acc = np.fft.irfft(-(w**2) * D, N)[:n]
    s = pga_mm_s2 / np.max(np.abs(acc))
    return t, d * s, v * s, acc * s


def shear_frame(t, d_t, v_t, a_t, f1_hz: float = 3.0, zeta: float = 0.02):
    """Absolute (d, v, a) of both floors of a two-storey shear frame on the table."""
    from scipy import signal

    k = (2 * np.pi * f1_hz / 0.6180339887) ** 2  # m = 1
    M = np.eye(2)
    K = np.array([[2 * k, -k], [-k, k]])
    w2, phi = np.linalg.eigh(K)
    phi = phi / np.sqrt(np.diag(phi.T @ M @ phi))
    C = M @ phi @ np.diag(2 * zeta * np.sqrt(w2)) @ phi.T @ M
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-K, -C]])
    B = np.r_[0.0, 0.0, -1.0, -1.0][:, None]
    sys_ = signal.StateSpace(A, B, np.eye(4), np.zeros((4, 1)))
    _, y, _ = signal.lsim(sys_, a_t, t, interp=True)
    u, ud = y[:, :2], y[:, 2:]
    udd = (-K @ u.T - C @ ud.T).T - a_t[:, None]
    return [(d_t + u[:, i], v_t + ud[:, i], a_t + udd[:, i]) for i in range(2)]


def nrmse(ref, meas) -> float:
    """Eq. (17) in percent."""
    ref = np.asarray(ref)
    return float(100 * np.sqrt(np.mean((ref - meas) ** 2)) / np.max(np.abs(ref)))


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


def online(t, z, res) -> tuple[np.ndarray, np.ndarray, float]:
    from stvision.estimate import OnlineEstimator
    from stvision.records import PlanePoint

    est = OnlineEstimator.from_result(res, "x")
    cov = np.eye(2) * float(np.nanmedian(res.sigma_mm)) ** 2
    pts = [PlanePoint(i, float(t[i]), "x", float(z[i]), 0.0, cov) for i in range(t.size)]
    v = np.empty(t.size)
    a = np.empty(t.size)
    t0 = time.perf_counter()
    for i, p in enumerate(pts):
        s = est.update(p)
        est.predict(p.t_s + 0.01)
        v[i] = s.vx_mm_s
        a[i] = s.ax_mm_s2
    per_us = (time.perf_counter() - t0) / t.size * 1e6
    return v, a, per_us


def run(quick: bool = False) -> list[dict]:
    """Run the benchmark; rows per (fps, noise, signal, quantity) and for fusion and speed."""
    from stvision.estimate import fuse, smooth
    from stvision.synth.accelerometer import simulate_accelerometer

    duration = 12.0 if quick else 24.0
    t, d, v, a = table_motion(duration, seed=0)
    truth = {"table": (d, v, a)}
    for i, fl in enumerate(shear_frame(t, d, v, a)):
        truth[f"floor{i + 1}"] = fl
    rng = np.random.default_rng(1)
    rows: list[dict] = []
    speeds = []
    cases = (
        [(120, 0.02), (120, 0.1)]
        if quick
        else [(120, 0.02), (120, 0.1), (60, 0.02), (60, 0.1), (240, 0.02), (240, 0.1)]
    )
    vision_cache = {}
    for fps, sig in cases:
        step = int(round(FS_FINE / fps))
        tc = t[::step]
        for name in SIGNALS:
            x, vx, ax = (q[::step] for q in truth[name])
            z = x + sig * rng.standard_normal(tc.size)
            va, aa = anchor(z, fps)
            t0 = time.perf_counter()
            res = smooth(tc, z, sig)
            dt_s = time.perf_counter() - t0
            vo, ao, per_us = online(tc, z, res)
            speeds.append(per_us)
            if fps == 120 and sig == 0.02:
                vision_cache[name] = (tc, z, res)
            case = f"{name} {fps} fps, noise {sig} mm"
            for qty, ref, ours, anc, onl in (
                ("velocity", vx, res.v_mm_s, va, vo),
                ("acceleration", ax, res.a_mm_s2, aa, ao),
            ):
                o, an, on = nrmse(ref, ours), nrmse(ref, anc), nrmse(ref, onl)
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
                        "ratio": round(an / o, 2),
                        "bandwidth_hz": round(float(res.bandwidth_hz), 1),
                        "smooth_s": round(dt_s, 2),
                        "target": target,
                        "pass": bool(ok),
                    }
                )
    # fusion with a simulated accelerometer (120 fps, 0.02 mm)
    offset = 0.0073
    for k, name in enumerate(SIGNALS):
        tc, z, vis = vision_cache[name]
        x, vx, ax = truth[name]
        ta, am = simulate_accelerometer(
            t,
            ax,
            rate_hz=1000.0,
            noise_density_mm_s2_rt_hz=1.0,
            bias_mm_s2=0.02 * 9806.65,
            bias_drift_mm_s2_rt_s=0.5,
            clock_offset_s=offset,
            seed=10 + k,
        )
        t0 = time.perf_counter()
        fu = fuse((tc, z, 0.02), (ta, am), clock_offset_s="auto")
        dt_s = time.perf_counter() - t0
        tt = fu.t_s  # the times the estimates claim (camera clock, estimated offset)
        a_ref = np.interp(tt, t, ax)
        x_ref = np.interp(tt, t, x)
        ok = (tt > t[0]) & (tt < t[-1])
        a_raw = nrmse(a_ref[ok], (am - 0.02 * 9806.65)[ok])
        fa = nrmse(a_ref[ok], fu.a_mm_s2[ok])
        step = int(round(FS_FINE / 120))
        vis_a = nrmse(ax[::step], vis.a_mm_s2)
        fx = nrmse(x_ref[ok], fu.x_mm[ok])
        vx_ = nrmse(x[::step], vis.x_mm)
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
                "accel_raw_minus_true_bias": round(a_raw, 3),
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
    rows.append(
        {
            "benchmark": "estimate",
            "metric": "online update+predict, us per target (median over cases)",
            "ours": round(float(np.median(speeds)), 1),
            "target": "< 50",
            "pass": bool(np.median(speeds) < 50.0),
        }
    )
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    rows = run(quick="--quick" in argv)
    cols = ["metric", "ours", "anchor", "online", "ratio", "target", "pass"]
    w = [max(len(c), *(len(str(r.get(c, "-"))) for r in rows)) for c in cols]
    print("  ".join(c.ljust(n) for c, n in zip(cols, w, strict=True)))
    print("  ".join("-" * n for n in w))
    for r in rows:
        print("  ".join(str(r.get(c, "-")).ljust(n) for c, n in zip(cols, w, strict=True)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
