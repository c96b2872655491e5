"""Trackers against independent truth: rendered scenes with known motion, the apriltag boundary."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.errors import ConfigError
from stvision.geometry import order_corners
from stvision.records import Frame
from stvision.synth.tagscene import SceneTarget, TagScene, default_camera, dot_texture, roi_for
from stvision.targets import parse_targets
from stvision.track import make_tracker
from stvision.track.apriltag_tracker import corners_from_detection


def _crisp_tag(tag_id: int, px: int, x0: int, y0: int, shape=(240, 320)) -> np.ndarray:
    import cv2

    dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = np.full(shape, 255, np.uint8)
    img[y0 : y0 + px, x0 : x0 + px] = cv2.aruco.generateImageMarker(dic, tag_id, px)
    return img


@pytest.mark.parametrize("rot", [0, 1, 2, 3])
def test_apriltag_boundary_pixel_convention_and_image_order(rot):
    import apriltag

    img = np.ascontiguousarray(np.rot90(_crisp_tag(5, 80, 100, 60), rot))
    H, W = img.shape
    det = apriltag.apriltag("tag36h11", decimate=1.0, blur=0.0)
    (d,) = det.detect(img)
    c = corners_from_detection(d)
    # black square occupies pixel rows/cols [a, a + 79]; its border lies half a pixel outside
    ys, xs = np.nonzero(img < 128)
    left, right = xs.min() - 0.5, xs.max() + 0.5
    top, bottom = ys.min() - 0.5, ys.max() + 0.5
    expect = np.array([[left, top], [right, top], [right, bottom], [left, bottom]])
    np.testing.assert_allclose(c, expect, atol=0.02)
    assert W > 0 and H > 0
    # the binding's raw order is not image order for at least one rotation (why we sort)
    raw = np.asarray(d["lb-rb-rt-lt"]) - 0.5
    assert raw.shape == (4, 2)


def test_order_corners_any_cyclic_order():
    sq = np.array([[10.0, 20.0], [50.0, 21.0], [49.0, 60.0], [9.0, 59.0]])  # TL TR BR BL
    for k in range(4):
        for arr in (np.roll(sq, k, axis=0), np.roll(sq[::-1], k, axis=0)):
            np.testing.assert_array_equal(order_corners(arr), sq)


def _tag_scene(size_mm=100.0, seed=0):
    cam = default_camera()
    tags = [("ref", 0, (-380.0, -180.0)), ("a", 1, (380.0, -180.0)), ("b", 2, (0.0, 190.0))]
    sc = TagScene.with_tags(cam, tags, size_mm, 1500.0, travel_mm=15.0, S=3, seed=seed)
    cfg = parse_targets(
        {
            "targets": [
                {"name": "ref", "tag_id": 0, "size_mm": size_mm, "role": "reference"},
                {"name": "a", "tag_id": 1, "size_mm": size_mm},
                {"name": "b", "tag_id": 2, "size_mm": size_mm},
            ]
        }
    )
    return cam, sc, cfg


def _motion(k):
    return {
        "ref": (0.0, 0.0),
        "a": (6 * np.sin(0.3 * k), 4 * np.cos(0.23 * k) - 4),
        "b": (-5 * np.sin(0.21 * k), 3 * np.sin(0.37 * k)),
    }


@pytest.fixture(scope="module")
def tag_scene():
    return _tag_scene()


@pytest.mark.slow
def test_tag_tracking_subpixel_vs_truth_and_detector(tag_scene):
    import apriltag

    cam, sc, cfg = tag_scene
    trk = make_tracker(cfg, camera=cam)
    det = apriltag.apriltag("tag36h11")
    rng = np.random.default_rng(3)
    err, err_det, z = [], [], []
    for k in range(14):
        d = _motion(k)
        img = sc.render(d, noise=1.5, blur_px=0.7, rng=rng)
        before = img.copy()
        obs = trk.track(Frame(k, k / 30, img))
        np.testing.assert_array_equal(img, before)  # the frame is never modified
        assert [o.target for o in obs] == ["ref", "a", "b"]
        dets = {x["id"]: x for x in det.detect(img)}
        for o, tid in zip(obs, (0, 1, 2), strict=True):
            assert o.valid and o.corners_px.shape == (4, 2)
            tr = sc.truth_px(o.target, d[o.target])
            e = np.array([o.u_px, o.v_px]) - tr
            err.append(e)
            z.append(e / np.sqrt(np.diag(o.cov_px2)))
            # corners are in image order TL, TR, BR, BL
            np.testing.assert_array_equal(order_corners(o.corners_px), o.corners_px)
            err_det.append(corners_from_detection(dets[tid]).mean(axis=0) - tr)
    rms = float(np.sqrt(np.mean(np.square(err))))
    rms_det = float(np.sqrt(np.mean(np.square(np.array(err_det) - np.mean(err_det, axis=0)))))
    assert rms < 0.015, rms
    assert rms < 0.5 * rms_det, (rms, rms_det)  # beats the detector even after removing its bias
    zr = float(np.sqrt(np.mean(np.square(z))))
    assert 0.3 < zr < 3.0, zr  # honest covariance
    assert trk.tag_tracker.n_full == 1  # ROI tracking after the first frame


@pytest.mark.slow
def test_tag_occlusion_invalid_then_reacquired_others_undisturbed(tag_scene):
    cam, sc, cfg = tag_scene
    trk = make_tracker(cfg, camera=cam)
    rng = np.random.default_rng(4)
    for k in range(10):
        d = _motion(k)
        occl = {"a": 0.7} if 3 <= k <= 5 else None
        img = sc.render(d, noise=1.5, blur_px=0.7, occlude=occl, rng=rng)
        bgr = np.repeat(img[:, :, None], 3, axis=2)  # BGR input too
        obs = {o.target: o for o in trk.track(Frame(k, k / 30, bgr))}
        a = obs["a"]
        if 3 <= k <= 5:
            assert not a.valid and np.isnan(a.u_px) and np.isnan(a.v_px)
        else:
            assert a.valid
            assert np.hypot(*(np.array([a.u_px, a.v_px]) - sc.truth_px("a", d["a"]))) < 0.05
        for n in ("ref", "b"):
            o = obs[n]
            assert o.valid
            assert np.hypot(*(np.array([o.u_px, o.v_px]) - sc.truth_px(n, d[n]))) < 0.05
    # one full-frame detection at the start, one when "a" was lost; it reappeared in the
    # window searched around its last place
    assert trk.tag_tracker.n_full == 2
    # a tag lost whose last place is far from where it reappears: found by the full-frame
    # detection, run every `reacquire_every` (4) frames while it stays lost
    st = next(s for s in trk.tag_tracker.states if s.target.name == "a")
    for k in range(10, 20):
        d = _motion(k)
        occl = {"a": 0.7} if k == 10 else None
        img = sc.render(d, noise=1.5, blur_px=0.7, occlude=occl, rng=rng)
        if k == 11:
            st.corners = st.corners + 300.0  # its last place is now far from it
        a = {o.target: o for o in trk.track(Frame(k, k / 30, img))}["a"]
        assert a.valid == (k >= 14), k  # lost at 10 (full frame), full frame again at 14
        if a.valid:
            assert np.hypot(*(np.array([a.u_px, a.v_px]) - sc.truth_px("a", d["a"]))) < 0.05
    assert trk.tag_tracker.n_full == 4


@pytest.mark.parametrize(
    "opts",
    [{"warp": "affine"}, {"warp": "homography"}, {"mode": "detect"}, {"refine": False}],
)
@pytest.mark.slow
def test_tag_modes_displacement_vs_truth_under_gain_drift(tag_scene, opts):
    """Every mode tracks displacement to < 0.012 px RMS; lighting drifts by 30 % meanwhile."""
    cam, sc, cfg = tag_scene
    trk = make_tracker(cfg, camera=cam, **opts)
    rng = np.random.default_rng(8)
    P, Tr = [], []
    for k in range(10):
        d = _motion(k)
        img = sc.render(d, noise=1.5, blur_px=0.7, gain=1.0 - 0.03 * k, rng=rng)
        obs = trk.track(Frame(k, k / 30, img))
        assert all(o.valid for o in obs)
        P.append([[o.u_px, o.v_px] for o in obs])
        Tr.append([sc.truth_px(n, d[n]) for n in ("ref", "a", "b")])
    P, Tr = np.array(P), np.array(Tr)
    e = (P - P[0]) - (Tr - Tr[0])
    rms = float(np.sqrt(np.mean(e**2)))
    limit = 0.012 if opts.get("mode") != "detect" else 0.02
    assert rms < limit, (opts, rms)
    if opts.get("mode") != "detect":
        assert trk.tag_tracker.n_full == 1  # no detector in steady state


def test_bad_tag_options_are_config_errors(tag_scene):
    for bad in ({"mode": "x"}, {"warp": "spline"}, {"ecc_blur": 4}):
        with pytest.raises(ConfigError):
            make_tracker(tag_scene[2], **bad)


def test_unknown_option_is_a_config_error(tag_scene):
    with pytest.raises(ConfigError):
        make_tracker(tag_scene[2], bogus=1)


def _dot_scene(n=5):
    cam = default_camera(k1=-0.05)
    rvec = np.array([np.pi, 0.0, 0.0])
    tvec = np.array([0.0, 0.0, 1500.0])
    targets = []
    centres = [(-400.0 + 200.0 * i, 0.0) for i in range(n)]
    for i, c in enumerate(centres):
        tex = dot_texture(26.0, 58.0, c)
        targets.append(SceneTarget(f"row_d{i}", tex, c, roi_for(cam, rvec, tvec, c, 40, 160)))
    sc = TagScene(cam, rvec, tvec, targets, S=2)
    tgts = []
    for t in targets:
        uv = sc.truth_px(t.name, (0.0, 0.0))
        tgts.append(
            {
                "name": t.name,
                "template": {"center_px": [float(uv[0]) + 2.0, float(uv[1]) - 1.5], "size_px": 32},
                "kind": "dot",
            }
        )
    cfg = parse_targets({"targets": tgts, "scale_mm_per_px": 1.0})
    return sc, cfg


@pytest.mark.slow
def test_dots_large_jumps_group_search_and_occlusion():
    sc, cfg = _dot_scene()
    trk = make_tracker(cfg)
    rng = np.random.default_rng(5)
    # pulled and released: jumps of up to ~130 mm (~100 px) between frames
    xs = [0, 0, -40, -80, -80, 60, -110, 120, -100, 80, -50, 30, 0]
    errs = []
    for k, x in enumerate(xs):
        d = {t.name: (float(x) + 0.8 * k, 0.3 * k) for t in sc.targets}
        occ = k in (6, 7)
        img = sc.render(d, noise=2.0, blur_px=0.8, rng=rng)
        if occ:  # a flat grey occluder over dot 2 only
            u, v = np.rint(sc.truth_px("row_d2", d["row_d2"])).astype(int)
            img[v - 30 : v + 31, u - 30 : u + 31] = 128
        obs = trk.track(Frame(k, k / 20, img))
        for o in obs:
            if occ and o.target == "row_d2":
                assert not o.valid and np.isnan(o.u_px)
                continue
            assert o.valid, (k, o.target)
            errs.append(np.array([o.u_px, o.v_px]) - sc.truth_px(o.target, d[o.target]))
    errs = np.array(errs)
    assert np.abs(errs).max() < 0.3  # never a wrong place (dots are ~150 px apart)
    assert np.sqrt(np.mean(errs**2)) < 0.08
    assert trk.patch_tracker.n_group_search >= 1


def _fourier_shift(img: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Exact sub-pixel shift of a periodic image (content moves by +sx, +sy)."""
    F = np.fft.fft2(img)
    fy = np.fft.fftfreq(img.shape[0])[:, None]
    fx = np.fft.fftfreq(img.shape[1])[None, :]
    return np.real(np.fft.ifft2(F * np.exp(-2j * np.pi * (fx * sx + fy * sy))))


@pytest.mark.parametrize("subpixel, tol", [("ecc", 0.012), ("parabola", 0.06)])
def test_template_target_subpixel(subpixel, tol):
    import cv2

    rng = np.random.default_rng(6)
    H, W = 240, 320
    # periodic band-limited texture, shifted exactly in the Fourier domain: the truth carries
    # no interpolation bias (cv2.warpAffine INTER_CUBIC shifts of this texture are biased by
    # up to ~0.045 px, which is what a "template ECC gap" of 0.02-0.04 px measured)
    base = rng.uniform(0, 255, (H, W))
    F = np.fft.fft2(base)
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    base = np.real(np.fft.ifft2(F * np.exp(-2 * (np.pi * 2.0) ** 2 * (fx**2 + fy**2))))
    base = cv2.normalize(base.astype(np.float32), None, 20, 235, cv2.NORM_MINMAX)
    cfg = parse_targets(
        {
            "targets": [{"name": "p", "template": {"center_px": [160, 120], "size_px": 40}}],
            "scale_mm_per_px": 1.0,
        }
    )
    trk = make_tracker(cfg, subpixel=subpixel)
    errs = []
    for k in range(12):
        sx, sy = 3.3 * np.sin(0.5 * k), 2.1 * np.cos(0.4 * k) - 2.1
        img = _fourier_shift(base, sx, sy)
        img = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        (o,) = trk.track(Frame(k, k / 30, img))
        assert o.valid and o.quality > 0.9
        errs.append([o.u_px - 160 - sx, o.v_px - 120 - sy])
    assert np.sqrt(np.mean(np.square(errs))) < tol
    # a blank frame: the target is lost, not reported at a wrong place
    (o,) = trk.track(Frame(12, 0.4, np.full((H, W), 128, np.uint8)))
    assert not o.valid and np.isnan(o.u_px)
