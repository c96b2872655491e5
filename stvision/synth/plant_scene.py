"""Camera frames of the default shake-table scene, rendered from a simulated plant's motion.

:class:`PlantScene` prepares the renderer's default scene (:class:`~stvision.synth.scene.SceneSpec`:
1280x720, its camera pose and distortion, the tags ``ground``, ``table``, ``floor1``,
``floor2``) with target regions sized for the plant's travel (the table over
``+-stroke_mm``, the floors over ``+-(stroke_mm + drift_mm)``), and renders frame ``k`` from
the plant's sampled history: the rows ``(t_s, d_mm, v_mm_s, d1_mm, v1_mm_s, d2_mm, v2_mm_s)``
of the last few control periods. The table and floor displacements at the renderer's
sub-exposure times (motion blur) are cubic Hermite interpolations of the sampled
displacement and velocity.

Rendering modes (``render``):

``"roi"`` (for speed)
    Full-resolution grey frames in which only the target regions are re-rendered: every
    frame is the renderer's noise-free radiance (:meth:`Scene.render_float`, with the
    lighting drift) plus fresh Gaussian sensor noise (``noise_sigma``) inside boxes that
    cover each tag over its travel with a tracker's ROI margin, and the reference tag;
    outside the boxes the pixels are those of a full render at rest (frozen noise). A
    tracker sees every pixel it looks at rendered and noisy as in ``"full"``; only pixels
    no ROI ever reads are not redrawn.
``"full"``
    :meth:`Scene.render` for every frame (noise over the whole frame).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from stvision.errors import UserError

__all__ = ["MOVING", "BeyondTravel", "PlantScene"]

#: The moving tags, in the order of the history rows' (d, v) pairs.
MOVING = ("table", "floor1", "floor2")

# A prepared scene costs ~2 s; keep the last few (keyed by spec and travel).
_SCENES: dict[Any, Any] = {}


class BeyondTravel(UserError):
    """A tag moved beyond the travel the scene's target regions were prepared for."""


def _prepared_scene(spec: Any, travel: dict[str, tuple[float, float, float, float]]) -> Any:
    from stvision.synth.scene import Scene

    key = (spec, tuple(sorted(travel.items())))
    sc = _SCENES.get(key)
    if sc is None:
        if len(_SCENES) >= 4:
            _SCENES.pop(next(iter(_SCENES)))
        sc = _SCENES[key] = Scene(spec, travel_mm=travel)
    return sc


class PlantScene:
    """The default scene, rendered from a plant's sampled motion (see the module docstring).

    Parameters
    ----------
    fps : float
        Camera frame rate, frames/s.
    exposure : float
        Exposure as a fraction of the frame interval.
    seed : int
        Seed of the scene (textures) and of the per-frame sensor noise.
    samples_per_px : int
        Renderer rays per pixel along each axis in target regions.
    stroke_mm, drift_mm : float
        Travel the target regions cover (see the module docstring).
    render : {"roi", "full"}
        Rendering mode.
    spec_changes : mapping, optional
        Further :class:`~stvision.synth.scene.SceneSpec` fields (e.g. ``noise_sigma``).

    Attributes
    ----------
    spec : SceneSpec
    scene : Scene
        The prepared renderer (shared between instances with the same spec and travel).
    camera : CameraModel
        The scene's true camera.
    targets : TargetsConfig
        The scene's targets file.
    travel_mm : dict
        Per moving tag: ``(x_min, x_max, y_min, y_max)`` in mm.
    """

    def __init__(
        self,
        fps: float,
        *,
        exposure: float,
        seed: int,
        samples_per_px: int,
        stroke_mm: float,
        drift_mm: float,
        render: str = "roi",
        spec_changes: Mapping[str, Any] | None = None,
    ) -> None:
        from scipy.special import ndtri

        from stvision.synth.scene import SceneSpec

        kw = {"fps": fps, "exposure": exposure, "seed": seed}
        kw["samples_per_px"] = samples_per_px
        kw.update(spec_changes or {})
        self.spec = SceneSpec(**kw)
        self.seed = int(seed)
        self.render_mode = render
        s, f = stroke_mm, stroke_mm + drift_mm
        travel = {"table": (-s, s, -1.0, 1.0), "floor1": (-f, f, -1.0, 1.0)}
        travel["floor2"] = travel["floor1"]
        self.travel_mm = travel
        self.scene = _prepared_scene(self.spec, travel)
        self.camera = self.scene.camera
        self.targets = self.scene.targets_config()
        self._halves = self._box_halves()
        q = (np.arange(1 << 16) + 0.5) / (1 << 16)
        g = ndtri(q)
        self._ntab = (g / g.std()).astype(np.float32)  # equiprobable N(0, 1) quantiles
        self._base: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the frozen background of ``"roi"`` mode (drawn again with the next frame)."""
        self._base = None

    def _box_halves(self) -> dict[str, tuple[float, float, float, float]]:
        """Per tag: pixel extents of a tracker's region around the tag's centre.

        ``(left, right, up, down)`` distances from the centre (at rest) to the edges of a
        box that covers the tag's border plus a tracker's ROI margin (``max(0.6 edge,
        12 px)`` plus half a frame of motion), with slack.
        """
        sc = self.scene
        out = {}
        for name, _ in self.spec.targets:
            c = sc.tag_corners_px(name)
            m = sc.target_center_px(name)
            edge = float(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).mean())
            mg = 0.75 * edge + 16.0
            out[name] = (
                m[0] - c[:, 0].min() + mg,
                c[:, 0].max() - m[0] + mg,
                m[1] - c[:, 1].min() + mg,
                c[:, 1].max() - m[1] + mg,
            )
        return out

    def _boxes(self, disp: Mapping[str, np.ndarray]) -> list[tuple[int, int, int, int]]:
        """Pixel boxes (x0, y0, x1, y1) that a tracker ROI may read in this frame."""
        sc = self.scene
        w, h = self.spec.width, self.spec.height
        out = []
        for name, (left, right, up, down) in self._halves.items():
            d = disp.get(name)
            d = (0.0, 0.0) if d is None else (float(d[:, 0].mean()), float(d[:, 1].mean()))
            m = sc.target_center_px(name, d)
            x0 = max(0, int(m[0] - left))
            x1 = min(w, int(math.ceil(m[0] + right)) + 1)
            y0 = max(0, int(m[1] - up))
            y1 = min(h, int(math.ceil(m[1] + down)) + 1)
            if x1 > x0 and y1 > y0:
                out.append((x0, y0, x1, y1))
        return out

    @staticmethod
    def positions(history: Sequence[tuple], ts: np.ndarray) -> dict[str, np.ndarray]:
        """Displacements (n, 2) of the moving tags at times ``ts`` (Hermite interpolation).

        ``history``: at least two rows ``(t_s, d_mm, v_mm_s, d1_mm, v1_mm_s, d2_mm,
        v2_mm_s)`` in time order.
        """
        h = history
        t = np.array([r[0] for r in h])
        i = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(t) - 2)
        t0, t1 = t[i], t[i + 1]
        hh = t1 - t0
        s = np.clip((ts - t0) / hh, 0.0, 1.0)
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s * s * (3 - 2 * s)
        h11 = s * s * (s - 1)
        rows = np.array([r[1:] for r in h])  # (m, 6): d, v of table, floor1, floor2
        out = {}
        for j, name in enumerate(MOVING):
            p0, p1 = rows[i, 2 * j], rows[i + 1, 2 * j]
            v0, v1 = rows[i, 2 * j + 1], rows[i + 1, 2 * j + 1]
            x = h00 * p0 + h10 * hh * v0 + h01 * p1 + h11 * hh * v1
            out[name] = np.column_stack([x, np.zeros_like(x)])
        return out

    def render(self, k: int, t0_s: float, history: Sequence[tuple] | None) -> np.ndarray:
        """Frame ``k`` (grey, uint8) whose exposure starts at ``t0_s``.

        ``history`` (see :meth:`positions`) must cover the exposure; ``None`` renders the
        tags at rest. The sensor noise is seeded by ``(seed, k)``, ``k >= -2**20``.

        Raises
        ------
        BeyondTravel
            If a tag is beyond :attr:`travel_mm` during the exposure.
        """
        import cv2

        sc = self.scene
        t1 = t0_s + self.spec.exposure_s
        if history is None:
            pos = {m: np.zeros((1, 2)) for m in MOVING}
        else:
            ends = self.positions(history, np.array([t0_s, t1]))
            n = sc.blur_samples(
                {m: e[0] for m, e in ends.items()}, {m: e[1] for m, e in ends.items()}
            )
            pos = self.positions(history, sc.sub_exposure_times(t0_s, n))
        self._check_travel(pos, t0_s)
        rng = np.random.default_rng([self.seed, 0xF8A, k + (1 << 20)])
        if self.render_mode == "full":
            return sc.render(t0_s, pos, rng=rng)
        if self._base is None:
            self._base = sc.render(t0_s, {m: np.zeros((1, 2)) for m in MOVING}, rng=rng)
        img = sc.render_float(t0_s, pos)
        out = self._base.copy()
        sigma = float(self.spec.noise_sigma)
        ntab = self._ntab * np.float32(sigma)
        for x0, y0, x1, y1 in self._boxes(pos):
            sub = img[y0:y1, x0:x1]
            if sigma > 0:
                noise = np.take(ntab, rng.integers(0, 1 << 16, sub.shape, np.uint16))
                out[y0:y1, x0:x1] = cv2.add(sub, noise, dtype=cv2.CV_8U)
            else:
                out[y0:y1, x0:x1] = cv2.convertScaleAbs(sub)
        return out

    def _check_travel(self, pos: Mapping[str, np.ndarray], t0_s: float) -> None:
        for name, p in pos.items():
            tr = self.travel_mm[name]
            if p[:, 0].min() < tr[0] or p[:, 0].max() > tr[1]:
                worst = float(p[np.argmax(np.abs(p[:, 0])), 0])
                raise BeyondTravel(
                    f"{name} at {worst:.1f} mm at t = {t0_s:.3f} s is beyond the travel the "
                    f"camera scene was prepared for ({tr[0]:g}..{tr[1]:g} mm; "
                    "drift_mm / stroke_mm)"
                )
