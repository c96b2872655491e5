"""What a synthetic shake-table scene is: camera, plane layout, tags, patches and motion.

A :class:`SceneSpec` is a plain, JSON-able description; :class:`stvision.synth.scene.Scene`
renders it and :func:`stvision.synth.render.render_scene` writes a video with its truth.

The scene is a plane (the specimen's facade and the ground reference around it) seen by a
distorted pinhole camera. Plane coordinates ``(X, Y)`` in mm have the axes of the
measurement's world frame (:mod:`stvision.geometry`): X along the reference tag's edge
nearest the image horizontal, positive toward image-right; Y toward image-up (checked when a
scene is built).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from stvision import tags
from stvision.camera import CameraModel
from stvision.errors import ConfigError, UserError
from stvision.synth.shake import ShakeSpec

__all__ = ["SceneSpec", "MotionSpec", "Patch", "ShakeSpec", "DEFAULT_TARGETS"]

#: (name, tag id) of the default tags; the first is the fixed reference on the ground.
DEFAULT_TARGETS: tuple[tuple[str, int], ...] = (
    ("ground", 0),
    ("table", 1),
    ("floor1", 2),
    ("floor2", 3),
)

#: Image positions (fractions of width, height) tried in turn for the extra fixed reference
#: tags: spread over the view, around the column of the table and floors.
REFERENCE_SPOTS: tuple[tuple[float, float], ...] = (
    (0.86, 0.17),
    (0.14, 0.17),
    (0.86, 0.83),
    (0.14, 0.83),
    (0.50, 0.10),
    (0.32, 0.90),
    (0.68, 0.90),
    (0.30, 0.10),
    (0.70, 0.10),
)


@dataclass(frozen=True)
class Patch:
    """A template patch or dark dot fixed to a moving target (for template trackers).

    Attributes
    ----------
    name : str
        Target name in the targets file.
    host : str
        Name of the tag target it moves with (``table``, ``floor1``...).
    offset_mm : (float, float)
        Centre of the patch relative to the host tag's centre, in plane mm.
    size_mm : float
        Edge of the square patch (the dot's diameter is half of it).
    kind : {"template", "dot"}
        Random speckle texture, or a dark disc on white.
    """

    name: str
    host: str
    offset_mm: tuple[float, float]
    size_mm: float = 50.0
    kind: str = "template"


@dataclass(frozen=True)
class MotionSpec:
    """How the scene moves (used by :func:`stvision.synth.render.render_scene`).

    Attributes
    ----------
    peak_mm : float
        Peak table displacement of the synthetic record, mm.
    band_hz : (float, float)
        Band of the synthetic record, Hz.
    csv : str or None
        ``time_s,disp_mm`` file to use instead of the synthetic record.
    f1_hz, zeta : float
        First-mode frequency (Hz) and modal damping ratio of the two-storey shear frame
        (used when ``stiffness_n_mm`` is None).
    mass_kg : (float, float)
        Floor masses.
    stiffness_n_mm, damping_n_s_mm : (float, float) or None
        Storey stiffnesses and damping coefficients (override ``f1_hz``/``zeta``).
    vertical_peak_mm : float
        Peak of an optional small vertical table motion (0: none).
    rigid : bool
        Floors move rigidly with the table (no shear frame).
    """

    peak_mm: float = 30.0
    band_hz: tuple[float, float] = (0.3, 8.0)
    csv: str | None = None
    f1_hz: float = 3.0
    zeta: float = 0.03
    mass_kg: tuple[float, float] = (20.0, 20.0)
    stiffness_n_mm: tuple[float, float] | None = None
    damping_n_s_mm: tuple[float, float] | None = None
    vertical_peak_mm: float = 0.0
    rigid: bool = False


@dataclass(frozen=True)
class SceneSpec:
    """Everything that defines a synthetic scene (a plain, JSON-able description).

    Attributes
    ----------
    width, height : int
        Image size in px.
    fps : float
        Frame rate (frames/s).
    duration_s : float
        Length of a rendered video in s.
    seed : int
        Seed of the motion record, background texture, patches and noise.
    focal_px : float or None
        Focal length in px (None: ``0.8 * width``, a ~77 deg horizontal field of view).
    principal_offset_px : (float, float)
        Principal point relative to the image centre, px.
    dist : (k1, k2, p1, p2, k3)
        OpenCV distortion coefficients (mild barrel by default).
    distance_mm : float
        Distance from the camera centre to the plane along the line of sight to ``look_at_mm``.
    look_at_mm : (float, float)
        Plane point on the optical axis.
    tilt_deg, pan_deg, roll_deg : float
        Camera rotation relative to a fronto-parallel view: tilt about the image x axis
        (camera looking up at the facade), pan about the image y axis, roll about the axis.
    tag_mm : float
        Edge of each tag's border square, mm (the outer black border of the classic
        families; see :mod:`stvision.tags`).
    family : str
        AprilTag family of the tags (one of :data:`stvision.tags.FAMILIES`).
    targets : tuple of (name, tag_id)
        Tags; the first is the fixed reference (``ground``) and the next ones are the table
        and the floors, stacked vertically above each other in the plane.
    storey_mm : float or None
        Vertical spacing of the stacked tags (None: ``2.8 * tag_mm``, at least 1.6 plates).
    ground_offset_mm : (float, float) or None
        Position of the reference tag relative to the table tag (None: to its left).
    quiet_cells : int
        White margin around each tag's printed pattern, in tag cells (>= 1).
    patches : tuple of Patch
        Optional template/dot targets.
    black, white : float
        Grey levels of the tags' ink and paper (before gain).
    background_mean, background_contrast : float
        Grey level and standard deviation of the random background texture.
    noise_sigma : float
        Standard deviation of additive Gaussian sensor noise, grey levels.
    exposure : float
        Exposure as a fraction of the frame interval (0 < exposure <= 1).
    psf_px : float
        Lens blur (Gaussian sigma) in px.
    gain_drift : float
        Relative amplitude of a slow sinusoidal lighting/gain drift.
    gain_period_s : float
        Period of the drift, s.
    vignetting : float
        Relative darkening at the image corners (cos^4-like falloff).
    occlusions : tuple of (name, t0_s, t1_s)
        The named target is hidden by an occluder during each window.
    samples_per_px : int
        ``S``: rays per pixel along each axis in target regions.
    texels_per_px : float
        Texture resolution relative to the pixel footprint (>= 4).
    blur_step_px : float
        Largest motion between motion-blur sub-exposure samples, px.
    max_blur_samples : int
        Cap on sub-exposure samples per frame.
    travel_margin_mm : float
        Extra margin of target regions beyond the motion range.
    motion : MotionSpec
        How the table and floors move.
    shake : ShakeSpec
        How the camera shakes (default: still).
    extra_references : int
        Fixed reference tags besides the first one (``ref1``, ``ref2``...; tag IDs after
        the targets'), spread over the view (:data:`REFERENCE_SPOTS`), in the plane.
    glued_references : tuple of str
        Extra references that move with the table (a "fixed" tag glued to the table by
        mistake; the targets file still calls them references).
    """

    width: int = 1280
    height: int = 720
    fps: float = 120.0
    duration_s: float = 5.0
    seed: int = 0
    focal_px: float | None = None
    principal_offset_px: tuple[float, float] = (3.7, -2.4)
    dist: tuple[float, float, float, float, float] = (-0.10, 0.04, 0.0006, -0.0004, 0.0)
    distance_mm: float = 2100.0
    look_at_mm: tuple[float, float] = (-150.0, 0.0)
    tilt_deg: float = 10.0
    pan_deg: float = -6.0
    roll_deg: float = 1.0
    tag_mm: float = 150.0
    family: str = "tag36h11"
    targets: tuple[tuple[str, int], ...] = DEFAULT_TARGETS
    storey_mm: float | None = None
    ground_offset_mm: tuple[float, float] | None = None
    quiet_cells: int = 2
    patches: tuple[Patch, ...] = ()
    black: float = 30.0
    white: float = 215.0
    background_mean: float = 115.0
    background_contrast: float = 35.0
    noise_sigma: float = 2.0
    exposure: float = 0.5
    psf_px: float = 0.6
    gain_drift: float = 0.03
    gain_period_s: float = 7.0
    vignetting: float = 0.08
    occlusions: tuple[tuple[str, float, float], ...] = ()
    samples_per_px: int = 3
    texels_per_px: float = 4.0
    blur_step_px: float = 0.5
    max_blur_samples: int = 12
    travel_margin_mm: float = 3.0
    motion: MotionSpec = field(default_factory=MotionSpec)
    shake: ShakeSpec = field(default_factory=ShakeSpec)
    extra_references: int = 0
    glued_references: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.width < 64 or self.height < 64:
            raise UserError(f"resolution {self.width}x{self.height} is too small (min 64x64)")
        if not self.fps > 0:
            raise UserError(f"fps must be > 0, got {self.fps}")
        if not self.duration_s > 0:
            raise UserError(f"duration must be > 0 s, got {self.duration_s}")
        if not 0 < self.exposure <= 1:
            raise UserError(
                f"exposure must be in (0, 1] (fraction of the frame interval), got {self.exposure}"
            )
        if not 0 <= self.noise_sigma <= 255:
            raise UserError(f"noise sigma must be in [0, 255] grey levels, got {self.noise_sigma}")
        if not (math.isfinite(self.fps) and math.isfinite(self.duration_s)):
            raise UserError("fps and duration must be finite")
        if not 0 < self.tag_mm < math.inf:
            raise UserError(f"tag size must be > 0 mm, got {self.tag_mm}")
        if self.samples_per_px < 1 or self.texels_per_px < 1:
            raise UserError("samples_per_px and texels_per_px must be >= 1")
        if self.quiet_cells < 1:
            raise UserError("quiet_cells must be >= 1")
        if len(self.targets) < 2:
            raise UserError("a scene needs a reference tag and at least one moving tag")
        fam = tags.family(self.family)
        for _, tag_id in self.targets:
            fam.check_id(tag_id)
        if self.extra_references < 0 or self.extra_references > len(REFERENCE_SPOTS):
            raise UserError(
                f"extra reference tags must be 0..{len(REFERENCE_SPOTS)}, got "
                f"{self.extra_references}"
            )
        extra = [n for n, _ in self.reference_tags()]
        for n in self.glued_references:
            if n not in extra:
                raise UserError(
                    f"glued reference {n!r} is not an extra reference tag "
                    f"({', '.join(extra) or 'none: add --references N'})"
                )
        names = [n for n, _ in self.targets] + extra + [p.name for p in self.patches]
        if len(set(names)) != len(names):
            raise UserError(f"duplicate target names in {names}")
        for name, t0, t1 in self.occlusions:
            if name not in names:
                raise UserError(
                    f"occlusion of unknown target {name!r} (targets: {', '.join(names)})"
                )
            if not t1 > t0:
                raise UserError(f"occlusion window of {name!r} must have T1 > T0, got {t0}:{t1}")

    def reference_tags(self) -> list[tuple[str, int]]:
        """``(name, tag_id)`` of the extra fixed reference tags (``ref1``, ``ref2``...)."""
        used = {i for _, i in self.targets}
        nxt = max(used) + 1
        out = []
        for k in range(self.extra_references):
            while nxt in used:
                nxt += 1
            out.append((f"ref{k + 1}", nxt))
            used.add(nxt)
        return out

    @property
    def frame_count(self) -> int:
        """Number of frames of a video of ``duration_s``."""
        return max(1, int(math.floor(self.duration_s * self.fps + 1e-9)))

    @property
    def exposure_s(self) -> float:
        return self.exposure / self.fps

    def frame_start_s(self, index: int) -> float:
        """Start of frame ``index``'s exposure, s."""
        return index / self.fps

    def frame_time_s(self, index: int | np.ndarray) -> float | np.ndarray:
        """Mid-exposure time of frame ``index``: ``i / fps + exposure / (2 fps)``."""
        return np.asarray(index) / self.fps + 0.5 * self.exposure / self.fps

    def camera(self) -> CameraModel:
        """The true camera model."""
        f = self.focal_px if self.focal_px is not None else 0.8 * self.width
        cx = (self.width - 1) / 2 + self.principal_offset_px[0]
        cy = (self.height - 1) / 2 + self.principal_offset_px[1]
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        return CameraModel(self.width, self.height, K, np.asarray(self.dist, dtype=np.float64))

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World(plane)-to-camera pose ``(rvec, tvec)``, tvec in mm."""
        import cv2

        # fronto-parallel: plane X -> camera x (right), plane Y -> camera -y (up), plane
        # normal Z (toward the camera) -> camera -z
        R0 = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])

        def rot(axis: int, deg: float) -> np.ndarray:
            v = np.zeros(3)
            v[axis] = np.deg2rad(deg)
            return cv2.Rodrigues(v)[0]

        # camera rotation in its own frame: tilt up (about x, negative = look up), pan, roll
        Rc = rot(2, self.roll_deg) @ rot(0, -self.tilt_deg) @ rot(1, self.pan_deg)
        R = Rc @ R0
        # camera centre: on the optical axis through look_at, at distance_mm
        p = np.array([self.look_at_mm[0], self.look_at_mm[1], 0.0])
        axis_world = R.T @ np.array([0.0, 0.0, 1.0])  # optical axis in world
        C = p - self.distance_mm * axis_world
        if C[2] <= 0:
            raise ConfigError("camera pose puts the camera behind the plane")
        tvec = -R @ C
        rvec = cv2.Rodrigues(R)[0].ravel()
        return rvec, tvec

    @property
    def plate_mm(self) -> float:
        """Edge of a tag's plate: its printed pattern and the white quiet zone, mm."""
        fam = tags.family(self.family)
        return self.tag_mm * (fam.pattern_cells + 2 * self.quiet_cells) / fam.border_cells

    def layout_mm(self) -> dict[str, tuple[float, float]]:
        """Rest position (plane mm) of every target's centre (tags and patches)."""
        storey = self.storey_mm
        plate = self.plate_mm
        if storey is None:
            storey = max(2.8 * self.tag_mm, 1.6 * plate)
        moving = self.targets[1:]
        n = len(moving)
        y0 = -(n - 1) * storey / 2
        pos: dict[str, tuple[float, float]] = {}
        for i, (name, _) in enumerate(moving):
            pos[name] = (0.0, y0 + i * storey)
        first = pos[moving[0][0]]
        g = self.ground_offset_mm or (-3.8 * self.tag_mm, 0.0)
        pos[self.targets[0][0]] = (first[0] + g[0], first[1] + g[1])
        self._place_references(pos, plate)
        for p in self.patches:
            if p.host not in pos:
                raise UserError(f"patch {p.name!r}: unknown host target {p.host!r}")
            h = pos[p.host]
            pos[p.name] = (h[0] + p.offset_mm[0], h[1] + p.offset_mm[1])
        return pos

    def _place_references(self, pos: dict[str, tuple[float, float]], plate: float) -> None:
        """Put the extra reference tags at the first free :data:`REFERENCE_SPOTS`."""
        refs = self.reference_tags()
        if not refs:
            return
        import cv2

        cam = self.camera()
        rvec, tvec = self.pose()
        R = cv2.Rodrigues(rvec)[0]
        Gi = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], tvec]))
        # keep-out boxes (half widths, mm) of what is there: moving tags travel along x
        boxes = [(c, (plate + 140.0, plate + 40.0)) for c in pos.values()]
        half = 0.5 * plate + 10.0
        k = 0
        for fu, fv in REFERENCE_SPOTS:
            if k == len(refs):
                break
            uv = np.array([[fu * (self.width - 1), fv * (self.height - 1)]])
            q = Gi @ np.append(cam.undistort(uv)[0], 1.0)
            if not q[2] > 0:
                continue
            c = (round(float(q[0] / q[2])), round(float(q[1] / q[2])))
            if any(abs(c[0] - b[0]) < h[0] and abs(c[1] - b[1]) < h[1] for b, h in boxes):
                continue
            box = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half + np.array(c)
            P = np.column_stack([box, np.zeros(4)])
            if np.any(P @ R.T[:, 2] + tvec[2] <= 1.0):
                continue
            uvb = cam.project_world(P, rvec, tvec)
            w, h = self.width - 3, self.height - 3
            if uvb.min() < 2 or uvb[:, 0].max() > w or uvb[:, 1].max() > h:
                continue
            pos[refs[k][0]] = (float(c[0]), float(c[1]))
            boxes.append((c, (plate + 40.0, plate + 40.0)))
            k += 1
        if k < len(refs):
            raise UserError(
                f"only {k} extra reference tags fit in the {self.width}x{self.height} view "
                f"beside the targets (asked for {len(refs)}; tag {self.tag_mm} mm)"
            )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able description of the spec."""
        import dataclasses

        return dataclasses.asdict(self)

    def with_(self, **changes: Any) -> SceneSpec:
        """A copy with some fields changed (``motion`` fields via ``motion=MotionSpec(...)``)."""
        return replace(self, **changes)
