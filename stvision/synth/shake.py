"""Camera shake of the synthetic scene: a tripod resonance plus a slow sway, seeded.

In a shake-table lab the camera stands on a tripod or a bracket that the test itself shakes:
the tripod rings at a resonance of 5-15 Hz and the floor sways slowly. Each of the camera's
six degrees of freedom (rotation about, and translation of the optical centre along, the
camera's x, y and z axes) is modelled as a sum of sinusoids:

- the resonance: ``n_resonance`` components whose frequencies are drawn from a Lorentzian
  (the power spectrum of a lightly damped oscillator) centred on the axis's resonance
  ``f_r`` with half width ``zeta * f_r``, so the motion rings and beats like a driven
  tripod; each axis's ``f_r`` is the scene's resonance times a factor within +-15 %;
- the sway: ``n_sway`` components with frequencies uniform in ``sway_band_hz``.

The amplitudes are scaled so that each axis has the requested RMS (of the process; a short
clip's sample RMS differs by its slow sway). Values, velocities and times are exact
(analytic), so the truth at each frame's mid-exposure is exact.

Conventions: ``omega_rad`` is the rotation vector of the camera body and ``centre_mm`` the
displacement of its optical centre, both in the rest camera's axes (x right, y down, z along
the optical axis). A point with rest-camera coordinates ``X0`` has shaken-camera coordinates
``X1 = R(omega)^T (X0 - centre)``, so the world-to-camera pose ``(R0, t0)`` becomes
``R1 = R(omega)^T R0``, ``t1 = R(omega)^T (t0 - centre)``.

References
----------
.. [1] Clough, R. W. and Penzien, J. (1993) *Dynamics of Structures*, 2nd ed., ch. 21
   (random vibration of a single-degree-of-freedom oscillator: its Lorentzian-like
   response spectrum).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stvision.errors import UserError

__all__ = ["ShakeSpec", "CameraShake", "SHAKE_COLUMNS"]

#: Columns of ``camera_motion.csv`` (the renderer's truth of the camera's motion).
SHAKE_COLUMNS = (
    "frame",
    "time_s",
    "rx_mrad",
    "ry_mrad",
    "rz_mrad",
    "cx_mm",
    "cy_mm",
    "cz_mm",
)


@dataclass(frozen=True)
class ShakeSpec:
    """How the camera shakes (all zero: a still camera).

    Attributes
    ----------
    rotation_mrad : float
        RMS rotation about each camera axis, mrad.
    translation_mm : float
        RMS displacement of the optical centre along each camera axis, mm.
    resonance_hz : float or None
        Tripod resonance; None: drawn from the seed, uniform in 5-15 Hz.
    zeta : float
        Damping ratio of the resonance (its spectral half width is ``zeta * f_r``).
    sway_share : float
        Share of each axis's variance in the slow sway (0..1).
    sway_band_hz : (float, float)
        Frequency band of the sway, Hz.
    n_resonance, n_sway : int
        Sinusoids of the resonance and of the sway per axis.
    """

    rotation_mrad: float = 0.0
    translation_mm: float = 0.0
    resonance_hz: float | None = None
    zeta: float = 0.04
    sway_share: float = 0.3
    sway_band_hz: tuple[float, float] = (0.1, 0.8)
    n_resonance: int = 16
    n_sway: int = 4

    def __post_init__(self) -> None:
        if self.rotation_mrad < 0 or self.translation_mm < 0:
            raise UserError(
                "camera shake must be >= 0 (--camera-shake-mrad, --camera-shake-mm), got "
                f"{self.rotation_mrad} mrad and {self.translation_mm} mm"
            )
        if self.resonance_hz is not None and not self.resonance_hz > 0:
            raise UserError(f"camera resonance must be > 0 Hz, got {self.resonance_hz}")
        if not 0 <= self.sway_share <= 1:
            raise UserError(f"camera sway share must be in [0, 1], got {self.sway_share}")
        if not 0 < self.zeta < 1:
            raise UserError(f"camera resonance damping must be in (0, 1), got {self.zeta}")

    @property
    def active(self) -> bool:
        """True when the camera moves."""
        return self.rotation_mrad > 0 or self.translation_mm > 0


class CameraShake:
    """The seeded shake of one scene (see the module docstring).

    Parameters
    ----------
    spec : ShakeSpec
    seed : int
        The scene's seed.
    """

    def __init__(self, spec: ShakeSpec, seed: int = 0) -> None:
        self.spec = spec
        rng = np.random.default_rng([int(seed), 0x5AA4E])
        base = spec.resonance_hz if spec.resonance_hz is not None else rng.uniform(5.0, 15.0)
        self.resonance_hz = np.empty(6)
        self._f = []  # per axis: frequencies (Hz)
        self._a = []  # amplitudes (rad or mm)
        self._p = []  # phases
        rms = [spec.rotation_mrad * 1e-3] * 3 + [spec.translation_mm] * 3
        for k in range(6):
            fr = float(base) * rng.uniform(0.85, 1.15)
            self.resonance_hz[k] = fr
            hw = spec.zeta * fr
            u = rng.uniform(-1.0, 1.0, spec.n_resonance) * math.atan(5.0)
            f_res = fr + hw * np.tan(u)  # Lorentzian, clipped at +-5 half widths
            f_sway = rng.uniform(*spec.sway_band_hz, spec.n_sway)
            a_res = np.full(spec.n_resonance, 1.0)
            a_sway = rng.uniform(0.5, 1.0, spec.n_sway)
            # scale: sum a^2 / 2 = share * rms^2 for each part
            a_res *= math.sqrt(2 * (1 - spec.sway_share) / np.sum(a_res**2)) * rms[k]
            a_sway *= math.sqrt(2 * spec.sway_share / np.sum(a_sway**2)) * rms[k]
            self._f.append(np.concatenate([f_res, f_sway]))
            self._a.append(np.concatenate([a_res, a_sway]))
            self._p.append(rng.uniform(0, 2 * np.pi, spec.n_resonance + spec.n_sway))

    @property
    def active(self) -> bool:
        return self.spec.active

    def motion(self, t_s: np.ndarray | float) -> np.ndarray:
        """``(N, 6)``: rotation vector (rad) and centre displacement (mm) at times ``t_s``."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        out = np.zeros((t.size, 6))
        if not self.active:
            return out
        for k in range(6):
            ph = 2 * np.pi * np.outer(t, self._f[k]) + self._p[k]
            out[:, k] = np.sin(ph) @ self._a[k]
        return out

    def pose(
        self, rvec0: np.ndarray, tvec0: np.ndarray, t_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The shaken world-to-camera pose ``(rvec, tvec)`` at time ``t_s``."""
        import cv2

        m = self.motion(t_s)[0]
        R0 = cv2.Rodrigues(np.asarray(rvec0, dtype=np.float64))[0]
        Rd = cv2.Rodrigues(m[:3])[0]
        R1 = Rd.T @ R0
        t1 = Rd.T @ (np.asarray(tvec0, dtype=np.float64).ravel() - m[3:])
        return cv2.Rodrigues(R1)[0].ravel(), t1

    def max_image_shift_px(self, focal_px: float, distance_mm: float) -> float:
        """An upper bound of the shake's image motion (px) at a plane ``distance_mm`` away."""
        if not self.active:
            return 0.0
        amp = [float(np.sum(np.abs(a))) for a in self._a]
        # pan/tilt grow by (1 + x^2) <= 1.6 toward the image corners; roll and the distance
        # change move a point by at most its radius (< the focal length in px)
        rot = 1.6 * math.sqrt(amp[0] ** 2 + amp[1] ** 2) + amp[2]
        trans = (1.6 * math.sqrt(amp[3] ** 2 + amp[4] ** 2) + amp[5]) / distance_mm
        return float(focal_px * (rot + trans))

    def info(self) -> dict[str, object]:
        """A JSON-able description (for ``scene.json``)."""
        return {
            "rotation_mrad_rms_per_axis": self.spec.rotation_mrad,
            "translation_mm_rms_per_axis": self.spec.translation_mm,
            "resonance_hz": [round(float(f), 4) for f in self.resonance_hz],
            "zeta": self.spec.zeta,
            "sway_share": self.spec.sway_share,
            "sway_band_hz": list(self.spec.sway_band_hz),
            "convention": "rx..rz: rotation vector of the camera body, cx..cz: displacement "
            "of its optical centre, both in the rest camera's axes (x right, y down, z "
            "optical axis); X_shaken = R(r)^T (X_rest - c)",
        }
