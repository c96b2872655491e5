"""Plots people look at: d/v/a per target, the reference on the moving targets' scale,
gaps shaded; the simulation plot shows the floors."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.records import Feedback, State
from stvision.sinks.plot import TIME_LABEL, PlotSink, invalid_spans


def _feed(sink: PlotSink, n: int = 200, *, estimate: bool = True, gap=(80, 90)) -> None:
    t = np.arange(n) / 100.0
    w = 2 * np.pi * 1.5
    rng = np.random.default_rng(0)
    for i in range(n):
        states = {}
        for name, amp in (("ground", 0.0), ("table", 20.0), ("floor1", 35.0)):
            x = amp * np.sin(w * t[i]) + (rng.normal(0, 0.002) if amp == 0 else 0.0)
            v = amp * w * np.cos(w * t[i]) if estimate else np.nan
            a = -amp * w * w * np.sin(w * t[i]) if estimate else np.nan
            valid = not (name == "floor1" and gap[0] <= i < gap[1])
            z = 0.0 if estimate else np.nan
            states[name] = State(i, t[i], name, x, 0.0, v, z, a, z, valid=valid)
        sink.write(Feedback(i, i, t[i], states))


def test_plot_has_d_v_a_per_target_and_the_reference_on_the_moving_scale(tmp_path) -> None:
    sink = PlotSink(tmp_path / "p.png", ["ground", "table", "floor1"], reference="ground")
    _feed(sink)
    fig = sink.figure()
    axes = np.array(fig.axes).reshape(3, 3)
    assert [ax.get_title() for ax in axes[0]] == [
        "displacement (mm)",
        "velocity (mm/s)",
        "acceleration (mm/s²)",
    ]
    w = 2 * np.pi * 1.5
    for c, peak in enumerate((35.0, 35.0 * w, 35.0 * w * w)):
        # the reference's limits are those spanning the moving targets (floor1's peak), not
        # its own +-0.002 mm noise
        lo, hi = axes[0, c].get_ylim()
        assert hi == pytest.approx(1.1 * peak, rel=0.05) and lo == pytest.approx(-hi, rel=0.05)
    # its RMS over x (noise sigma 0.002 mm) and y (0) is in the label
    text = axes[0, 0].texts[0].get_text()
    rms = float(text.split("RMS ")[1].split()[0])
    assert rms == pytest.approx(0.002 / np.sqrt(2), rel=0.15)
    # floor1's gap (frames 80-89, 0.80-0.89 s) is shaded in every column
    for ax in axes[2]:
        spans = [p for p in ax.patches]
        assert len(spans) == 1
        x0, x1 = spans[0].get_x(), spans[0].get_x() + spans[0].get_width()
        assert x0 == pytest.approx(0.795) and x1 == pytest.approx(0.895)
    assert all(ax.get_xlabel() == TIME_LABEL for ax in axes[-1])
    sink.close()
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_without_the_estimator_only_displacement_is_drawn(tmp_path) -> None:
    sink = PlotSink(tmp_path / "p.png", reference="ground")
    _feed(sink, estimate=False)
    fig = sink.figure()
    assert len(fig.axes) == 3  # three targets, one column
    assert fig.axes[0].get_title() == "displacement (mm)"


def test_invalid_spans_cover_single_frames() -> None:
    t = np.arange(10) * 0.1
    v = np.ones(10, bool)
    v[3] = False
    assert invalid_spans(t, v) == [(pytest.approx(0.25), pytest.approx(0.35))]


def test_simulation_plot_shows_floors_and_names_d_v_a(tmp_path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from controller.results import SimResult

    t = np.linspace(0, 1, 101)
    sig = {k: np.sin(t * (i + 1)) for i, k in enumerate(("d_mm", "v_mm_s", "a_mm_s2"))}
    out = dict(sig)
    for f in (1, 2):
        out.update(
            {
                f"d{f}_mm": 2 * sig["d_mm"],
                f"v{f}_mm_s": sig["v_mm_s"],
                f"a{f}_mm_s2": sig["a_mm_s2"],
            }
        )
    res = SimResult("mrac", "two-storey", "m", 0.01, t, sig, out, t * 0, t * 0)
    captured = {}
    real_savefig = plt.Figure.savefig

    def keep(self, *a, **k):
        captured["fig"] = self
        return real_savefig(self, *a, **k)

    plt.Figure.savefig = keep
    try:
        res.plot(tmp_path / "plot.png")
    finally:
        plt.Figure.savefig = real_savefig
    fig = captured["fig"]
    assert "d / v / a" in fig.axes[0].get_title()
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert labels == ["reference", "table achieved", "floor 1", "floor 2"]
    assert fig.axes[-1].get_xlabel() == TIME_LABEL
