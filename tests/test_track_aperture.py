"""Template and dot targets on edges and at the image border, against analytic truth.

Scenes are drawn here: a band with exact pixel-area coverage of its edges, dots as the mean of
16 x 16 sub-samples per pixel, each at a known sub-pixel position, plus noise."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.errors import ConfigError
from stvision.records import Frame
from stvision.targets import parse_targets
from stvision.track import make_tracker, tracker_notes

S = 16  # sub-samples per pixel axis (the dot and the blob)


def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    o = (np.arange(S) + 0.5) / S - 0.5
    yy = (np.arange(h)[:, None] + o[None, :]).ravel()
    xx = (np.arange(w)[:, None] + o[None, :]).ravel()
    return np.meshgrid(xx, yy)


def _reduce(img: np.ndarray, h: int, w: int) -> np.ndarray:
    return img.reshape(h, S, w, S).mean(axis=(1, 3))


def band_frame(dy: float, rng, h=40, w=200, blob: bool = False, noise=1.5) -> np.ndarray:
    """A dark horizontal band (y from 14 + dy to 26 + dy) on white, exact pixel-area coverage
    of its edges and an optical blur of 0.7 px; optionally a dark blob on its upper edge at
    x = 100 (which gives the patch texture in both directions)."""
    import cv2

    rows = np.arange(h, dtype=np.float64)
    cover = np.clip(np.minimum(26 + dy, rows + 0.5) - np.maximum(14 + dy, rows - 0.5), 0, 1)
    v = np.repeat((200.0 - 180.0 * cover)[:, None], w, axis=1)
    if blob:
        X, Y = _grid(h, w)
        disc = _reduce(((X - 100) ** 2 + (Y - 14 - dy) ** 2 < 16).astype(float), h, w)
        v = np.minimum(v, 200.0 - 180.0 * disc)
    v = cv2.GaussianBlur(v.astype(np.float32), (0, 0), 0.7)
    img = v + rng.normal(0, noise, (h, w))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def dot_frame(cx: float, cy: float, rng, h=32, w=160, r=7.0, noise=1.5) -> np.ndarray:
    """A dark disc of radius ``r`` centred at ``(cx, cy)`` on a light background."""
    X, Y = _grid(h, w)
    v = np.where((X - cx) ** 2 + (Y - cy) ** 2 < r * r, 25.0, 190.0)
    img = _reduce(v, h, w) + rng.normal(0, noise, (h, w))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _cfg(targets, scale=True):
    return parse_targets({"targets": targets, "scale_mm_per_px": 1.0}, "test.yaml")


def test_band_refused_without_axes():
    cfg = _cfg([{"name": "p", "template": {"center_px": [60, 20], "size_px": 24}}])
    trk = make_tracker(cfg)
    with pytest.raises(
        ConfigError, match=r"test.yaml: target 'p' constrains only one.*axes: \[y\]"
    ):
        trk.track(Frame(0, 0.0, band_frame(0.0, np.random.default_rng(0))))


def test_band_axes_y_tracks_y_against_truth():
    """axes: [y] on the band: y within 0.01 px RMS of the truth, x held at its set-up value."""
    cfg = _cfg([{"name": "p", "template": {"center_px": [60, 20], "size_px": 24}, "axes": ["y"]}])
    trk = make_tracker(cfg)
    rng = np.random.default_rng(1)
    dys = 0.8 * np.sin(0.37 * np.arange(40))
    err, us = [], []
    for k, dy in enumerate(dys):
        (o,) = trk.track(Frame(k, k / 100, band_frame(dy, rng)))
        assert o.valid
        err.append(o.v_px - 20.0 - dy)
        us.append(o.u_px)
    e = np.array(err) - np.mean(err)
    assert np.sqrt(np.mean(e**2)) < 0.01, np.sqrt(np.mean(e**2))
    assert np.all(np.array(us) == us[0])  # x not tracked
    assert "tracked along y only (x empty)" in " ".join(tracker_notes(trk))


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_axes_y_output_has_x_empty(tmp_path, capsys):
    """End to end: the result CSV has y and no x for a one-axis target; the untracked
    axis (exactly constant) gives no numerical warning and is not counted as checked."""
    import csv

    import cv2

    from stvision.cli import main

    rng = np.random.default_rng(2)
    d = tmp_path / "frames"
    d.mkdir()
    for k in range(12):
        cv2.imwrite(str(d / f"f{k:03d}.png"), band_frame(0.3 * np.sin(k), rng))
    (tmp_path / "t.yaml").write_text(
        "targets:\n  - {name: p, template: {center_px: [60, 20], size_px: 24}, axes: [y]}\n"
        "scale_mm_per_px: 1.0\n"
    )
    out = tmp_path / "r.csv"
    args = ["extract", str(d), "--fps", "50", "--targets", str(tmp_path / "t.yaml")]
    assert main([*args, "-o", str(out), "--positions", "measured"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 12 and all(r["x_mm"] == "" and r["vx_mm_s"] == "" for r in rows)
    y = np.array([float(r["y_mm"]) for r in rows])
    truth = -0.3 * np.sin(np.arange(12))  # image-down is -y
    np.testing.assert_allclose(y - y[0], truth - truth[0], atol=0.03)
    cap = capsys.readouterr()
    text = cap.out + cap.err
    assert "estimator checks: 1 of 1 target axes" in text and "p.x" not in text


def test_edge_sliding_detected_and_flagged():
    """A patch that was 2-D at set-up (a blob on the band's edge) loses the blob: the match
    would slide along the band; it is reported invalid and counted."""
    cfg = _cfg([{"name": "p", "template": {"center_px": [100, 16], "size_px": 24}}])
    trk = make_tracker(cfg, groups=None)
    rng = np.random.default_rng(3)
    valid = []
    for k in range(12):
        (o,) = trk.track(Frame(k, k / 100, band_frame(0.2 * k, rng, blob=k < 6)))
        valid.append(o.valid)
        if o.valid:
            assert abs(o.u_px - 100) < 0.2 and abs(o.v_px - 16 - 0.2 * k) < 0.2
    assert all(valid[:6]) and not any(valid[6:]), valid
    notes = " ".join(tracker_notes(trk))
    assert "slid along an edge in 6 frames" in notes, notes


def test_dot_touching_the_top_of_a_short_frame():
    """A dark circle touching the top of a 32 px-high frame (its 48 px window mostly
    outside): tracked in every frame within 0.05 px of the truth; once less than half its
    window is inside, it is reported invalid and counted."""
    cfg = _cfg(
        [{"name": "d", "template": {"center_px": [80.0, 7.2], "size_px": 32}, "kind": "dot"}]
    )
    trk = make_tracker(cfg)
    rng = np.random.default_rng(4)
    err = []
    for k in range(20):
        cx, cy = 80.0 + 0.35 * k, 7.2 + 0.3 * np.sin(0.5 * k)
        (o,) = trk.track(Frame(k, k / 30, dot_frame(cx, cy, rng)))
        assert o.valid, k
        err.append([o.u_px - cx, o.v_px - cy])
    e = np.array(err)
    assert np.sqrt(np.mean(e**2)) < 0.05, np.sqrt(np.mean(e**2))
    # moved up and out: first partial, then too little inside
    k0 = 20
    seen = []
    for k, cy in enumerate(np.linspace(7.0, -20.0, 15)):
        (o,) = trk.track(Frame(k0 + k, (k0 + k) / 30, dot_frame(87.0, cy, rng)))
        seen.append(o.valid)
    assert not seen[-1]
    notes = " ".join(tracker_notes(trk))
    assert "inside the image in" in notes and "reported invalid there" in notes, notes


def test_too_little_inside_at_setup_is_an_error():
    cfg = _cfg([{"name": "d", "template": {"center_px": [2.0, 2.0], "size_px": 48}, "kind": "dot"}])
    trk = make_tracker(cfg)
    with pytest.raises(ConfigError, match="too little of its 48 px window"):
        trk.track(Frame(0, 0.0, dot_frame(2.0, 2.0, np.random.default_rng(0))))


def test_axes_validation():
    base = {"name": "p", "template": {"center_px": [60, 20], "size_px": 24}}
    for bad in (["z"], [], "y", ["y", "y"]):
        with pytest.raises(ConfigError, match="axes"):
            _cfg([{**base, "axes": bad}])
    with pytest.raises(ConfigError, match="axes applies to template"):
        _cfg([{"name": "t", "tag_id": 1, "size_mm": 50, "axes": ["y"]}])
    cfg = _cfg([{**base, "axes": ["y", "x"]}])
    assert cfg.targets[0].axes == ("x", "y")
    # a dot declared as x-only while its patch constrains both: allowed (x tracked alone)
    dot = _cfg([{**base, "axes": ["x"]}])
    assert dot.to_dict()["targets"][0]["axes"] == ["x"]


def test_live_pipeline_leaves_the_untracked_axis_empty():
    from stvision.pipeline import LivePipeline

    cfg = _cfg([{"name": "p", "template": {"center_px": [60, 20], "size_px": 24}, "axes": ["y"]}])
    live = LivePipeline(make_tracker(cfg), cfg)
    rng = np.random.default_rng(5)
    for k in range(5):
        fb = live.process(Frame(k, k / 50, band_frame(0.2 * k, rng)))
    st = fb.states["p"]
    assert np.isnan(st.x_mm) and np.isnan(st.std[0]) and np.isfinite(st.y_mm)
    assert st.y_mm == pytest.approx(-0.8, abs=0.03)  # 0.8 px down, 1 mm/px, y up
