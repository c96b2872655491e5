"""Camera model: intrinsics, lens distortion, files in and out, point (un)distortion.

Conventions
-----------
- Pixels follow OpenCV: pixel centres at integer coordinates, ``u`` = column to the
  right, ``v`` = row downward; ``(0, 0)`` is the centre of the top-left pixel.
- Normalised coordinates are ``(X/Z, Y/Z)`` in the camera frame (x right, y down,
  z forward), before distortion.
- Distortion models: ``pinhole`` uses OpenCV's coefficient vector
  ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4]]])`` (4, 5, 8 or 12 values);
  ``fisheye`` uses OpenCV's equidistant model ``(k1, k2, k3, k4)``.

Files
-----
- OpenCV FileStorage YAML (``%YAML:1.0``) with ``image_width``, ``image_height``,
  ``camera_matrix``, ``distortion_coefficients`` and optional ``distortion_model``,
  ``rms_px``, ``std_intrinsics`` and any other scalar/string metadata. Readable by
  ``cv2.FileStorage``.
- ROS ``camera_info`` YAML (``camera_matrix: {rows, cols, data}``, ``distortion_model``:
  ``plumb_bob``, ``rational_polynomial`` or ``equidistant``), read by :meth:`CameraModel.load`
  and written by :meth:`CameraModel.save_ros`.
"""

from __future__ import annotations

import datetime as _dt
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stvision.errors import InputError
from stvision.validate import finite, integer

__all__ = ["CameraModel"]

log = logging.getLogger(__name__)

# Tight criteria: OpenCV's default runs a fixed 5 iterations, which leaves ~0.1-0.2 px
# of error toward the corners of a strongly distorted image.
_UNDISTORT_CRITERIA = (3, 100, 1e-12)  # COUNT | EPS, max iterations, epsilon

_ROS_MODELS = {"plumb_bob": "pinhole", "rational_polynomial": "pinhole", "equidistant": "fisheye"}
#: distortion_model names a camera file may give (ROS's and this module's own)
_MODELS = {**_ROS_MODELS, "pinhole": "pinhole", "fisheye": "fisheye"}
_MAX_SIZE_PX = 100_000  # image width and height
_MAX_FOCAL_PX = 1e7
#: largest |coefficient| read: beyond any lens (rational models reach tens); the lens check
#: (CameraModel.check_lens) then tells whether the coefficients make a plausible mapping
_MAX_DIST = 1e4
#: a lens magnifies the image locally by 1/10 .. 10 of the ideal pinhole (barrel lenses reach
#: ~0.5, pincushion ~1.5); beyond that the coefficients are not a lens
_MAX_MAGNIFICATION = 10.0
_ROUND_TRIP_PX = 0.05
_PINHOLE_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")
_PINHOLE_NAMES += ("tau_x", "tau_y")


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera.

    Parameters
    ----------
    width, height : int
        Image size in pixels.
    K : ndarray
        ``(3, 3)`` camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    dist : ndarray
        Distortion coefficients (see module docstring); may be empty.
    model : {"pinhole", "fisheye"}
        Distortion model.
    rms_px : float or None
        RMS reprojection error of the calibration, if known.
    std_intrinsics : dict or None
        Standard deviation of each intrinsic parameter (``fx, fy, cx, cy, k1, ...``).
    meta : dict
        Other metadata (strings and numbers) carried through files.
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    model: str = "pinhole"
    rms_px: float | None = None
    std_intrinsics: dict[str, float] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.size != 9:
            raise InputError(f"camera_matrix must be 3x3, got {K.size} values")
        K = K.reshape(3, 3)
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        if self.model not in ("pinhole", "fisheye"):
            raise InputError(f"unknown camera model {self.model!r} (pinhole or fisheye)")
        ok = {"pinhole": (0, 4, 5, 8, 12, 14), "fisheye": (4,)}[self.model]
        if dist.size not in ok:
            raise InputError(
                f"{self.model} camera needs {' or '.join(map(str, ok))} distortion "
                f"coefficients, got {dist.size}"
            )
        integer("image_width", self.width, 1, _MAX_SIZE_PX, unit="px")
        integer("image_height", self.height, 1, _MAX_SIZE_PX, unit="px")
        _check_matrix(K, self.width, self.height)
        names = _dist_names(self.model, dist.size)
        for name, value in zip(names, dist, strict=True):
            finite(f"distortion coefficient {name}", value, -_MAX_DIST, _MAX_DIST)
        if self.rms_px is not None:
            finite("rms_px", self.rms_px, 0, 1e4, unit="px")
        for key, value in (self.std_intrinsics or {}).items():
            finite(f"std_intrinsics.{key}", value, 0)

    # ------------------------------------------------------------------ properties
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return (self.width, self.height)

    # ------------------------------------------------------------------ projection
    def project(self, X_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points to distorted pixel coordinates.

        Parameters
        ----------
        X_cam : ndarray
            ``(N, 3)`` points in the camera frame (any unit), ``Z > 0``.

        Returns
        -------
        ndarray
            ``(N, 2)`` pixel coordinates (OpenCV convention).
        """
        X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
        return self.distort(X[:, :2] / X[:, 2:3])

    def project_world(self, X_w: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
        """Project world points given the world-to-camera pose ``X_cam = R(rvec) X_w + tvec``."""
        import cv2

        R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
        X = np.asarray(X_w, dtype=np.float64).reshape(-1, 3) @ R.T + np.asarray(tvec).reshape(1, 3)
        return self.project(X)

    def distort(self, xy_norm: np.ndarray) -> np.ndarray:
        """Map normalised undistorted coordinates ``(X/Z, Y/Z)`` to distorted pixels.

        Parameters
        ----------
        xy_norm : ndarray
            ``(N, 2)`` normalised coordinates.

        Returns
        -------
        ndarray
            ``(N, 2)`` pixel coordinates (OpenCV convention).
        """
        xy = np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2)
        x, y = xy[:, 0], xy[:, 1]
        d = self.dist
        if self.model == "fisheye":
            r = np.hypot(x, y)
            th = np.arctan(r)
            th2 = th * th
            thd = th * (1 + th2 * (d[0] + th2 * (d[1] + th2 * (d[2] + th2 * d[3]))))
            scale = np.where(r > 1e-12, thd / np.maximum(r, 1e-300), 1.0)
            xd, yd = x * scale, y * scale
        else:
            c = np.zeros(12)
            c[: min(d.size, 12)] = d[:12]
            k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = c
            r2 = x * x + y * y
            r4 = r2 * r2
            r6 = r4 * r2
            radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
            if d.size == 14 and np.any(d[12:] != 0):
                raise InputError("tilted-sensor distortion (tau_x, tau_y) is not supported")
        K = self.K
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        return np.stack([u, v], axis=1)

    def undistort(self, uv_px: np.ndarray) -> np.ndarray:
        """Map distorted pixel coordinates to normalised undistorted coordinates.

        Iterates to convergence (OpenCV's default of 5 fixed iterations is not enough
        for sub-0.01 px work on strongly distorted lenses).

        Parameters
        ----------
        uv_px : ndarray
            ``(N, 2)`` distorted pixel coordinates (OpenCV convention).

        Returns
        -------
        ndarray
            ``(N, 2)`` normalised coordinates ``(X/Z, Y/Z)``.
        """
        import cv2

        uv = np.ascontiguousarray(np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2))
        if uv.shape[0] == 0:
            return np.zeros((0, 2))
        if self.model == "fisheye":
            out = cv2.fisheye.undistortPoints(uv, self.K, self.dist, criteria=(3, 100, 1e-14))
        elif self.dist.size == 0 or not np.any(self.dist):
            xy = np.linalg.solve(self.K, np.vstack([uv.reshape(-1, 2).T, np.ones(len(uv))]))
            return (xy[:2] / xy[2]).T
        else:
            out = cv2.undistortPoints(uv, self.K, self.dist, criteria=_UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)

    def undistort_px(self, uv_px: np.ndarray) -> np.ndarray:
        """Distorted pixels to undistorted pixels of the same camera matrix (ideal pinhole)."""
        xy = self.undistort(uv_px)
        K = self.K
        return np.stack(
            [K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]],
            axis=1,
        )

    # ------------------------------------------------------------------ checks
    def check_lens(self) -> None:
        """Refuse distortion coefficients that are not a plausible lens.

        On an 11 x 11 grid of pixels over the whole image: undistorting and distorting again
        must come back within 0.05 px (the mapping is one-to-one and invertible), the
        distortion must not fold the image (positive Jacobian determinant), and (pinhole
        model) its local linear magnification relative to the ideal pinhole must stay within
        1/10 .. 10 (``k1 = 1e6`` squeezes a 60 degree view into half a degree: 21x).

        Raises
        ------
        InputError
            Naming the pixel where the check fails and by how much.

        References
        ----------
        Brown, D. C. (1966). Decentering distortion of lenses. *Photogrammetric Engineering*
        32(3), 444-462 (the radial-tangential model: one-to-one within the image for a
        real lens).
        """
        if self.dist.size == 0 or not np.any(self.dist):
            return
        w, h = self.size
        u, v = np.meshgrid(np.linspace(0, w - 1, 11), np.linspace(0, h - 1, 11))
        grid = np.stack([u.ravel(), v.ravel()], axis=1)
        xy = self.undistort(grid)
        ok = np.all(np.isfinite(xy), axis=1)
        if self.model == "pinhole" and not ok.all():
            k = int(np.argmin(ok))
            raise InputError(
                f"the distortion coefficients are not a lens: pixel {_px(grid[k])} has no "
                "undistorted position"
            )
        grid, xy = grid[ok], xy[ok]
        if grid.size == 0:
            return
        err = np.hypot(*(self.distort(xy) - grid).T)
        k = int(np.argmax(err))
        if not err[k] <= _ROUND_TRIP_PX:
            raise InputError(
                "the distortion coefficients are not a lens (not one-to-one over the image): "
                f"pixel {_px(grid[k])} comes back {err[k]:.3g} px away through undistort and "
                f"distort (at most {_ROUND_TRIP_PX} px)"
            )
        e = 1e-6
        ju = (self.distort(xy + [e, 0]) - self.distort(xy - [e, 0])) / (2 * e)
        jv = (self.distort(xy + [0, e]) - self.distort(xy - [0, e])) / (2 * e)
        det = (ju[:, 0] * jv[:, 1] - ju[:, 1] * jv[:, 0]) / (self.fx * self.fy)
        k = int(np.argmin(det))
        if not det[k] > 0:
            raise InputError(
                f"the distortion coefficients fold the image near pixel {_px(grid[k])} "
                "(not one-to-one): not a lens"
            )
        if self.model == "pinhole":
            mag = np.sqrt(det)
            k = int(np.argmax(np.maximum(mag, 1 / mag)))
            if not 1 / _MAX_MAGNIFICATION <= mag[k] <= _MAX_MAGNIFICATION:
                raise InputError(
                    f"the distortion coefficients are not a plausible lens: they magnify the "
                    f"image {mag[k]:.3g}x at pixel {_px(grid[k])} (an ideal lens: 1x; "
                    f"accepted {1 / _MAX_MAGNIFICATION:g}x .. {_MAX_MAGNIFICATION:g}x)"
                )

    # ------------------------------------------------------------------ files
    @classmethod
    def load(cls, path: str | Path) -> CameraModel:
        """Read a camera file: OpenCV FileStorage YAML/XML/JSON or ROS ``camera_info`` YAML.

        Every field is checked (numbers finite and in range, a known distortion model, a
        matrix of the size it says, a plausible lens: :meth:`check_lens`); a file without
        distortion coefficients is read as an ideal lens, with a warning.

        Raises
        ------
        InputError
            If the file is missing, unreadable, not text, or has a missing or bad field
            (the message names the file and the field).
        """
        path = Path(path)
        if not path.is_file():
            raise InputError(f"camera file not found: {path}")
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise InputError(f"cannot read camera file {path}: {exc.strerror}") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            text = ""
        if not text.strip() or "\0" in text:
            why = "empty" if not raw.strip() else "not a text file"
            raise InputError(f"camera file {path} is {why} (OpenCV or ROS camera YAML expected)")
        from stvision.camera_files import read_fields

        fields = read_fields(path, text)
        try:
            if "dist" not in fields:
                log.warning(
                    "camera file %s has no distortion_coefficients: read as an ideal lens "
                    "(no distortion)",
                    path,
                )
            cam = cls(**fields)
            cam.check_lens()
        except InputError as exc:
            raise InputError(f"camera file {path}: {exc}") from None
        return cam

    def save(self, path: str | Path, **extra: Any) -> Path:
        """Write an OpenCV FileStorage YAML file (readable by ``cv2.FileStorage``).

        Parameters
        ----------
        path : str or Path
            Output file (``.yaml``).
        **extra
            Additional scalar, string or flat-dict (written as a map) entries, e.g.
            ``board={...}``; merged over :attr:`meta`.
        """
        import cv2

        from stvision import __version__

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", int(self.width))
            fs.write("image_height", int(self.height))
            fs.write("camera_matrix", self.K)
            fs.write("distortion_coefficients", self.dist.reshape(1, -1))
            fs.write("distortion_model", self.model)
            if self.rms_px is not None:
                fs.write("rms_px", float(self.rms_px))
            if self.std_intrinsics:
                _write_map(fs, "std_intrinsics", self.std_intrinsics)
            meta = {
                "tool": f"stvision {__version__}",
                "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            }
            meta.update(self.meta)
            meta.update(extra)
            for key, value in meta.items():
                if isinstance(value, dict):
                    _write_map(fs, key, value)
                elif isinstance(value, (bool, int, np.integer)):
                    fs.write(key, int(value))
                elif isinstance(value, (float, np.floating)):
                    fs.write(key, float(value))
                elif value is not None:
                    fs.write(key, str(value))
        finally:
            fs.release()
        return path

    def save_ros(self, path: str | Path, camera_name: str = "camera") -> Path:
        """Write a ROS ``camera_info`` YAML file (``plumb_bob``/``rational_polynomial``/
        ``equidistant``)."""
        import yaml

        if self.model == "fisheye":
            dm = "equidistant"
        else:
            dm = "plumb_bob" if self.dist.size <= 5 else "rational_polynomial"
        d = (
            self.dist
            if self.model == "fisheye"
            else np.pad(self.dist, (0, max(0, 5 - self.dist.size)))
        )
        P = np.hstack([self.K, np.zeros((3, 1))])
        data = {
            "image_width": int(self.width),
            "image_height": int(self.height),
            "camera_name": camera_name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": self.K.ravel().tolist()},
            "distortion_model": dm,
            "distortion_coefficients": {"rows": 1, "cols": int(d.size), "data": d.tolist()},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
            "projection_matrix": {"rows": 3, "cols": 4, "data": P.ravel().tolist()},
        }
        # not part of ROS's camera_info, but read back by load(): calibration quality
        if self.rms_px is not None:
            data["rms_px"] = float(self.rms_px)
        if self.std_intrinsics:
            data["std_intrinsics"] = {k: float(v) for k, v in self.std_intrinsics.items()}
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path


def _write_map(fs: Any, name: str, mapping: dict[str, Any]) -> None:
    import cv2

    fs.startWriteStruct(name, cv2.FILE_NODE_MAP)
    for key, value in mapping.items():
        if isinstance(value, (list, tuple)):
            fs.write(str(key), np.asarray(value, dtype=np.float64).reshape(1, -1))
        elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            fs.write(str(key), int(value))
        elif isinstance(value, (float, np.floating)):
            fs.write(str(key), float(value))
        else:
            fs.write(str(key), str(value))
    fs.endWriteStruct()


def _px(uv: np.ndarray) -> str:
    return f"({uv[0]:.0f}, {uv[1]:.0f})"


def _dist_names(model: str, n: int) -> tuple[str, ...]:
    if model == "fisheye":
        return ("k1", "k2", "k3", "k4")[:n]
    return _PINHOLE_NAMES[:n]


def _check_matrix(K: np.ndarray, width: int, height: int) -> None:
    """``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with finite, plausible entries."""
    for (i, j), name in np.ndenumerate(
        np.array([["fx", "skew", "cx"], ["K[1,0]", "fy", "cy"], ["K[2,0]", "K[2,1]", "K[2,2]"]])
    ):
        if not np.isfinite(K[i, j]):
            raise InputError(f"camera_matrix {name} is not finite ({K[i, j]})")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or abs(K[2, 2] - 1) > 1e-9:
        raise InputError(
            "camera_matrix must be [[fx, skew, cx], [0, fy, cy], [0, 0, 1]], got "
            f"{np.array2string(K, separator=', ').replace(chr(10), '')}"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError("camera matrix must have positive focal lengths")
    finite("camera_matrix fx", K[0, 0], 0, _MAX_FOCAL_PX, lo_open=True, unit="px")
    finite("camera_matrix fy", K[1, 1], 0, _MAX_FOCAL_PX, lo_open=True, unit="px")
    if K[0, 1] != 0:
        # OpenCV's distortion model (undistortPoints, projectPoints, calibrateCamera) has no
        # skew: a nonzero one would be ignored on one side of every mapping
        raise InputError(
            f"camera_matrix skew must be 0 (got {K[0, 1]:g} px): OpenCV's camera model, "
            "which stvision uses, has none; recalibrate without a skew term"
        )
    # the principal point near the image (within one image size of it)
    finite("camera_matrix cx", K[0, 2], -width, 2 * width, unit="px")
    finite("camera_matrix cy", K[1, 2], -height, 2 * height, unit="px")
