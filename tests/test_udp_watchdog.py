"""The consumer-side watchdog: hold, fade, recover, never a jump, and says so."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from stvision.feedback_client import VisionWatchdog, WatchdogStatus

DT = 0.001  # 1 kHz control loop
FRAME = 1 / 240


def _run(wd: VisionWatchdog, t_end: float, signal, fresh) -> tuple[np.ndarray, list[str]]:
    """Drive the watchdog: frames at 240 Hz when fresh(t), control ticks at 1 kHz."""
    out, status = [], []
    j = 0
    for k in range(int(round(t_end / DT))):
        t = k * DT
        while j * FRAME <= t:
            if fresh(j * FRAME):
                wd.feed(signal(j * FRAME), now=j * FRAME)
            j += 1
        out.append(wd.output(now=t).copy())
        status.append(wd.status)
    return np.array(out), status


def test_pass_through_hold_fade_recover(caplog) -> None:
    sig = lambda t: np.array([100.0 + 0.0 * t, -50.0])  # noqa: E731
    gap = (0.5, 1.0)
    wd = VisionWatchdog(2, timeout_s=0.02, fade_s=0.1)
    with caplog.at_level(logging.INFO, logger="stvision.feedback_client"):
        out, status = _run(wd, 1.5, sig, lambda t: not (gap[0] <= t < gap[1]))
    t = np.arange(len(out)) * DT
    # live (after the initial ramp-in) -> exact pass-through
    live = (t > 0.15) & (t < gap[0])
    assert np.allclose(out[live], [100.0, -50.0])
    # never a jump: the largest step is the fade rate x dt (+ the first ramp-in)
    steps = np.abs(np.diff(out, axis=0)).max(axis=0)
    assert np.all(steps <= np.array([100.0, 50.0]) * DT / 0.1 * 1.01 + 1e-9)
    # held while younger than timeout, then a linear fade to exactly 0 within fade_s
    last_fresh = max(k * FRAME for k in range(400) if k * FRAME < gap[0])
    t_stale = last_fresh + 0.02
    hold = (t > gap[0]) & (t <= t_stale)
    assert np.allclose(out[hold], [100.0, -50.0])
    mid = np.argmin(np.abs(t - (t_stale + 0.05)))
    assert out[mid, 0] == pytest.approx(50.0, abs=1.5)
    faded = (t > t_stale + 0.1 + DT) & (t < gap[1])
    assert np.all(out[faded] == 0.0)
    assert status[np.argmin(np.abs(t - (t_stale + 0.05)))] == WatchdogStatus.HOLD
    assert status[np.argmin(np.abs(t - 0.9))] == WatchdogStatus.FADED
    assert status[np.argmin(np.abs(t - 1.05))] == WatchdogStatus.RECOVERING
    assert status[-1] == WatchdogStatus.LIVE and np.allclose(out[-1], [100.0, -50.0])
    assert wd.timeouts == 1 and wd.stale_s == pytest.approx(gap[1] - t_stale, abs=0.01)
    text = caplog.text
    assert "holding the last value" in text and "faded out" in text and "back" in text


def test_short_dropout_crossfade_is_continuous_on_moving_signal() -> None:
    """A 30 ms dropout on a sine: no step larger than the signal's own change plus fade."""
    f = 2.0
    sig = lambda t: np.array([10.0 * np.sin(2 * np.pi * f * t)])  # noqa: E731
    wd = VisionWatchdog(1, timeout_s=0.0125, fade_s=0.05)
    out, status = _run(wd, 1.0, sig, lambda t: not (0.4 <= t < 0.43))
    steps = np.abs(np.diff(out[:, 0]))
    # the live signal changes by at most 2*pi*f*10*FRAME per frame
    max_signal_step = 2 * np.pi * f * 10.0 * FRAME
    assert steps.max() <= max_signal_step + 10.0 * DT / 0.05 + 1e-9
    assert WatchdogStatus.HOLD in status and status[-1] == WatchdogStatus.LIVE


def test_per_element_validity_and_invalid_counts_as_missing() -> None:
    wd = VisionWatchdog(2, timeout_s=0.01, fade_s=0.05)
    for k in range(200):
        t = k * 0.001
        wd.feed(np.array([1.0, 2.0]), valid=np.array([True, k < 100]), now=t)
        out = wd.output(now=t)
    assert out[0] == pytest.approx(1.0) and out[1] == 0.0  # element 1 lost at t=0.1
    nan_fed = VisionWatchdog(1, timeout_s=0.01, fade_s=0.05)
    nan_fed.feed(np.array([np.nan]), now=0.0)
    assert nan_fed.output(now=0.001)[0] == 0.0 and nan_fed.status == WatchdogStatus.WAITING


def test_bad_parameters() -> None:
    with pytest.raises(ValueError):
        VisionWatchdog(1, timeout_s=0.0)
