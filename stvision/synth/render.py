"""Render synthetic shake-table videos with exact truth, to files or frame by frame.

Frame ``i`` integrates the exposure ``[i / fps, i / fps + exposure / fps]``; its truth
refers to the mid-exposure time ``time_s = i / fps + exposure / (2 fps)``. Truth positions
are in the world frame (x toward image-right along the reference tag, y toward image-up),
relative to each target's position in frame 0; velocities and accelerations are exact
(from the motion model, not differences of the samples). The reference is listed at zero.

Python API
----------
- :func:`build_motion` -- the scene's motion model from its :class:`MotionSpec`.
- :class:`SynthSource` -- a prepared scene + motion; ``frame(i)`` renders one frame and its
  truth; iterating yields :class:`~stvision.records.Frame` objects (a live synthetic source).
- :func:`iter_frames` -- generator of ``(Frame, truth_rows)``.
- :func:`render_scene` -- writes ``video.mkv``/``.mp4``/``.avi``, ``truth.csv``, ``camera.yaml``,
  ``targets.yaml`` and ``scene.json`` into a folder, and ``camera_motion.csv`` (the camera's
  true motion per frame) when the camera shakes.

With a shaking camera (:mod:`stvision.synth.shake`) the truth stays in world (plane)
coordinates: the targets' motion in the plane, whatever the camera does.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stvision.errors import InputError, UserError
from stvision.records import TRUTH_COLUMNS, Frame
from stvision.synth.motion import (
    BaseMotion,
    ShearFrame,
    StructureMotion,
    load_motion_csv,
    synthetic_ground_motion,
)
from stvision.synth.scene import Scene, SceneSpec
from stvision.synth.shake import SHAKE_COLUMNS

__all__ = [
    "TRUTH_COLUMNS",
    "VIDEO_NAMES",
    "TruthRow",
    "SynthSource",
    "build_motion",
    "iter_frames",
    "render_scene",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class TruthRow:
    """Exact truth of one target in one frame (a row of ``truth.csv``)."""

    frame: int
    time_s: float
    target: str
    x_mm: float
    y_mm: float
    vx_mm_s: float
    vy_mm_s: float
    ax_mm_s2: float
    ay_mm_s2: float

    def as_list(self) -> list[Any]:
        return [
            self.frame,
            f"{self.time_s:.9f}",
            self.target,
            f"{self.x_mm:.6f}",
            f"{self.y_mm:.6f}",
            f"{self.vx_mm_s:.6f}",
            f"{self.vy_mm_s:.6f}",
            f"{self.ax_mm_s2:.5f}",
            f"{self.ay_mm_s2:.5f}",
        ]


def build_motion(spec: SceneSpec) -> StructureMotion:
    """The motion model of a spec: table record (synthetic or CSV) and shear-frame floors."""
    m = spec.motion
    t_end = spec.frame_count / spec.fps + 0.1
    if m.csv:
        base: BaseMotion = load_motion_csv(m.csv)
    else:
        base = synthetic_ground_motion(
            spec.duration_s, seed=spec.seed, peak_mm=m.peak_mm, band_hz=m.band_hz
        )
    vertical = None
    if m.vertical_peak_mm > 0:
        vertical = synthetic_ground_motion(
            spec.duration_s, seed=spec.seed + 7919, peak_mm=m.vertical_peak_mm, band_hz=(1.0, 10.0)
        )
    if m.rigid:
        frame = None
    elif m.stiffness_n_mm is not None:
        frame = ShearFrame(m.mass_kg, m.stiffness_n_mm, m.damping_n_s_mm, m.zeta)
    else:
        frame = ShearFrame.from_frequencies(m.f1_hz, m.zeta, m.mass_kg)
    return StructureMotion(base, frame, vertical, t_end_s=t_end)


class SynthSource:
    """A synthetic video source: a prepared :class:`Scene` driven by a motion model.

    Parameters
    ----------
    spec : SceneSpec
    motion : StructureMotion, optional
        Default: :func:`build_motion` of the spec.
    scene : Scene, optional
        A prepared scene (its travel must cover the motion).
    """

    def __init__(
        self, spec: SceneSpec, motion: StructureMotion | None = None, scene: Scene | None = None
    ):
        self.spec = spec
        self.motion = motion if motion is not None else build_motion(spec)
        self._host = {p.name: p.host for p in spec.patches}
        self._host.update({n: "table" for n in spec.glued_references})
        refs = [n for n, _ in spec.reference_tags()]
        self._fixed = {spec.targets[0][0]} | (set(refs) - set(spec.glued_references))
        names = [n for n, _ in spec.targets] + refs + [p.name for p in spec.patches]
        self.names = tuple(names)
        if scene is None:
            scene = Scene(spec, travel_mm=self._travel())
        self.scene = scene
        self._rest = {n: self._kin(n, spec.frame_time_s(0)) for n in self.names}

    def _motion_name(self, name: str) -> str:
        name = self._host.get(name, name)
        return "ground" if name in self._fixed else name

    def _kin(self, name: str, t: Any) -> Any:
        mname = self._motion_name(name)
        if mname not in StructureMotion.names:
            # extra tags (beyond table/floor1/floor2) ride with the top floor
            mname = "floor2"
        return self.motion.kinematics(mname, t)

    def _travel(self) -> dict[str, tuple[float, float, float, float]]:
        n = self.spec.frame_count
        t = np.linspace(0.0, (n + 1) / self.spec.fps, max(200, int(2000 * n / self.spec.fps)))
        out = {}
        for name in self.names:
            p = self._kin(name, t).pos_mm
            out[name] = (
                float(p[:, 0].min()),
                float(p[:, 0].max()),
                float(p[:, 1].min()),
                float(p[:, 1].max()),
            )
        return out

    def displacement_mm(self, name: str, t_s: Any) -> np.ndarray:
        """Absolute displacement ``(N, 2)`` of a target from the scene's rest layout, mm.

        (Truth rows are these minus the frame-0 value; render positions are these.)
        """
        return self._kin(name, np.atleast_1d(np.asarray(t_s, dtype=np.float64))).pos_mm

    @property
    def frame0_displacement_mm(self) -> dict[str, tuple[float, float]]:
        """Displacement from the rest layout at frame 0's mid-exposure (the truth's origin)."""
        return {n: (float(k.pos_mm[0, 0]), float(k.pos_mm[0, 1])) for n, k in self._rest.items()}

    def __len__(self) -> int:
        return self.spec.frame_count

    def positions(self, index: int) -> dict[str, np.ndarray]:
        """Sub-exposure displacements (plane mm from rest) of every moving target."""
        sc, spec = self.scene, self.spec
        t0 = spec.frame_start_s(index)
        t1 = t0 + spec.exposure_s
        ends = {n: self._kin(n, np.array([t0, t1])).pos_mm for n in sc.moving_names}
        nsub = sc.blur_samples(
            {n: e[0] for n, e in ends.items()}, {n: e[1] for n, e in ends.items()}
        )
        ts = sc.sub_exposure_times(t0, nsub)
        return {n: self._kin(n, ts).pos_mm for n in sc.moving_names}

    def truth(self, index: int) -> list[TruthRow]:
        """Truth rows of frame ``index`` (mid-exposure, relative to frame 0)."""
        t = float(self.spec.frame_time_s(index))
        rows = []
        for name in self.names:
            k = self._kin(name, t)
            p = k.pos_mm[0] - self._rest[name].pos_mm[0]
            v, a = k.vel_mm_s[0], k.acc_mm_s2[0]
            # "+ 0.0" turns -0.0 into 0.0 for tidy files
            rows.append(
                TruthRow(
                    index,
                    t,
                    name,
                    float(p[0]) + 0.0,
                    float(p[1]) + 0.0,
                    float(v[0]) + 0.0,
                    float(v[1]) + 0.0,
                    float(a[0]) + 0.0,
                    float(a[1]) + 0.0,
                )
            )
        return rows

    def camera_truth(self, index: int) -> list[Any]:
        """The camera's motion at frame ``index``'s mid-exposure: a row of ``camera_motion.csv``.

        ``[frame, time_s, rx_mrad, ry_mrad, rz_mrad, cx_mm, cy_mm, cz_mm]``
        (:mod:`stvision.synth.shake`).
        """
        t = float(self.spec.frame_time_s(index))
        m = self.scene.shake.motion(t)[0]
        return [index, t, *(float(v) * 1e3 for v in m[:3]), *(float(v) for v in m[3:])]

    def frame(self, index: int) -> tuple[Frame, list[TruthRow]]:
        """Render frame ``index`` and its truth."""
        spec = self.spec
        rng = np.random.default_rng([spec.seed, 0x401E, index])
        img = self.scene.render(spec.frame_start_s(index), self.positions(index), rng=rng)
        return Frame(index, float(spec.frame_time_s(index)), img), self.truth(index)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)[0]


def iter_frames(
    spec: SceneSpec,
    start: int = 0,
    stop: int | None = None,
    source: SynthSource | None = None,
) -> Iterator[tuple[Frame, list[TruthRow]]]:
    """Render frames ``start .. stop-1`` of a scene one by one with their truth rows.

    Parameters
    ----------
    spec : SceneSpec
    start, stop : int
        Frame range (default: the whole duration).
    source : SynthSource, optional
        A prepared source (saves the preparation when iterating several times).
    """
    src = source if source is not None else SynthSource(spec)
    stop = len(src) if stop is None else min(stop, len(src))
    for i in range(start, stop):
        yield src.frame(i)


#: Video file name per codec of :func:`render_scene`.
VIDEO_NAMES = {"ffv1": "video.mkv", "mp4v": "video.mp4", "raw": "video.avi"}


def _video_writer(path: Path, codec: str, fps: float, size: tuple[int, int]) -> Any:
    import cv2

    fourcc = {"ffv1": "FFV1", "mp4v": "mp4v", "raw": "Y800"}[codec]
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), size, isColor=False)
    if codec == "raw":  # uncompressed 8-bit grey: no colour fallback (it would triple the size)
        if not w.isOpened():
            raise UserError(f"cannot open an uncompressed (Y800) video writer for {path}")
        return w, False
    if not w.isOpened():
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), size, True)
        if not w.isOpened():
            raise UserError(f"cannot open a {codec} video writer for {path}")
        return w, True
    return w, False


def render_scene(
    spec: SceneSpec,
    out_dir: str | Path,
    codec: str = "ffv1",
    progress: bool | None = None,
    source: SynthSource | None = None,
) -> dict[str, Path]:
    """Render a scene to a folder.

    Writes ``video.mkv`` (lossless FFV1; ``video.mp4`` with ``codec="mp4v"``; ``video.avi``,
    uncompressed 8-bit grey, with ``codec="raw"``), ``truth.csv``,
    ``camera.yaml``, ``targets.yaml`` and ``scene.json``.

    Parameters
    ----------
    spec : SceneSpec
    out_dir : path
        Output folder (created).
    codec : {"ffv1", "mp4v", "raw"}
        ``ffv1`` lossless and compact but slow to decode (~100 frames/s at 720p on 2
        cores); ``raw`` lossless uncompressed AVI (``Y800``, 0.9 MB per 720p frame), the
        export format of lab high-speed cameras, decoded at memory speed; ``mp4v`` lossy.
    progress : bool, optional
        Show a tqdm progress bar (default: when stderr is a terminal).
    source : SynthSource, optional
        A prepared source for ``spec``.

    Returns
    -------
    dict
        ``{"video", "truth", "camera", "targets", "scene"}`` -> paths, and
        ``"camera_motion"`` when the camera shakes.
    """
    if codec not in VIDEO_NAMES:
        raise UserError(f"codec must be one of {', '.join(VIDEO_NAMES)}, got {codec!r}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {out}: {exc.strerror}") from None
    t_prep = time.perf_counter()
    src = source if source is not None else SynthSource(spec)
    t_prep = time.perf_counter() - t_prep
    sc = src.scene
    paths = {
        "video": out / VIDEO_NAMES[codec],
        "truth": out / "truth.csv",
        "camera": out / "camera.yaml",
        "targets": out / "targets.yaml",
        "scene": out / "scene.json",
    }
    rvec, tvec = sc.rvec, sc.tvec
    sc.camera.save(
        paths["camera"],
        synthetic=1,
        # the video's stamps are i / fps, the start of frame i's exposure: with these,
        # extraction shifts time_s to the truth's mid-exposure time
        exposure_s=float(spec.exposure_s),
        timestamp_at="exposure_start",
        seed=int(spec.seed),
        pose_rvec=[float(v) for v in rvec],
        pose_tvec_mm=[float(v) for v in tvec],
    )
    sc.targets_config().save(paths["targets"])
    writer, color = _video_writer(paths["video"], codec, spec.fps, (spec.width, spec.height))
    if progress is None:
        progress = sys.stderr.isatty()
    t_render = time.perf_counter()
    _write_frames(src, writer, color, paths["truth"], progress)
    t_render = time.perf_counter() - t_render
    if sc.shake.active:
        paths["camera_motion"] = out / "camera_motion.csv"
        _write_camera_truth(src, paths["camera_motion"])
    timing_s = {"prepare": round(t_prep, 3), "render": round(t_render, 3)}
    info = _scene_info(spec, src, codec, timing_s)
    paths["scene"].write_text(json.dumps(info, indent=2, default=_json_default) + "\n")
    n = len(src)
    log.info("rendered %d frames in %.1f s (%.1f frames/s)", n, t_render, n / max(t_render, 1e-9))
    return paths


def _write_frames(src: SynthSource, writer: Any, color: bool, truth: Path, progress: bool) -> None:
    """Render every frame of ``src`` into the video ``writer`` and its truth rows into
    ``truth`` (the writer is released at the end)."""
    import cv2

    n = len(src)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="frame", desc="synth", file=sys.stderr)
    try:
        with truth.open("w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(TRUTH_COLUMNS)
            for i in range(n):
                frame, rows = src.frame(i)
                img = cv2.cvtColor(frame.image, cv2.COLOR_GRAY2BGR) if color else frame.image
                writer.write(img)
                for r in rows:
                    wr.writerow(r.as_list())
                if bar is not None:
                    bar.update(1)
    finally:
        writer.release()
        if bar is not None:
            bar.close()


def _write_camera_truth(src: SynthSource, path: Path) -> None:
    """``camera_motion.csv``: the camera's true motion per frame (see :data:`SHAKE_COLUMNS`)."""
    with path.open("w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(SHAKE_COLUMNS)
        for i in range(len(src)):
            row = src.camera_truth(i)
            wr.writerow([row[0], f"{row[1]:.9f}", *(f"{v:.7f}" for v in row[2:])])


def _scene_info(
    spec: SceneSpec, src: SynthSource, codec: str, timing_s: dict[str, float]
) -> dict[str, Any]:
    """The content of ``scene.json``: conventions, camera pose, layout, footprint, spec."""
    sc = src.scene
    rvec, tvec = sc.rvec, sc.tvec
    return {
        "generator": "stvision synth",
        "frames": len(src),
        "fps": spec.fps,
        "exposure": spec.exposure,
        "time_convention": "time_s = frame / fps + exposure / (2 fps) (mid-exposure)",
        "codec": codec,
        "camera_pose": {
            "rvec": [float(v) for v in rvec],
            "tvec_mm": [float(v) for v in tvec],
            "convention": "X_cam = R(rvec) X_world + tvec; world = plane, "
            "x image-right, y image-up, z toward the camera",
        },
        "layout_mm": {k: list(v) for k, v in sc.layout.items()},
        "frame0_displacement_mm": {k: list(v) for k, v in src.frame0_displacement_mm.items()},
        "truth_origin": "truth x_mm,y_mm = displacement - frame0_displacement_mm; a tag's "
        "centre in the plane is layout_mm + displacement",
        "pixel_footprint": sc.pixel_footprint(),
        "shear_frame_hz": (
            None
            if src.motion.frame is None
            else [float(f) for f in src.motion.frame.frequencies_hz]
        ),
        "camera_shake": sc.shake.info() if sc.shake.active else None,
        "references": list(sc.references),
        "glued_references": list(spec.glued_references),
        "timing_s": timing_s,
        "spec": spec.to_dict(),
    }


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)
