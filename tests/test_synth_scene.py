"""Image-formation tests of the synthetic renderer against independent truth.

The truth here never goes through the renderer's ray tracing: centroids are integrated
in the plane by Gauss-Legendre quadrature of the tag's black cells, mapped to the image
by the *forward* camera model (distortion applied, not inverted) and its Jacobian.
"""

from __future__ import annotations

import numpy as np
import pytest

from stvision.errors import ConfigError, UserError
from stvision.synth.scene import Scene, SceneSpec
from stvision.tags import tag_cells

SMALL = {
    "table": (-3.0, 3.0, -3.0, 3.0),
    "floor1": (-3.0, 3.0, -3.0, 3.0),
    "floor2": (-3.0, 3.0, -3.0, 3.0),
}


@pytest.fixture(scope="module")
def clean_scene() -> Scene:
    spec = SceneSpec(noise_sigma=0.0, gain_drift=0.0, vignetting=0.0)
    return Scene(spec, travel_mm=SMALL)


def truth_centroid(scene: Scene, name: str, disp_mm) -> np.ndarray:
    """Image centroid of the darkness of a tag's black cells (independent quadrature)."""
    spec = scene.spec
    tag_id = dict(spec.targets)[name]
    cells = tag_cells(spec.family, tag_id)
    s = spec.tag_mm
    cell = s / 8
    c = scene.target_center_mm(name, disp_mm)
    g, w = np.polynomial.legendre.leggauss(6)
    pts, wts = [], []
    for r in range(8):
        for k in range(8):
            if cells[r, k] > 0.5:
                continue
            xs = c[0] - s / 2 + k * cell + (g + 1) / 2 * cell
            ys = c[1] + s / 2 - (r + 1) * cell + (g + 1) / 2 * cell
            X, Y = np.meshgrid(xs, ys)
            pts.append(np.stack([X.ravel(), Y.ravel()], 1))
            wts.append(np.outer(w, w).ravel())
    P, W = np.concatenate(pts), np.concatenate(wts)
    h = 1e-3
    proj = scene.project_plane
    jx = (proj(P + [h, 0]) - proj(P - [h, 0])) / (2 * h)
    jy = (proj(P + [0, h]) - proj(P - [0, h])) / (2 * h)
    m = W * np.abs(jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0])
    return (proj(P) * m[:, None]).sum(0) / m.sum()


def image_centroid(img: np.ndarray, scene: Scene, name: str, center_px, white: float) -> np.ndarray:
    """Darkness centroid in a window inside the tag's white quiet zone."""
    corners = scene.tag_corners_px(name)
    half = np.abs(corners - corners.mean(0)).max() + 4
    x0, x1 = int(np.floor(center_px[0] - half)), int(np.ceil(center_px[0] + half))
    y0, y1 = int(np.floor(center_px[1] - half)), int(np.ceil(center_px[1] + half))
    dark = white - img[y0 : y1 + 1, x0 : x1 + 1].astype(np.float64)
    vv, uu = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    return np.array([(dark * uu).sum(), (dark * vv).sum()]) / dark.sum()


def render_centroid(scene: Scene, name: str, disp_mm) -> np.ndarray:
    img = scene.render_float(0.0, {name: np.asarray(disp_mm, float)}, apply_gain=False)
    return image_centroid(img, scene, name, scene.target_center_px(name), scene.spec.white)


def test_plane_axes_are_world_frame(clean_scene):
    sc = clean_scene
    c = sc.target_center_px("ground")
    right = sc.project_plane(sc.target_center_mm("ground", (10.0, 0.0))[None])[0]
    up = sc.project_plane(sc.target_center_mm("ground", (0.0, 10.0))[None])[0]
    assert right[0] - c[0] > 3 * abs(right[1] - c[1])  # +x: image-right, near horizontal
    assert c[1] - up[1] > 3 * abs(up[0] - c[0])  # +y: image-up
    # the floors are stacked above the table in the image
    v = [sc.target_center_px(n)[1] for n in ("table", "floor1", "floor2")]
    assert v[0] > v[1] > v[2]
    # a pose that breaks the convention is refused
    with pytest.raises(ConfigError):
        Scene(SceneSpec(roll_deg=80.0, noise_sigma=0), travel_mm=SMALL)


def test_tags_are_about_75_px_at_720p_and_oblique(clean_scene):
    fp = clean_scene.pixel_footprint()
    edges = [fp[n]["tag_edge_px"] for n in ("ground", "table", "floor1", "floor2")]
    assert 60 < min(edges) and max(edges) < 90
    assert max(edges) - min(edges) > 3  # perspective: the view is not fronto-parallel


def test_centroid_follows_projected_position(clean_scene):
    """Noise-free renders: intensity centroid == independent quadrature to ~0.01 px."""
    sc = clean_scene
    mmpp = sc.pixel_footprint()["table"]["mm_per_px"]
    errs = []
    for name in ("table", "floor2"):
        for f in np.linspace(0.0, 1.5, 7):
            for dd in ((f * mmpp, 0.0), (0.3 * f * mmpp, -f * mmpp)):
                errs.append(render_centroid(sc, name, dd) - truth_centroid(sc, name, dd))
    errs = np.array(errs)
    assert np.abs(errs).max() < 0.01, errs
    # shifts (differences of centroids) are even better: the error is nearly constant
    assert np.abs(errs - errs.mean(0)).max() < 0.005


def test_subpixel_shift_changes_image_continuously(clean_scene):
    sc = clean_scene
    mmpp = sc.pixel_footprint()["table"]["mm_per_px"]
    ds = np.linspace(0.0, 0.02, 9) * mmpp  # steps of 0.0025 px
    base_r = render_centroid(sc, "table", (0.0, 0.0))
    base_t = truth_centroid(sc, "table", (0.0, 0.0))
    r = np.array([render_centroid(sc, "table", (d, 0.0)) - base_r for d in ds])[:, 0]
    t = np.array([truth_centroid(sc, "table", (d, 0.0)) - base_t for d in ds])[:, 0]
    assert np.all(np.diff(r) > 0)  # every step moves the image (no staircase)
    gain = np.polyfit(t, r, 1)[0]
    assert gain == pytest.approx(1.0, abs=0.05)
    assert np.abs(r - t).max() < 0.001


def test_motion_blur_centroid_is_mid_exposure_position(clean_scene):
    """A target moving at constant velocity: the blurred centroid is at mid-exposure."""
    sc = clean_scene
    t0 = 0.123
    n = 12
    ts = sc.sub_exposure_times(t0, n)
    assert np.all(np.diff(ts) > 0) and ts[0] > t0 and ts[-1] < t0 + sc.spec.exposure_s
    t_mid = t0 + sc.spec.exposure_s / 2
    assert ts.mean() == pytest.approx(t_mid)
    v = np.array([1200.0, 0.0])  # mm/s; exposure 1/240 s -> 5 mm (~2.5 px) of blur
    path = (ts - t_mid)[:, None] * v[None, :] + np.array([0.7, 0.2])
    img = sc.render_float(t0, {"table": path}, apply_gain=False)
    c_blur = image_centroid(img, sc, "table", sc.target_center_px("table"), sc.spec.white)
    c_mid = render_centroid(sc, "table", (0.7, 0.2))
    assert np.abs(c_blur - c_mid).max() < 0.01
    sharp = sc.render_float(t0, {"table": (0.7, 0.2)}, apply_gain=False)
    assert np.abs(img - sharp).max() > 5  # it is blurred


def test_render_outside_prepared_travel_is_refused(clean_scene):
    with pytest.raises(ValueError, match="motion range"):
        clean_scene.render(0.0, {"table": (40.0, 0.0)})


def test_uint8_render_noise_gain_and_determinism():
    spec = SceneSpec(width=640, height=360, noise_sigma=2.0, gain_drift=0.05, seed=5)
    a = Scene(spec, travel_mm=SMALL)
    b = Scene(spec, travel_mm=SMALL)
    pos = {"table": (1.0, 0.0), "floor1": (2.0, 0.5)}
    ia, ib = a.render(0.5, pos), b.render(0.5, pos)
    assert ia.dtype == np.uint8 and ia.shape == (360, 640)
    assert np.array_equal(ia, ib)
    clean = a.render_float(0.5, pos)
    res = ia.astype(float) - clean
    assert res.std() == pytest.approx(2.0, rel=0.1)  # sigma plus quantisation (1/12)
    assert abs(res.mean()) < 0.05
    assert a.gain(0.0) != a.gain(2.0)
    other = Scene(spec.with_(seed=6), travel_mm=SMALL).render(0.5, pos)
    assert not np.array_equal(ia, other)


def test_occluded_target_is_hidden_only_in_its_window():
    spec = SceneSpec(
        width=640, height=360, noise_sigma=0.0, gain_drift=0.0, occlusions=(("floor1", 1.0, 2.0),)
    )
    sc = Scene(spec, travel_mm=SMALL)
    assert list(sc.occluded("floor1", [0.5, 1.5, 2.5])) == [False, True, False]
    corners = sc.tag_corners_px("floor1")
    x0, y0 = np.floor(corners.min(0)).astype(int)
    x1, y1 = np.ceil(corners.max(0)).astype(int)
    seen = sc.render_float(0.5, {})[y0:y1, x0:x1]
    hidden = sc.render_float(1.5, {})[y0:y1, x0:x1]
    again = sc.render_float(2.5, {})[y0:y1, x0:x1]
    assert np.array_equal(seen, again)
    assert seen.std() > 60 and hidden.std() < 30  # tag pattern gone under the occluder
    # the other targets are untouched
    tc = sc.tag_corners_px("table")
    a0, b0 = np.floor(tc.min(0)).astype(int)
    a1, b1 = np.ceil(tc.max(0)).astype(int)
    assert np.array_equal(
        sc.render_float(0.5, {})[b0:b1, a0:a1], sc.render_float(1.5, {})[b0:b1, a0:a1]
    )


def test_patches_and_targets_config():
    from stvision.synth.scene import Patch

    spec = SceneSpec(
        width=640,
        height=360,
        noise_sigma=0.0,
        gain_drift=0.0,
        patches=(
            Patch("f1_dot", "floor1", (130.0, 0.0), 40.0, "dot"),
            Patch("f1_tpl", "floor1", (-130.0, 0.0), 40.0, "template"),
        ),
    )
    sc = Scene(spec, travel_mm=SMALL)
    cfg = sc.targets_config()
    assert cfg.reference.name == "ground"
    assert [t.kind for t in cfg.targets][-2:] == ["dot", "template"]
    dot = cfg.by_name("f1_dot")
    u, v = dot.center_px
    img = sc.render_float(0.0, {})
    assert img[int(round(v)), int(round(u))] < 60  # the dot is dark at its centre
    # a patch follows its host
    moved = sc.render_float(0.0, {"floor1": (2.0, 0.0)})
    assert not np.array_equal(
        img[int(v) - 8 : int(v) + 8, int(u) - 8 : int(u) + 8],
        moved[int(v) - 8 : int(v) + 8, int(u) - 8 : int(u) + 8],
    )


def test_spec_validation():
    for kw in (
        {"exposure": 0.0},
        {"exposure": 1.5},
        {"fps": 0},
        {"noise_sigma": -1},
        {"tag_mm": 0},
        {"occlusions": (("nope", 0.0, 1.0),)},
        {"occlusions": (("table", 1.0, 0.5),)},
        {"width": 10},
    ):
        with pytest.raises(UserError):
            SceneSpec(**kw)
    with pytest.raises(ConfigError, match="does not fit"):
        Scene(SceneSpec(width=640, height=360, tag_mm=400.0), travel_mm=SMALL)
    assert SceneSpec(fps=100, duration_s=2.0).frame_count == 200
    spec = SceneSpec(fps=100, exposure=0.4)
    assert spec.frame_time_s(3) == pytest.approx(0.03 + 0.002)
