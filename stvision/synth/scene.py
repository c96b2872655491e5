"""The synthetic scene's renderer: a :class:`SceneSpec` made into frames.

The scene's description (:class:`SceneSpec`, :class:`Patch`, :class:`MotionSpec`, from
:mod:`stvision.synth.spec`) is re-exported here. Image formation (see
:mod:`stvision.synth.optics`): every pixel integrates ``S x S`` rays traced through the exact
distorted camera model to the plane. Textures (:mod:`stvision.synth.textures`) are
pre-filtered by the lens point-spread function, which also band-limits them so that the
``S x S`` box integration has no staircase: a sub-pixel shift of a target changes the image
continuously. Motion blur averages several sub-exposure samples of each moving target.

Cost control: the static background (and the fixed reference tags) is rendered once; each
moving target gets a region of interest covering its motion range, whose rays are traced
once, so a frame costs a few texture look-ups (``cv2.remap``) per target and sub-exposure
sample, plus gain, noise and quantisation of the full frame.

Camera shake (:mod:`stvision.synth.shake`): the samples' undistorted normalised coordinates
are kept (the exact undistortion is the costly part) and re-intersected with the plane at
the shaken pose of each frame's mid-exposure, for the whole frame (the background, one
sample per pixel) and every target region (the fixed references then get regions too). The
shake's own motion blur (< 0.1 px at 0.3 mrad and 10 Hz) is left out.

(About 620 lines: :class:`Scene` is one renderer whose preparation and per-frame steps share
the prepared regions and textures; raster helpers live in :mod:`stvision.synth.raster`.)
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from stvision import tags
from stvision.errors import ConfigError
from stvision.synth.optics import normalised_grid, plane_points, plane_rays
from stvision.synth.raster import merge_boxes, noise_table, vignetting_map
from stvision.synth.shake import CameraShake
from stvision.synth.spec import DEFAULT_TARGETS, MotionSpec, Patch, SceneSpec
from stvision.synth.textures import (
    PlaneTexture,
    background_texture,
    occluder_texture,
    patch_texture,
    remap2,
    tag_texture,
)
from stvision.targets import Target, TargetsConfig

__all__ = ["SceneSpec", "MotionSpec", "Patch", "Scene", "DEFAULT_TARGETS"]

log = logging.getLogger(__name__)


@dataclass
class _Object:
    """A rendered target: a texture moving with a displacement (plus its occluder)."""

    name: str
    kind: str  # tag, template, dot
    center_mm: tuple[float, float]
    tex: PlaneTexture
    occluder: PlaneTexture
    static: bool  # rendered once into the static frame
    fixed: bool = False  # does not move in the plane (a reference)
    tag_id: int | None = None
    size_mm: float | None = None
    mm_per_px: float = 1.0


@dataclass
class _Region:
    """A region of interest (pixels) with its sample rays and static background samples."""

    x: int
    y: int
    w: int
    h: int
    bg: np.ndarray  # (h S, w S) float32 background (with static objects) samples
    maps: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]  # (obj, tex) -> texel maps
    objects: list[str]
    xy: np.ndarray | None = None  # (h S, w S, 2) normalised sample coords (camera shake)


class Scene:
    """A prepared scene: camera, textures, static background and target regions.

    Parameters
    ----------
    spec : SceneSpec
    travel_mm : mapping name -> (x_min, x_max, y_min, y_max), optional
        Range of each moving target's displacement (mm, relative to its rest position)
        that renders must support; regions of interest are sized to it (plus
        ``spec.travel_margin_mm``). Default: +-60 mm in x and +-10 mm in y. Patches use
        their host's range.

    Notes
    -----
    ``render`` takes displacements relative to the targets' rest layout
    (:meth:`SceneSpec.layout_mm`), in plane mm, x toward image-right and y toward image-up.
    """

    def __init__(
        self,
        spec: SceneSpec,
        travel_mm: Mapping[str, tuple[float, float, float, float]] | None = None,
    ):
        self.spec = spec
        self.camera = spec.camera()
        self.rvec, self.tvec = spec.pose()
        self.layout = spec.layout_mm()
        self.S = int(spec.samples_per_px)
        self.reference = spec.targets[0][0]
        self.references = (self.reference,) + tuple(n for n, _ in spec.reference_tags())
        self.shake = CameraShake(spec.shake, spec.seed)
        self._shake_px = self.shake.max_image_shift_px(
            float(self.camera.fx), float(spec.distance_mm)
        )
        self._objects: dict[str, _Object] = {}
        self._build_objects()
        self._check_axes()
        travel = dict(travel_mm or {})
        self.travel_mm: dict[str, tuple[float, float, float, float]] = {}
        for name, obj in self._objects.items():
            if obj.static:
                continue
            host = next((p.host for p in spec.patches if p.name == name), name)
            dflt = (0.0, 0.0, 0.0, 0.0) if obj.fixed else (-60.0, 60.0, -10.0, 10.0)
            tr = travel.get(name, travel.get(host, dflt))
            m = spec.travel_margin_mm
            self.travel_mm[name] = (tr[0] - m, tr[1] + m, tr[2] - m, tr[3] + m)
        self._vig = vignetting_map(self.camera, spec.vignetting)
        self._build_background()
        self._build_regions()
        gain_rng = np.random.default_rng([spec.seed, 0xA11])
        self._gain_phase = float(gain_rng.uniform(0, 2 * np.pi))

    def footprint_mm_per_px(self, point_mm: tuple[float, float]) -> float:
        """Plane mm covered by one pixel around a plane point (geometric mean of both axes)."""
        p = np.array(point_mm, dtype=np.float64)
        d = 1.0
        pts = np.array([[p[0], p[1], 0], [p[0] + d, p[1], 0], [p[0], p[1] + d, 0]])
        uv = self.camera.project_world(pts, self.rvec, self.tvec)
        jx = np.linalg.norm(uv[1] - uv[0])
        jy = np.linalg.norm(uv[2] - uv[0])
        return float(1.0 / math.sqrt(jx * jy))

    def project_plane(self, pts_mm: np.ndarray) -> np.ndarray:
        """Project plane points ``(N, 2)`` (mm) to distorted pixels (OpenCV convention)."""
        pts = np.asarray(pts_mm, dtype=np.float64).reshape(-1, 2)
        P = np.column_stack([pts, np.zeros(len(pts))])
        return self.camera.project_world(P, self.rvec, self.tvec)

    def target_center_mm(self, name: str, disp_mm: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
        """Plane position of a target's centre at a displacement from rest."""
        c = self.layout[name]
        return np.array([c[0] + disp_mm[0], c[1] + disp_mm[1]])

    def target_center_px(self, name: str, disp_mm: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
        """Pixel position of a target's centre at a displacement from rest."""
        return self.project_plane(self.target_center_mm(name, disp_mm)[None])[0]

    def tag_corners_mm(self, name: str, disp_mm: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
        """Plane corners ``(4, 2)`` of a tag's outer black border: TL, TR, BR, BL (image view).

        With the plane axes of the world frame (x right, y up), top-left is ``(-s/2, +s/2)``.
        """
        obj = self._objects[name]
        if obj.kind != "tag":
            raise KeyError(f"{name!r} is not a tag")
        h = obj.size_mm / 2  # type: ignore[operator]
        c = self.target_center_mm(name, disp_mm)
        return c + np.array([[-h, h], [h, h], [h, -h], [-h, -h]])

    def tag_corners_px(self, name: str, disp_mm: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
        """Pixel corners ``(4, 2)`` (OpenCV convention) TL, TR, BR, BL as seen in the image."""
        return self.project_plane(self.tag_corners_mm(name, disp_mm))

    @property
    def object_names(self) -> tuple[str, ...]:
        """All target names (tags, then patches)."""
        return tuple(self._objects)

    @property
    def moving_names(self) -> tuple[str, ...]:
        """Targets that move in the plane (a glued reference among them)."""
        return tuple(n for n, o in self._objects.items() if not o.fixed)

    def targets_config(self) -> TargetsConfig:
        """The targets file describing this scene (template centres from the rest layout).

        Every reference tag, a glued one included, is listed with ``role: reference``.
        """
        out: list[Target] = []
        for name, obj in self._objects.items():
            role = "reference" if name in self.references else "target"
            if obj.kind == "tag":
                out.append(Target(name, "tag", obj.tag_id, float(obj.size_mm or 0), role))
            else:
                c = self.target_center_px(name)
                size_px = int(max(8, round(obj.size_mm / obj.mm_per_px)))  # type: ignore[operator]
                out.append(
                    Target(
                        name,
                        obj.kind,
                        None,
                        None,
                        role,
                        (round(float(c[0]), 2), round(float(c[1]), 2)),
                        size_px,
                    )
                )
        return TargetsConfig(tuple(out), self.spec.family)

    def _check_axes(self) -> None:
        """Check that the plane axes are the world frame's (see :mod:`stvision.synth.spec`)."""
        uv = self.tag_corners_px(self.reference)
        ex = uv[1] - uv[0]  # along +X (top edge, left to right)
        ey = uv[0] - uv[3]  # along +Y (left edge, bottom to top)
        if not (abs(ex[0]) >= abs(ex[1]) and ex[0] > 0 and abs(ey[1]) > abs(ey[0]) and ey[1] < 0):
            raise ConfigError(
                "camera pose breaks the world-frame convention (plane x must be the reference "
                "tag edge nearest the image horizontal, toward image-right; y toward image-up)"
            )

    def _check_fit(self) -> None:
        """Every target (tag plate or patch) must be in front of the camera and in view."""
        import cv2

        spec = self.spec
        R = cv2.Rodrigues(np.asarray(self.rvec, dtype=np.float64))[0]
        sizes = {n: spec.plate_mm for n, _ in list(spec.targets) + spec.reference_tags()}
        sizes.update({p.name: p.size_mm for p in spec.patches})
        for name, size in sizes.items():
            c = np.array(self.layout[name])
            P = c + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * size / 2
            Xc = np.column_stack([P, np.zeros(4)]) @ R.T + self.tvec
            uv = self.project_plane(P) if np.all(Xc[:, 2] > 1.0) else None
            if (
                uv is None
                or uv.min() < 0
                or uv[:, 0].max() > spec.width - 1
                or uv[:, 1].max() > spec.height - 1
            ):
                raise ConfigError(
                    f"target {name!r} does not fit in the {spec.width}x{spec.height} view "
                    f"(tag {spec.tag_mm} mm): use a smaller tag size"
                )

    def _build_objects(self) -> None:
        spec = self.spec
        self._check_fit()
        fam = tags.family(spec.family)
        cell = spec.tag_mm / fam.border_cells
        plate_cells = fam.pattern_cells + 2 * spec.quiet_cells
        occluded = {n for n, _, _ in spec.occlusions}
        tags_ = list(spec.targets) + spec.reference_tags()
        for name, tag_id in tags_:
            c = self.layout[name]
            mmpp = self.footprint_mm_per_px(c)
            tex = tag_texture(spec, tag_id, c, mmpp)
            occ = occluder_texture(spec, name, c, plate_cells * cell * 1.15, mmpp)
            fixed = name in self.references and name not in spec.glued_references
            self._objects[name] = _Object(
                name,
                "tag",
                c,
                tex,
                occ,
                static=fixed and not self.shake.active and name not in occluded,
                fixed=fixed,
                tag_id=int(tag_id),
                size_mm=spec.tag_mm,
                mm_per_px=mmpp,
            )
        for k, p in enumerate(spec.patches):
            c = self.layout[p.name]
            mmpp = self.footprint_mm_per_px(c)
            tex = patch_texture(spec, p, k, c, mmpp)
            occ = occluder_texture(spec, p.name, c, p.size_mm * 1.3, mmpp)
            self._objects[p.name] = _Object(
                p.name, p.kind, c, tex, occ, static=False, size_mm=p.size_mm, mm_per_px=mmpp
            )

    def _build_background(self) -> None:
        """Static frame: random background texture (S=1) plus static objects (full S)."""
        import cv2

        spec = self.spec
        rays = plane_rays(self.camera, self.rvec, self.tvec, S=1)
        X, Y = rays.X_mm, rays.Y_mm
        self._xy_full = normalised_grid(self.camera, 1) if self.shake.active else None
        ok = np.isfinite(X)
        if not ok.all():
            raise ConfigError("camera sees beyond the plane's horizon; reduce the tilt")
        mmpp = self.footprint_mm_per_px(self.layout[self.reference])
        self._bg_tex = background_texture(spec, X, Y, mmpp)
        self._static = self._sample_bg(X, Y)
        self._static_objects = [n for n, o in self._objects.items() if o.static]
        for name, obj in self._objects.items():
            uv = self.project_plane(
                np.array(obj.center_mm)
                + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.array(obj.tex.half_mm)
            )
            if (
                (uv.min(axis=0) < 0).any()
                or uv[:, 0].max() > spec.width - 1
                or uv[:, 1].max() > spec.height - 1
            ):
                raise ConfigError(
                    f"target {name!r} does not fit in the {spec.width}x{spec.height} view at "
                    f"rest (tag {spec.tag_mm} mm): use a smaller tag size or a larger distance"
                )
        for name in self._static_objects:
            roi = self._object_roi(name, (0.0, 0.0, 0.0, 0.0))
            if roi is None:
                raise ConfigError(f"reference target {name!r} does not fit in the image")
            x, y, rw, rh = roi
            bg = self._region_bg(roi)
            self._static[y : y + rh, x : x + rw] = cv2.resize(
                bg, (rw, rh), interpolation=cv2.INTER_AREA
            )
        if self._vig is not None:
            self._static *= self._vig

    def _sample_bg(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        import cv2

        tex, x0, y0, p = self._bg_tex
        mx = ((X - x0) / p).astype(np.float32)
        my = ((y0 - Y) / p).astype(np.float32)
        return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def _object_roi(
        self, name: str, travel: tuple[float, float, float, float], pad_px: int = 2
    ) -> tuple[int, int, int, int] | None:
        """Pixel box (x, y, w, h) covering a target's texture over its travel (clipped)."""
        obj = self._objects[name]
        occluded = any(n == name for n, _, _ in self.spec.occlusions)
        pad_px += int(math.ceil(self._shake_px))
        hx, hy = obj.tex.half_mm
        if occluded:
            hx, hy = max(hx, obj.occluder.half_mm[0]), max(hy, obj.occluder.half_mm[1])
        c = np.array(obj.center_mm)
        pts = []
        for dx in (travel[0], travel[1]):
            for dy in (travel[2], travel[3]):
                for fx in np.linspace(-1, 1, 5):
                    for fy in np.linspace(-1, 1, 5):
                        pts.append(c + [dx + fx * hx, dy + fy * hy])
        uv = self.project_plane(np.array(pts))
        x0 = max(0, int(math.floor(uv[:, 0].min())) - pad_px)
        y0 = max(0, int(math.floor(uv[:, 1].min())) - pad_px)
        x1 = min(self.spec.width - 1, int(math.ceil(uv[:, 0].max())) + pad_px)
        y1 = min(self.spec.height - 1, int(math.ceil(uv[:, 1].max())) + pad_px)
        if x1 < x0 or y1 < y0:
            return None
        return (x0, y0, x1 - x0 + 1, y1 - y0 + 1)

    def _region_bg(
        self,
        roi: tuple[int, int, int, int],
        X: np.ndarray | None = None,
        Y: np.ndarray | None = None,
    ) -> np.ndarray:
        """Background samples of a region (plane points ``X, Y``) with the static objects."""
        if X is None or Y is None:
            rays = plane_rays(self.camera, self.rvec, self.tvec, S=self.S, roi=roi)
            X, Y = rays.X_mm, rays.Y_mm
        bg = self._sample_bg(X, Y)
        for name in [n for n, o in self._objects.items() if o.static]:
            tex = self._objects[name].tex
            mx, my = tex.maps(X, Y)
            v = remap2(tex.data, mx, my)
            bg = bg * (1.0 - v[..., 1]) + v[..., 0]
        return bg.astype(np.float32)

    def _build_regions(self) -> None:
        boxes: list[tuple[list[str], tuple[int, int, int, int]]] = []
        for name, obj in self._objects.items():
            if obj.static:
                continue
            roi = self._object_roi(name, self.travel_mm[name], pad_px=3)
            if roi is None:
                log.warning("target %s is never in view", name)
                continue
            boxes.append(([name], roi))
        self._regions: list[_Region] = []
        for names, roi in merge_boxes(boxes):
            rays = plane_rays(self.camera, self.rvec, self.tvec, S=self.S, roi=roi)
            X, Y = rays.X_mm, rays.Y_mm
            xy = normalised_grid(self.camera, self.S, roi) if self.shake.active else None
            bg = self._region_bg(roi, X, Y)
            maps = {}
            for n in names:
                obj = self._objects[n]
                maps[(n, "tex")] = obj.tex.maps(X, Y)
                maps[(n, "occ")] = obj.occluder.maps(X, Y)
            self._regions.append(_Region(*roi, bg, maps, names, xy if self.shake.active else None))

    def sub_exposure_times(self, t_start_s: float, n: int) -> np.ndarray:
        """Times of ``n`` motion-blur samples (midpoints of equal slices of the exposure)."""
        return t_start_s + self.spec.exposure_s * (np.arange(n) + 0.5) / n

    def blur_samples(
        self,
        disp_start_mm: Mapping[str, Sequence[float]],
        disp_end_mm: Mapping[str, Sequence[float]],
    ) -> int:
        """Sub-exposure samples needed for the motion between exposure start and end."""
        worst = 0.0
        for name, a in disp_start_mm.items():
            obj = self._objects.get(name)
            if obj is None or obj.fixed:
                continue
            b = disp_end_mm[name]
            worst = max(worst, math.hypot(b[0] - a[0], b[1] - a[1]) / obj.mm_per_px)
        n = int(math.ceil(worst / self.spec.blur_step_px)) if worst > 0 else 1
        return int(min(max(n, 1), self.spec.max_blur_samples))

    def gain(self, t_s: float) -> float:
        """Lighting/gain factor at time ``t_s``."""
        s = self.spec
        if s.gain_drift == 0:
            return 1.0
        return 1.0 + s.gain_drift * math.sin(2 * math.pi * t_s / s.gain_period_s + self._gain_phase)

    def occluded(self, name: str, t_s: np.ndarray) -> np.ndarray:
        """Whether target ``name`` is hidden at times ``t_s``."""
        t = np.asarray(t_s, dtype=np.float64)
        out = np.zeros(t.shape, bool)
        for n, t0, t1 in self.spec.occlusions:
            if n == name:
                out |= (t >= t0) & (t <= t1)
        return out

    def render_float(
        self, t_start_s: float, positions: Mapping[str, Any], apply_gain: bool = True
    ) -> np.ndarray:
        """Noise-free, unquantised radiance image (float32 grey levels).

        Parameters
        ----------
        t_start_s : float
            Start of the exposure, s (the mid-exposure time is ``t_start_s +
            spec.exposure_s / 2``).
        positions : mapping name -> array_like
            Displacement of each moving target from its rest position, plane mm: ``(2,)``
            for one position (no motion blur) or ``(n, 2)`` at the ``n`` sub-exposure times
            :meth:`sub_exposure_times` (averaged: motion blur). Targets that are absent stay
            at rest; a patch absent from the mapping follows its host.
        apply_gain : bool
            Multiply by the lighting/gain drift at mid-exposure (vignetting is always in).
        """
        pose = self.camera_pose(t_start_s + 0.5 * self.spec.exposure_s)
        if pose is None:
            frame = self._static.copy()
        else:
            X, Y = plane_points(self._xy_full, *pose)  # type: ignore[arg-type]
            frame = self._sample_bg(X, Y)
            if self._vig is not None:
                frame *= self._vig
        self._render_regions(frame, t_start_s, positions, pose)
        if apply_gain:
            g = self.gain(t_start_s + 0.5 * self.spec.exposure_s)
            if g != 1.0:
                frame *= np.float32(g)
        return frame

    def camera_pose(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The shaken world-to-camera pose ``(rvec, tvec)`` at ``t_s`` (None: still camera)."""
        if not self.shake.active:
            return None
        return self.shake.pose(self.rvec, self.tvec, t_s)

    def _region_maps(
        self, reg: _Region, pose: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[np.ndarray, dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]]:
        """A region's background samples and texel maps at a pose (cached at rest)."""
        if pose is None or reg.xy is None:
            return reg.bg, reg.maps
        X, Y = plane_points(reg.xy, *pose)
        maps = {}
        for n in reg.objects:
            obj = self._objects[n]
            maps[(n, "tex")] = obj.tex.maps(X, Y)
            maps[(n, "occ")] = obj.occluder.maps(X, Y)
        return self._region_bg((reg.x, reg.y, reg.w, reg.h), X, Y), maps

    def _render_regions(
        self,
        frame: np.ndarray,
        t_start_s: float,
        positions: Mapping[str, Any],
        pose: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        import cv2

        S = self.S
        host = {p.name: p.host for p in self.spec.patches}
        for reg in self._regions:
            bg, maps = self._region_maps(reg, pose)
            buf = bg.copy()
            for name in reg.objects:
                obj = self._objects[name]
                d = positions.get(name)
                if d is None and name in host:
                    d = positions.get(host[name])
                d = np.zeros((1, 2)) if d is None else np.asarray(d, dtype=np.float64)
                d = d.reshape(-1, 2)
                n = d.shape[0]
                occ = self.occluded(name, self.sub_exposure_times(t_start_s, n))
                wins = []
                for k in range(n):
                    tex = obj.occluder if occ[k] else obj.tex
                    wins.append(self._window(reg, obj, tex, d[k]))
                valid = [w for w in wins if w is not None]
                if not valid:
                    continue
                R0 = min(w[0] for w in valid)
                R1 = max(w[1] for w in valid)
                C0 = min(w[2] for w in valid)
                C1 = max(w[3] for w in valid)
                acc = np.zeros((R1 - R0, C1 - C0, 2), np.float32)
                for k in range(n):
                    if wins[k] is None:
                        continue
                    r0, r1, c0, c1 = wins[k]
                    key, tex = ((name, "occ"), obj.occluder) if occ[k] else ((name, "tex"), obj.tex)
                    mx0, my0 = maps[key]
                    mx = mx0[r0:r1, c0:c1] - np.float32(d[k, 0] / tex.pitch_mm)
                    my = my0[r0:r1, c0:c1] + np.float32(d[k, 1] / tex.pitch_mm)
                    sub = acc[r0 - R0 : r1 - R0, c0 - C0 : c1 - C0]
                    cv2.add(sub, remap2(tex.data, mx, my), dst=sub)
                if n > 1:
                    acc *= np.float32(1.0 / n)
                view = buf[R0:R1, C0:C1]
                # view = view * (1 - alpha) + premultiplied value
                view -= view * acc[..., 1]
                view += acc[..., 0]
            out = cv2.resize(buf, (reg.w, reg.h), interpolation=cv2.INTER_AREA) if S > 1 else buf
            if self._vig is not None:
                out *= self._vig[reg.y : reg.y + reg.h, reg.x : reg.x + reg.w]
            frame[reg.y : reg.y + reg.h, reg.x : reg.x + reg.w] = out

    def _window(
        self, reg: _Region, obj: _Object, tex: PlaneTexture, d: np.ndarray
    ) -> tuple[int, int, int, int] | None:
        """Sample window (rows r0:r1, cols c0:c1) of a region covered by a texture at ``d``."""
        hx, hy = tex.half_mm
        c = np.array(obj.center_mm) + d
        f = np.linspace(-1, 1, 4)
        pts = np.array([[c[0] + a * hx, c[1] + b * hy] for a in f for b in f])
        uv = self.project_plane(pts)
        S = self.S
        m = 1.5 + self._shake_px  # the shaken camera moves the image by up to _shake_px
        u0 = (uv[:, 0].min() - m - reg.x) * S
        u1 = (uv[:, 0].max() + m - reg.x + 1) * S
        v0 = (uv[:, 1].min() - m - reg.y) * S
        v1 = (uv[:, 1].max() + m - reg.y + 1) * S
        H, W = reg.h * S, reg.w * S
        inside = u0 >= 0 or reg.x == 0
        inside &= u1 <= W or reg.x + reg.w == self.spec.width
        inside &= v0 >= 0 or reg.y == 0
        inside &= v1 <= H or reg.y + reg.h == self.spec.height
        if not inside:
            raise ValueError(
                f"target {obj.name!r} at displacement {tuple(np.round(d, 2))} mm is outside "
                f"the motion range the scene was prepared for ({self.travel_mm[obj.name]})"
            )
        c0, c1 = max(0, int(u0)), min(W, int(math.ceil(u1)))
        r0, r1 = max(0, int(v0)), min(H, int(math.ceil(v1)))
        if c1 <= c0 or r1 <= r0:
            return None
        return r0, r1, c0, c1

    def render(
        self,
        t_start_s: float,
        positions: Mapping[str, Any],
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Render one frame as a ``uint8`` grey image (noise added, quantised).

        Parameters
        ----------
        t_start_s : float
            Start of the exposure, s.
        positions : mapping name -> array_like
            See :meth:`render_float`.
        rng : numpy Generator, optional
            Noise source (default: seeded from ``spec.seed`` and ``t_start_s``, so a render
            is reproducible).
        """
        import cv2

        img = self.render_float(t_start_s, positions, apply_gain=False)
        g = self.gain(t_start_s + 0.5 * self.spec.exposure_s)
        sigma = self.spec.noise_sigma
        if sigma <= 0:
            return cv2.convertScaleAbs(img, alpha=g)  # rounds and saturates (radiance >= 0)
        if rng is None:
            rng = np.random.default_rng([self.spec.seed, 0x401E, int(round(t_start_s * 1e7))])
        noise = np.take(noise_table(float(sigma)), rng.integers(0, 65536, img.shape, np.uint16))
        if g != 1.0:
            img *= np.float32(g)
        return cv2.add(img, noise, dtype=cv2.CV_8U)  # rounds and saturates

    def pixel_footprint(self) -> dict[str, dict[str, float]]:
        """Per target: mm per px and the tag's edge in px at rest (for ``scene.json``)."""
        out: dict[str, dict[str, float]] = {}
        for name, obj in self._objects.items():
            d: dict[str, float] = {"mm_per_px": round(obj.mm_per_px, 5)}
            if obj.kind == "tag":
                uv = self.tag_corners_px(name)
                edges = np.linalg.norm(np.roll(uv, -1, axis=0) - uv, axis=1)
                d["tag_edge_px"] = round(float(edges.mean()), 2)
            c = self.target_center_px(name)
            d["center_u_px"], d["center_v_px"] = round(float(c[0]), 3), round(float(c[1]), 3)
            out[name] = d
        return out
