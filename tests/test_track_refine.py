"""Sub-pixel tag corners: the model fit (track/model_fit.py) against render truth."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.track.model_fit import blurred_pattern, fit_tag_model, tag_code_cells

SMALL = {"table": (-3.0, 3.0, -3.0, 3.0)}


def _scene(px: float, blur: float, noise: float, seed: int = 0):
    from stvision.synth.scene import Scene, SceneSpec

    width = 640
    tag_mm = px / (28.0 / 150.0 * width / 480)
    spec = SceneSpec(
        width=width,
        height=480,
        targets=(("ground", 0), ("table", 1)),
        tag_mm=tag_mm,
        psf_px=blur,
        noise_sigma=noise,
        samples_per_px=3,
        gain_drift=0.0,
        seed=seed,
    )
    return Scene(spec, travel_mm=SMALL)


def _detect(img):
    import apriltag

    from stvision.track.apriltag_tracker import corners_from_detection

    det = apriltag.apriltag("tag36h11", threads=1, maxhamming=1, decimate=2.0, blur=0.8)
    return {int(d["id"]): corners_from_detection(d) for d in det.detect(img)}


def _radial(c: np.ndarray, truth: np.ndarray) -> np.ndarray:
    cen = truth.mean(axis=0)
    u = (truth - cen) / np.linalg.norm(truth - cen, axis=1, keepdims=True)
    return np.sum((c - truth) * u, axis=1)


def test_code_cells():
    from stvision.tags import tag_cells

    c = tag_code_cells("tag36h11", 7)
    assert c.shape == (8, 8)
    assert np.all(c[0] == 0) and np.all(c[:, -1] == 0)  # black border
    np.testing.assert_array_equal(c, tag_cells("tag36h11", 7))
    assert tag_code_cells("tag25h9", 3).shape == (7, 7)
    assert tag_code_cells("tagCircle21h7", 0) is None
    assert tag_code_cells("tag36h11", 100000) is None


def _dense_pattern(B: np.ndarray, u: np.ndarray, v: np.ndarray, sigma: float) -> np.ndarray:
    """Reference for :func:`blurred_pattern`: the same sums over every cell."""
    from scipy.special import ndtr

    n = B.shape[0]

    def funcs(x):
        t = (x[:, None] - np.arange(n + 1)[None, :]) / sigma
        P = ndtr(t)
        D = np.exp(-0.5 * t * t) / np.sqrt(2.0 * np.pi)
        tD = t * D
        return (
            P[:, :-1] - P[:, 1:],
            (D[:, :-1] - D[:, 1:]) / sigma,
            (tD[:, 1:] - tD[:, :-1]) / sigma,
        )

    fu, du, su = funcs(u)
    fv, dv, sv = funcs(v)
    return np.stack(
        [
            1.0 - np.sum((fv @ B) * fu, axis=1),
            -np.sum((fv @ B) * du, axis=1),
            -np.sum((dv @ B) * fu, axis=1),
            -np.sum((sv @ B) * fu + (fv @ B) * su, axis=1),
        ]
    )


def test_model_matches_dense_and_finite_differences():
    B = 1.0 - tag_code_cells("tag36h11", 5)
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.8, 8.8, 3000)
    v = rng.uniform(-0.8, 8.8, 3000)
    for sigma in (0.05, 0.2, 0.5):
        S = blurred_pattern(B, u, v, sigma)
        dense = _dense_pattern(B, u, v, sigma)
        np.testing.assert_allclose(S[0], dense[0], atol=1e-5)  # 4.5-sigma window cut-off
        np.testing.assert_allclose(S[1:], dense[1:], atol=1e-4 / sigma)
        e = 1e-6
        M = blurred_pattern
        fd = [
            (M(B, u + e, v, sigma)[0] - M(B, u - e, v, sigma)[0]) / (2 * e),
            (M(B, u, v + e, sigma)[0] - M(B, u, v - e, sigma)[0]) / (2 * e),
            (M(B, u, v, sigma + e)[0] - M(B, u, v, sigma - e)[0]) / (2 * e),
        ]
        for k in range(3):
            np.testing.assert_allclose(S[k + 1], fd[k], atol=2e-4 / sigma)


@pytest.mark.parametrize(("px", "blur", "noise"), [(28, 1.0, 2.0), (38, 1.5, 3.0), (75, 0.6, 1.5)])
def test_corner_bias_against_render_truth(px, blur, noise):
    sc = _scene(px, blur, noise)
    rng = np.random.default_rng(3)
    rad, err = [], []
    for i in range(3):
        d = rng.uniform(-1.0, 1.0, 2)
        img = sc.render(0.0, {"table": d[None]}, rng=np.random.default_rng([5, i]))
        truth = {0: sc.tag_corners_px("ground"), 1: sc.tag_corners_px("table", d)}
        found = _detect(img)
        assert set(found) == {0, 1}
        for tag_id, c0 in found.items():
            res = fit_tag_model(img, c0, tag_id, "tag36h11", sc.camera)
            assert res is not None
            rad.extend(_radial(res.corners_px, truth[tag_id]))
            err.append(res.corners_px - truth[tag_id])
            # the centre is the image of the tag centre
            cen = sc.target_center_px(
                "ground" if tag_id == 0 else "table", (0, 0) if tag_id == 0 else d
            )
            assert np.linalg.norm(res.center_px - cen) < 0.03
            assert np.all(np.linalg.eigvalsh(res.cov_px2) > 0)
    rms = float(np.sqrt(np.mean(np.sum(np.square(err), axis=-1))))
    assert abs(np.mean(rad)) < 0.01, np.mean(rad)  # edge fits of the border: 0.1-0.6 px outward
    assert rms < 0.04, rms


def test_rotation_follows_the_callers_corner_order():
    sc = _scene(38, 0.8, 2.0)
    img = sc.render(0.0, {}, rng=np.random.default_rng(1))
    c0 = _detect(img)[0]
    truth = sc.tag_corners_px("ground")
    for k in range(4):
        res, info = fit_tag_model(
            img, np.roll(c0, k, axis=0), 0, camera=sc.camera, return_info=True
        )
        assert res is not None and info is not None
        assert np.abs(res.corners_px - np.roll(truth, k, axis=0)).max() < 0.05


def test_rejections():
    sc = _scene(38, 0.8, 2.0)
    img = sc.render(0.0, {}, rng=np.random.default_rng(2))
    c0 = _detect(img)[0]
    assert fit_tag_model(img, c0, 0, camera=sc.camera) is not None
    assert fit_tag_model(img, c0, 17, camera=sc.camera) is None  # another tag's code
    assert fit_tag_model(img, c0, 0, family="tagStandard41h12") is None
    assert fit_tag_model(img, c0 - c0.min(axis=0) - 2.0, 0) is None  # leaves the image
    occ = img.copy()
    x0, y0 = np.floor(c0.min(axis=0)).astype(int)
    x1, y1 = np.ceil(c0.max(axis=0)).astype(int)
    occ[y0 : (y0 + y1) // 2, x0 : x1 + 1] = 120  # half the tag hidden
    assert fit_tag_model(occ, c0, 0, camera=sc.camera) is None


@pytest.mark.slow
def test_extract_scale_error_small_tags(tmp_path, capsys):
    """End to end on ~28 px tags: the displacement's scale error in mm (edge fits: about -3 %)."""
    from stvision.cli import main
    from stvision.sinks.csv import read_result_csv
    from stvision.synth.render import render_scene
    from stvision.synth.scene import SceneSpec

    d = tmp_path / "scene"
    render_scene(
        SceneSpec(width=480, height=320, fps=30, duration_s=1.0, samples_per_px=2),
        d,
        progress=False,
    )
    out = tmp_path / "r.csv"
    args = ["extract", str(d / "video.mkv"), "--camera", str(d / "camera.yaml")]
    args += ["--targets", str(d / "targets.yaml"), "-o", str(out), "--positions", "measured"]
    assert main(args) == 0
    capsys.readouterr()
    res, tru = read_result_csv(out), read_result_csv(d / "truth.csv")
    for name in ("table", "floor1", "floor2"):
        r, t = res[name], tru[name]
        assert np.all(r["valid"] == 1)
        e = r["x_mm"] - t["x_mm"]
        (scale, _dt), *_ = np.linalg.lstsq(np.c_[t["x_mm"], t["vx_mm_s"]], e, rcond=None)
        assert abs(scale) < 0.003, (name, scale)
