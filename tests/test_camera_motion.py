"""Camera motion compensation against independent truth.

Analytic cases: fixed references on a plane projected through a distorted camera whose body
rotates and translates by a known motion (the renderer's convention, not the estimator's
parameters); the estimate is compared with that motion and the compensated plane positions
with the exact ones. Rendered cases (slow): the synthetic renderer's camera shake and its
world-coordinate truth, offline and live, with bad references.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvision.camera import CameraModel
from stvision.camera_motion import (
    ImageModel,
    estimate_camera_motion,
    fixed_points,
    inconsistent_references,
    plane_homographies,
)
from stvision.camera_motion.spectral import significance, wiener_smooth
from stvision.geometry import PlaneMapper, tag_object_points

CAM = CameraModel(
    1280,
    720,
    np.array([[1024.0, 0, 643.2], [0, 1024.0, 357.1], [0, 0, 1]]),
    np.array([-0.10, 0.04, 0.0006, -0.0004, 0.0]),
)
FS = 120.0
# plane: camera 2100 mm away, tilted 10 deg and panned -6 deg (the renderer's default view)
_R0 = (
    cv2.Rodrigues(np.array([0.0, 0.0, np.radians(1.0)]))[0]
    @ cv2.Rodrigues(np.array([np.radians(-10.0), 0.0, 0.0]))[0]
    @ cv2.Rodrigues(np.array([0.0, np.radians(-6.0), 0.0]))[0]
    @ np.diag([1.0, -1.0, -1.0])
)
_T0 = -_R0 @ (np.array([-150.0, 0.0, 0.0]) - 2100.0 * (_R0.T @ np.array([0, 0, 1.0])))
REFS = {"ground": (-456.0, -336.0), "ref1": (903.0, 590.0), "ref2": (-1129.0, 461.0)}
TARGETS = {"table": (0.0, -336.0), "floor1": (0.0, 0.0), "floor2": (0.0, 336.0)}


def body_motion(n: int, rot_mrad: float, trans_mm: float, seed: int = 0) -> np.ndarray:
    """``(n, 6)`` camera body rotation (rad) and centre displacement (mm): a ringing
    resonance near 9 Hz and a slow sway, per axis."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    out = np.zeros((n, 6))
    for k in range(6):
        a = (rot_mrad * 1e-3) if k < 3 else trans_mm
        f = rng.uniform(7.0, 11.0)
        out[:, k] = a * (
            np.sin(2 * np.pi * f * t + rng.uniform(0, 6))
            + 0.5 * np.sin(2 * np.pi * 0.4 * t + rng.uniform(0, 6))
        )
    return out


def shaken_pose(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera pose of the camera moved by ``m`` (body rotation, centre)."""
    Rd = cv2.Rodrigues(m[:3])[0]
    return cv2.Rodrigues(Rd.T @ _R0)[0].ravel(), Rd.T @ (_T0 - m[3:])


def project(points_mm: np.ndarray, m: np.ndarray) -> np.ndarray:
    rv, tv = shaken_pose(m)
    P = np.column_stack([points_mm, np.zeros(len(points_mm))])
    return CAM.project_world(P, rv, tv)


def tag_corners_mm(c: tuple[float, float], size: float = 120.0) -> np.ndarray:
    return tag_object_points(size)[:, :2] + np.asarray(c)


def observe(motion: np.ndarray, refs: dict, noise_px: float, seed: int = 1, corners=True):
    """The references' pixels (centre and corners) through the moving camera."""
    rng = np.random.default_rng(seed)
    n, R = len(motion), len(refs)
    uv = np.zeros((n, R, 2))
    cn = np.zeros((n, R, 4, 2))
    for i, m in enumerate(motion):
        for r, c in enumerate(refs.values()):
            cc = project(tag_corners_mm(c), m) + rng.normal(0, noise_px, (4, 2))
            cn[i, r] = cc
            uv[i, r] = project(np.array([c]), m)[0] + rng.normal(0, noise_px / 2, 2)
    return uv, (cn if corners else None), np.ones((n, R), bool)


def world(pts_mm: np.ndarray) -> np.ndarray:
    """Plane positions in the measurement's world frame (origin: the ground tag's centre)."""
    return np.asarray(pts_mm) - np.asarray(REFS["ground"])


def rest_relative(e: np.ndarray, n_rest: int = 30) -> np.ndarray:
    """Errors ``(N, ...)`` relative to their mean over the rest frames: displacement errors
    (the zero of the camera's motion is its mean pose over the rest frames)."""
    return e - e[:n_rest].mean(axis=0)


def mapper_at_rest() -> PlaneMapper:
    corners = np.stack([project(tag_corners_mm(REFS["ground"]), np.zeros(6))] * 3)
    return PlaneMapper.from_reference(CAM, corners, 120.0)


def motion_estimate(motion, refs, noise_px=0.01, corners=True, mode="auto", valid=None):
    mapper = mapper_at_rest()
    uv, cn, ok = observe(motion, refs, noise_px, corners=corners)
    if valid is not None:
        ok = valid
    rest = np.zeros(len(motion), bool)
    rest[:30] = True
    pts = fixed_points(list(refs), uv, cn, ok, rest, ImageModel(CAM), plane_G=mapper.plane_matrix())
    cov = np.broadcast_to(np.eye(2) * (noise_px / 2) ** 2, uv.shape + (2,)).copy()
    obs, w = pts.observe(uv, cn, cov, ok, list(refs))
    xy0 = ImageModel(CAM).normalise(project(np.array(list(TARGETS.values())), np.zeros(6)))
    cm = estimate_camera_motion(
        pts, np.arange(len(motion)) / FS, obs, w, pts.on_plane(xy0), mode=mode
    )
    return cm, mapper


def test_rest_homography_maps_a_moved_view_back_exactly():
    """A plane point seen by the moved camera maps to its true plane position (mm)."""
    from stvision.camera_motion.points import PARAMS

    assert PARAMS == ("rx", "ry", "rz", "tx", "ty", "tz")
    mapper = mapper_at_rest()
    G0 = mapper.plane_matrix()
    z_c = float(G0[2, 2])
    m = np.array([0.8e-3, -0.5e-3, 1.1e-3, 0.7, -0.4, 1.2])  # body motion
    # the same motion in the estimator's terms: points move by R^T, minus R^T c
    Rd = cv2.Rodrigues(m[:3])[0]
    p = np.concatenate([cv2.Rodrigues(Rd.T)[0].ravel(), -(Rd.T @ m[3:]) / z_c])
    pts = np.random.default_rng(3).uniform(-800, 800, (40, 2))
    uv = project(pts, m)
    hc = plane_homographies(p[None], G0, z_c)[0]
    # (the mapper's origin is the plane reference's centre)
    np.testing.assert_allclose(mapper.map_px(uv, hc), pts - REFS["ground"], atol=1e-6)
    # without the correction the same pixels are off by the camera's motion (~ mm)
    assert np.abs(mapper.map_px(uv) - (pts - REFS["ground"])).max() > 1.0
    np.testing.assert_allclose(mapper.map_px(uv, np.eye(3)), mapper.map_px(uv), atol=1e-9)


def test_full_motion_from_three_spread_tags():
    """Three tags' corners spread over the view give all six degrees of freedom."""
    motion = body_motion(480, 0.3, 0.3)
    cm, mapper = motion_estimate(motion, REFS, noise_px=0.01)
    assert cm.active and cm.model == "full"
    est = cm.camera_motion()  # mrad, mm
    truth = np.column_stack([1e3 * motion[:, :3], motion[:, 3:]])
    truth -= truth[:30].mean(axis=0)  # zero: the camera's mean over the rest frames
    err = np.sqrt(np.mean((est - truth) ** 2, axis=0))
    rms_t = truth.std(axis=0)
    # the well determined combinations (pan/tilt with sideways translation, roll, distance)
    # are close; rotation against translation separates by perspective only (noisier)
    assert np.all(err[[1, 2]] < 0.1 * rms_t[[1, 2]]) and err[5] < 0.25 * rms_t[5]
    assert np.all(err < 0.6 * rms_t)
    # compensated plane positions of the targets (what the measurement sees)
    hc = cm.homographies(mapper.plane_matrix())
    tg = np.array(list(TARGETS.values()))
    e = np.array(
        [mapper.map_px(project(tg, m), h) - world(tg) for m, h in zip(motion, hc, strict=True)]
    )
    assert np.sqrt(np.mean(rest_relative(e) ** 2)) < 0.01  # mm; uncompensated: ~0.3 mm
    e0 = rest_relative(np.array([mapper.map_px(project(tg, m)) - world(tg) for m in motion]))
    assert np.sqrt(np.mean(e0**2)) > 0.3


def test_one_tag_gives_a_similarity_and_its_centre_only_a_shift():
    motion = body_motion(480, 0.3, 0.3, seed=4)
    one = {"ground": REFS["ground"]}
    cm, _ = motion_estimate(motion, one, noise_px=0.01)
    assert cm.model == "similarity"
    cm2, _ = motion_estimate(motion, one, noise_px=0.01, corners=False)
    assert cm2.model == "shift"
    # a translation-warp tag reports rigidly shifted corners: they count as its centre
    uv, cn, ok = observe(motion[:60], one, 0.0)
    rigid = uv[:, :, None, :] + (cn[0, 0] - uv[0, 0])[None, None]
    pts = fixed_points(
        ["ground"], uv, rigid, ok, np.ones(60, bool), ImageModel(CAM), plane_G=np.eye(3)
    )
    assert pts.n_points == 1


@pytest.mark.slow
def test_still_camera_is_not_compensated():
    """Noise alone is never significant: no compensation, no added noise."""
    motion = np.zeros((480, 6))
    for seed in range(3):
        cm, _ = motion_estimate(motion, REFS, noise_px=0.02 + 0.01 * seed)
        assert not cm.active and cm.model == "none"
        assert np.all(cm.p == 0) and np.all(cm.valid)
        assert "still" in cm.summary()
    on, _ = motion_estimate(motion, REFS, noise_px=0.02, mode="on")
    assert on.active  # forced on: the references' noise is then applied


def test_off_measures_and_reports_but_does_not_compensate():
    motion = body_motion(360, 0.3, 0.3, seed=2)
    cm, _ = motion_estimate(motion, REFS, mode="off")
    assert not cm.active and cm.model == "full"
    s = cm.stats()
    assert 0.15 < s["rotation_mrad_rms"][0] < 0.6
    assert "NOT compensated" in cm.summary()
    meta = cm.metadata()
    assert meta["camera_motion_compensated"] == "false"
    assert 5.0 <= float(meta["camera_motion_dominant_hz"]) <= 12.0 or (
        float(meta["camera_motion_dominant_hz"]) < 1.0
    )


def test_glued_reference_is_named_and_excluded():
    """A "fixed" tag on the moving table breaks its consistency with the other two."""
    motion = body_motion(360, 0.3, 0.3, seed=5)
    refs = dict(REFS)
    mapper = mapper_at_rest()
    uv, cn, ok = observe(motion, refs, 0.01)
    # ref2 glued to a table moving 20 mm along x
    t = np.arange(len(motion)) / FS
    d = np.column_stack([20 * np.sin(2 * np.pi * 1.3 * t), np.zeros_like(t)])
    for i, m in enumerate(motion):
        c = np.asarray(refs["ref2"]) + d[i]
        cn[i, 2] = project(tag_corners_mm(tuple(c)), m)
        uv[i, 2] = project(c[None], m)[0]
    rest = np.arange(len(t)) < 30
    pts = fixed_points(list(refs), uv, cn, ok, rest, ImageModel(CAM), plane_G=mapper.plane_matrix())
    cov = np.broadcast_to(np.eye(2) * 1e-4, uv.shape + (2,)).copy()
    obs, w = pts.observe(uv, cn, cov, ok, list(refs))
    bad = inconsistent_references(pts, obs, w)
    assert list(bad) == ["ref2"] and "moves relative" in bad["ref2"]
    problems: list[str] = []
    xy0 = ImageModel(CAM).normalise(project(np.array(list(TARGETS.values())), np.zeros(6)))
    cm = estimate_camera_motion(pts, t, obs, w, pts.on_plane(xy0), problems=problems)
    assert "ref2" in cm.excluded and any("'ref2' excluded" in p for p in problems)
    assert cm.active and cm.references_used == ("ground", "ref1")
    # the glued tag does not drag the compensation: targets stay within 0.05 mm
    hc = cm.homographies(mapper.plane_matrix())
    tg = np.array(list(TARGETS.values()))
    e = np.array(
        [mapper.map_px(project(tg, m), h) - world(tg) for m, h in zip(motion, hc, strict=True)]
    )
    assert np.sqrt(np.mean(rest_relative(e) ** 2)) < 0.05
    # consistent references are never flagged
    uv2, cn2, _ = observe(motion, refs, 0.01)
    obs2, w2 = pts.observe(uv2, cn2, cov, ok, list(refs))
    assert inconsistent_references(pts, obs2, w2) == {}


def test_reference_that_moves_for_a_while_only_is_excluded():
    """A reference whose track latches onto something moving for the last sixth of the
    record (the specimen passing over it): diluted in the whole record's RMS, caught by the
    windowed test; the shaking camera alone flags nothing."""
    motion = body_motion(360, 0.3, 0.3, seed=6)
    refs = dict(REFS)
    mapper = mapper_at_rest()
    uv, cn, ok = observe(motion, refs, 0.01)
    t = np.arange(len(motion)) / FS
    late = t >= t[-1] * 5 / 6
    # 6 mm sideways (~3 px; the whole-record test alone misses it up to ~9 mm), ramped in
    # over 10 frames, then held with the latch
    d = np.zeros((len(t), 2))
    d[late, 0] = 6.0 * np.minimum(1.0, np.arange(late.sum()) / 10.0)
    for i, m in enumerate(motion):
        c = np.asarray(refs["ref2"]) + d[i]
        cn[i, 2] = project(tag_corners_mm(tuple(c)), m)
        uv[i, 2] = project(c[None], m)[0]
    rest = np.arange(len(t)) < 30
    pts = fixed_points(list(refs), uv, cn, ok, rest, ImageModel(CAM), plane_G=mapper.plane_matrix())
    cov = np.broadcast_to(np.eye(2) * 1e-4, uv.shape + (2,)).copy()
    obs, w = pts.observe(uv, cn, cov, ok, list(refs))
    assert list(inconsistent_references(pts, obs, w)) == ["ref2"]
    uv2, cn2, _ = observe(motion, refs, 0.01)
    obs2, w2 = pts.observe(uv2, cn2, cov, ok, list(refs))
    assert inconsistent_references(pts, obs2, w2) == {}


def test_occluded_and_lost_references():
    """References hidden for a while: the one left carries on (fewer degrees of freedom, a
    larger uncertainty);
    all hidden: the frames are invalid, not mapped with a stale pose."""
    motion = body_motion(480, 0.3, 0.3, seed=6)
    valid = np.ones((480, 3), bool)
    valid[150:250, 1:] = False  # ref1 and ref2 hidden for 0.8 s
    valid[300:330, :] = False  # every reference hidden
    cm, _ = motion_estimate(motion, REFS, valid=valid)
    assert cm.active
    assert not cm.valid[300:330].any() and cm.valid[:300].all() and cm.valid[330:].all()
    assert set(cm.frame_model[150:250]) == {"similarity"}
    # the uncertainty grows while a reference is hidden
    s_full = np.trace(cm.cov[100]), np.trace(cm.cov[200])
    assert s_full[1] > s_full[0]
    est = cm.camera_motion()
    truth = 1e3 * (motion[:, :3] - motion[:30, :3].mean(axis=0))
    err = np.sqrt(np.mean((est[150:250, 2] - truth[150:250, 2]) ** 2))
    stated = 1e3 * np.sqrt(np.mean(cm.cov[150:250, 2, 2]))
    assert err < 0.7 * truth[:, 2].std()  # the roll is still measured, from one tag
    assert 0.5 * stated < err < 2.0 * stated  # and right within its stated uncertainty


def test_significance_and_wiener_smoothing():
    rng = np.random.default_rng(0)
    n = 960
    t = np.arange(n) / FS
    fp = 0
    for seed in range(20):
        y = np.random.default_rng(seed).normal(0, 1.0, n)
        fp += significance(y, np.ones(n, bool), FS).significant
    assert fp == 0
    s = 0.5 * np.sin(2 * np.pi * 9.0 * t)  # SNR 0.125 per frame, all in one line
    y = s + rng.normal(0, 1.0, n)
    st = significance(y, np.ones(n, bool), FS)
    assert st.significant and abs(st.peak_hz - 9.0) < 0.5
    assert st.noise_var == pytest.approx(1.0, rel=0.15)
    ys, share = wiener_smooth(y, np.ones(n, bool), FS, st.noise_var)
    assert np.sqrt(np.mean((ys - s) ** 2)) < 0.35 * np.sqrt(np.mean((y - s) ** 2))
    assert 0 < share < 0.2


def test_off_plane_reference_tag_is_detected():
    """A reference tag 300 mm nearer the camera than the plane looks larger: flagged and
    its depth corrected."""
    motion = np.zeros((40, 6))
    mapper = mapper_at_rest()
    refs = {"ground": REFS["ground"], "ref1": REFS["ref1"]}
    uv, cn, ok = observe(motion, refs, 0.0)
    # ref1: a 120 mm tag at 0.85 of the depth looks like a 141 mm tag in the plane
    c = np.asarray(REFS["ref1"])
    big = tag_object_points(120.0 / 0.85)[:, :2] + c
    cn[:, 1] = project(big, np.zeros(6))
    problems: list[str] = []
    pts = fixed_points(
        list(refs),
        uv,
        cn,
        ok,
        np.ones(40, bool),
        ImageModel(CAM),
        plane_G=mapper.plane_matrix(),
        sizes_mm=[120.0, 120.0],
        problems=problems,
    )
    assert any("'ref1'" in p and "off the plane" in p for p in problems)
    z = pts.X0[pts.point_ref == 1, 2].mean() / pts.X0[pts.point_ref == 0, 2].mean()
    z_plane = np.mean(cv2.transform(np.array([[[*c, 0.0]]]), np.column_stack([_R0, _T0]))[0, 0, 2])
    z_ground = (_R0 @ [*REFS["ground"], 0.0] + _T0)[2]
    assert z == pytest.approx(0.85 * z_plane / z_ground, rel=0.02)


# ---------------------------------------------------------------------------- rendered
def _render(**changes):
    """Frames, truth rows, camera truth, camera and targets of a small rendered scene."""
    from stvision.synth.render import SynthSource
    from stvision.synth.scene import SceneSpec

    spec = SceneSpec(
        width=640,
        height=360,
        fps=FS,
        duration_s=2.5,
        noise_sigma=1.0,
        samples_per_px=2,
        seed=3,
        **changes,
    )
    src = SynthSource(spec)
    frames, truth, cam_truth = [], [], []
    for i in range(len(src)):
        fr, rows = src.frame(i)
        frames.append(fr)
        truth.append({r.target: r for r in rows})
        cam_truth.append(src.camera_truth(i))
    return frames, truth, np.array(cam_truth), spec.camera(), src.scene.targets_config()


def _extract(scene, mode="auto", **opts):
    from stvision.pipeline import ExtractOptions, run_offline
    from stvision.synth.sources import SyntheticSource
    from stvision.track import make_tracker

    frames, _, _, cam, cfg = scene
    return run_offline(
        SyntheticSource(frames=frames, grey=True),
        make_tracker(cfg, camera=cam),
        cfg,
        cam,
        options=ExtractOptions(camera_motion=mode, estimate=False, **opts),
    )


def _errors(scene, res, names=("table", "floor1", "floor2")) -> dict[str, float]:
    """RMS displacement error (mm) per target over its valid frames (truth from frame 0)."""
    truth = scene[1]
    out = {}
    for n in names:
        j = res.names.index(n)
        t = np.array([[r[n].x_mm, r[n].y_mm] for r in truth])
        ok = res.measured_valid[:, j]
        e = res.measured_mm[ok, j] - t[ok]
        out[n] = float(np.sqrt(np.mean(np.sum(e**2, axis=1) / 2)))
    return out


@pytest.fixture(scope="module")
def shaking3():
    from stvision.synth.shake import ShakeSpec

    return _render(extra_references=2, shake=ShakeSpec(0.3, 0.3))


@pytest.mark.slow
def test_rendered_shaking_camera_three_references(shaking3):
    """The renderer's camera shake is measured and removed: the targets come back to the
    world-coordinate truth (the uncompensated run beside it is several times worse)."""
    on = _extract(shaking3)
    off = _extract(shaking3, mode="off")
    e_on, e_off = _errors(shaking3, on), _errors(shaking3, off)
    meta = on.metadata
    assert meta["camera_motion_compensated"] == "true"
    assert meta["camera_motion_model"] in ("similarity", "full")
    for n in e_on:
        assert e_on[n] < 0.25 * e_off[n], (e_on, e_off)
        assert e_on[n] < 0.04 * 4  # mm (~0.04 px at 4 mm/px)
    # the reported rotation against the renderer's own camera motion (mrad RMS per axis)
    cam = shaking3[2][:, 2:5]
    true_rms = (cam - cam[:30].mean(axis=0)).std(axis=0)
    got = np.array([float(v) for v in meta["camera_motion_rotation_mrad_rms"].split()])
    np.testing.assert_allclose(got, true_rms, rtol=0.3)
    # the fixed references themselves stay put once compensated
    e_ref = _errors(shaking3, on, names=("ground", "ref1", "ref2"))
    assert max(e_ref.values()) < 0.1
    assert "camera motion compensated" in meta["camera_motion"]


@pytest.mark.slow
def test_rendered_still_camera_is_left_alone():
    """A still camera with three references: not compensated, bit-identical to off."""
    scene = _render(extra_references=2)
    on, off = _extract(scene), _extract(scene, mode="off")
    assert on.metadata["camera_motion_model"] == "none"
    assert "still" in on.metadata["camera_motion"]
    np.testing.assert_array_equal(on.measured_mm, off.measured_mm)
    np.testing.assert_array_equal(on.measured_cov_mm2, off.measured_cov_mm2)


@pytest.mark.slow
def test_rendered_glued_reference_and_lost_references():
    """A "fixed" tag glued to the table is named and excluded; when every reference is
    hidden the targets are invalid, not mapped with a stale pose."""
    from stvision.synth.shake import ShakeSpec

    scene = _render(
        extra_references=2,
        glued_references=("ref2",),
        shake=ShakeSpec(0.3, 0.3),
        occlusions=(("ground", 1.2, 1.5), ("ref1", 1.2, 1.5), ("ref2", 1.2, 1.5)),
    )
    res = _extract(scene)
    assert any("'ref2'" in p and "excluded" in p for p in res.problems), res.problems
    assert "ref2" in res.metadata["camera_motion_excluded"]
    t = res.t_s
    hidden = (t > 1.25) & (t < 1.45)
    j = [res.names.index(n) for n in ("table", "floor1", "floor2")]
    assert not res.measured_valid[np.ix_(hidden, j)].any()
    assert res.measured_valid[np.ix_(t < 1.1, j)].all()
    e = _errors(scene, res)
    assert max(e.values()) < 0.2  # mm, the uncompensated run is ~0.6 mm


@pytest.mark.slow
def test_live_pipeline_compensates_frame_by_frame(shaking3):
    """LivePipeline: the same compensation per frame (no estimator), against the truth."""
    from stvision.pipeline.live import LivePipeline, live_tracker_options
    from stvision.track import make_tracker

    frames, truth, _, cam, cfg = shaking3

    def run(mode):
        tr = make_tracker(cfg, camera=cam, refine=False, **live_tracker_options(cfg))
        pipe = LivePipeline(tr, cfg, cam, camera_motion=mode)
        fbs = [pipe.process(f) for f in frames]
        errs = []
        for n in ("table", "floor1", "floor2"):
            x = np.array([[fb.states[n].x_mm, fb.states[n].y_mm] for fb in fbs])
            tt = np.array([[r[n].x_mm, r[n].y_mm] for r in truth])
            ok = np.isfinite(x).all(axis=1)
            i0 = np.flatnonzero(ok)[0]
            late = ok & (np.arange(len(x)) > i0 + 2 * int(FS))  # after the first window
            e = (x[late] - x[i0]) - (tt[late] - tt[i0])
            errs.append(float(np.sqrt(np.mean(e**2))))
        return pipe, np.array(errs)

    pipe, e_on = run("auto")
    _, e_off = run("off")
    assert "compensated live" in pipe.camera_motion_summary()
    assert np.all(e_on < 0.35 * e_off), (e_on, e_off)


# ---------------------------------------------------------------------------- renderer
def test_shake_spectrum_rms_and_seed():
    """The shake has the requested RMS per axis, rings at a 5-15 Hz resonance, and the
    same seed gives the same motion."""
    from stvision.synth.shake import CameraShake, ShakeSpec

    sh = CameraShake(ShakeSpec(0.3, 0.5, sway_share=0.3), seed=7)
    t = np.arange(0, 400, 1 / 200)
    m = sh.motion(t)
    rms = np.sqrt(np.mean(m**2, axis=0))
    np.testing.assert_allclose(rms[:3], 0.3e-3, rtol=0.1)
    np.testing.assert_allclose(rms[3:], 0.5, rtol=0.1)
    assert np.all((sh.resonance_hz > 5 * 0.85) & (sh.resonance_hz < 15 * 1.15))
    f = np.fft.rfftfreq(len(t), 1 / 200)
    for k in range(6):
        P = np.abs(np.fft.rfft(m[:, k])) ** 2
        fr = sh.resonance_hz[k]
        res = P[(f > 0.8 * fr) & (f < 1.2 * fr)].sum()
        sway = P[(f > 0.05) & (f < 1.0)].sum()
        assert res / P.sum() == pytest.approx(0.7, abs=0.1)
        assert sway / P.sum() == pytest.approx(0.3, abs=0.1)
    again = CameraShake(ShakeSpec(0.3, 0.5), 7).motion(t[:50])
    np.testing.assert_allclose(again, m[:50], rtol=1e-12, atol=1e-15)
    other = CameraShake(ShakeSpec(0.3, 0.5), 8).motion(t[:50])
    assert np.abs(other - m[:50]).max() > 0.1 * np.abs(m[:50]).max()
    assert not CameraShake(ShakeSpec(), 7).active


@pytest.mark.slow
def test_rendered_shake_moves_the_image_as_the_shaken_pose_says():
    """Independent check of the renderer: the detector sees the fixed tag where the shaken
    camera projects it, not where the rest camera would."""
    import apriltag

    from stvision.synth.render import SynthSource
    from stvision.synth.scene import SceneSpec
    from stvision.synth.shake import ShakeSpec
    from stvision.track.apriltag_tracker import corners_from_detection

    spec = SceneSpec(
        width=640, height=360, duration_s=0.5, noise_sigma=0.0, shake=ShakeSpec(4.0, 4.0), seed=2
    )
    src = SynthSource(spec)
    det = apriltag.apriltag(spec.family, decimate=1.0, blur=0.0, refine_edges=True)
    sc = src.scene
    d_shaken, d_rest = [], []
    P = np.column_stack([sc.tag_corners_mm("ground"), np.zeros(4)])
    for i in range(0, 60, 3):
        rv, tv = sc.camera_pose(float(spec.frame_time_s(i)))
        pred = sc.camera.project_world(P, rv, tv)
        if np.abs(pred - sc.tag_corners_px("ground")).max() < 1.5:
            continue  # the shake passes near zero here
        fr, _ = src.frame(i)
        c = [corners_from_detection(d) for d in det.detect(fr.image) if d["id"] == 0][0]
        d_shaken.append(np.abs(c - pred).max())
        d_rest.append(np.abs(c - sc.tag_corners_px("ground")).max())
    assert len(d_shaken) >= 3
    assert max(d_shaken) < 0.25  # the detector's own corner accuracy
    assert min(d_rest) > 1.2


def test_synth_cli_camera_shake_and_references(tmp_path, capsys):
    from stvision.cli import main
    from stvision.targets import load_targets

    out = tmp_path / "s"
    code = main(
        [
            "synth",
            "-o",
            str(out),
            "--duration-s",
            "0.1",
            "--resolution",
            "640x360",
            "--camera-shake-mrad",
            "0.3",
            "--camera-shake-mm",
            "0.3",
            "--references",
            "2",
            "--no-progress",
            "--codec",
            "raw",
        ]
    )
    assert code == 0
    rows = np.loadtxt(out / "camera_motion.csv", delimiter=",", skiprows=1)
    assert rows.shape == (12, 8) and np.abs(rows[:, 2:]).max() > 0.01
    cfg = load_targets(out / "targets.yaml")
    assert [t.name for t in cfg.references] == ["ground", "ref1", "ref2"]
    assert cfg.reference.name == "ground"
    for bad, what in (
        (["--camera-shake-mrad", "-1"], "camera shake must be >= 0"),
        (["--references", "99"], "extra reference tags must be"),
        (["--glued-reference", "ref7"], "glued reference 'ref7'"),
    ):
        capsys.readouterr()
        assert main(["synth", "-o", str(tmp_path / "x"), "--duration-s", "0.1", *bad]) == 2
        assert what in capsys.readouterr().err


# ---------------------------------------------------------------------------- targets file
def test_targets_file_takes_several_references():
    from stvision.errors import ConfigError
    from stvision.targets import parse_targets

    data = {
        "family": "tag36h11",
        "targets": [
            {"name": "bolt", "template": {"center_px": [40, 60]}, "role": "reference"},
            {"name": "ground", "tag_id": 0, "size_mm": 120, "role": "reference"},
            {"name": "table", "tag_id": 1, "size_mm": 120},
            {"name": "wall", "tag_id": 9, "size_mm": 100, "role": "reference"},
        ],
    }
    cfg = parse_targets(data, "t.yaml")
    assert cfg.reference.name == "ground"  # the plane: the first reference tag
    assert [t.name for t in cfg.references] == ["ground", "bolt", "wall"]
    assert [t.name for t in cfg.moving] == ["table"]
    again = parse_targets(cfg.to_dict(), "again")
    assert [t.name for t in again.references] == ["ground", "bolt", "wall"]
    # template references only: fine in scale mode, an error naming the file otherwise
    only_tpl = {"targets": [data["targets"][0], data["targets"][2]]}
    with pytest.raises(ConfigError, match=r"t\.yaml: the references \(bolt\) include no tag"):
        parse_targets(only_tpl, "t.yaml")
    ok = parse_targets({**only_tpl, "scale_mm_per_px": 0.5}, "t.yaml")
    assert ok.reference is None and [t.name for t in ok.references] == ["bolt"]
    with pytest.raises(ConfigError, match="no target to measure besides the references"):
        parse_targets({"targets": [data["targets"][1], data["targets"][3]]}, "t.yaml")


# ---------------------------------------------------------------------------- real video
@pytest.mark.slow
def test_recorded_video_wall_references(shared_dir):
    """The recorded building video, with brick-wall templates as fixed references: the
    camera stands still (not compensated); the wall spots the model's swinging left column
    passes over are named and excluded, and their own tracks confirm it (they moved)."""
    from pathlib import Path

    import yaml

    from stvision.pipeline import ExtractOptions, run_offline
    from stvision.sources import open_source
    from stvision.targets import parse_targets
    from stvision.track import make_tracker

    frames = shared_dir / "datasets" / "building-model-4storey" / "frames"
    if not frames.is_dir():
        pytest.skip("recorded video not available")
    repo = Path(__file__).resolve().parents[1]
    data = yaml.safe_load((repo / "datasets" / "building-model-4storey.targets.yaml").read_text())
    data["targets"] = [t for t in data["targets"] if t["name"].startswith(("floor2", "floor4"))]
    # well-textured brick corners of frame 1 (cv2.cornerMinEigenVal maxima, moved to where
    # the 40 px patch constrains both directions: the tracker refuses an edge); names
    # without "_" so that the tracker does not search them as one rigid group
    walls = {
        "wall1": (44, 222),
        "wall2": (54, 753),
        "wall3": (54, 1075),
        "wall4": (1214, 969),
    }
    for n, c in walls.items():
        data["targets"].append(
            {"name": n, "template": {"center_px": list(c), "size_px": 40}, "role": "reference"}
        )
    cfg = parse_targets(data, "building")
    with open_source(str(frames), fps=20.0, grey=True) as src:
        res = run_offline(
            src,
            make_tracker(cfg),
            cfg,
            None,
            options=ExtractOptions(estimate=False, max_frames=300),
        )
    meta = res.metadata
    assert meta["camera_motion_model"] == "none" and "still" in meta["camera_motion"]
    excluded = set(res.camera_motion.excluded)
    kept = set(res.camera_motion.references_used)
    # the model's left column swings over wall2 from frame ~220 on (its track latches on)
    assert {"wall1", "wall4"} <= kept and "wall2" in excluded

    def ptp(n):
        j = res.names.index(n)
        x = res.measured_mm[res.measured_valid[:, j], j, 0]
        return float(np.ptp(x))

    assert min(ptp(n) for n in excluded) > 3 * max(ptp(n) for n in ("wall1", "wall4"))
    for n in ("wall1", "wall4"):  # px (scale 1 mm/px): brick corners in JPEG frames
        j = res.names.index(n)
        assert np.std(res.measured_mm[res.measured_valid[:, j], j, 0]) < 0.5
