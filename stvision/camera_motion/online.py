"""The camera's motion frame by frame, live: :class:`OnlineCameraMotion`.

The same fit as offline (:mod:`~stvision.camera_motion.fit`), for one frame at a time and
causal: a frame's motion comes from that frame's references only, so it adds no lag. Each
decorrelated component of the motion (see :mod:`~stvision.camera_motion.estimate`) is
multiplied by a gain ``g = max(0, 1 - noise / variance)`` (the Wiener gain of a white
signal, [1]_) learned over the last ``window_s`` seconds by :meth:`OnlineCameraMotion.update`
(run between frames, after a frame's feedback is sent): 0 for a component whose motion is not
significant (:func:`~stvision.camera_motion.spectral.significance`), so a still camera is not
compensated and gets none of the references' noise. The first assessment comes after
``first_s`` seconds (0.5 s), then every half second over the last ``window_s`` (2 s); before
it nothing is applied (as with a still camera). The same window detects a reference that
moves relative to the others
(:func:`~stvision.camera_motion.fit.inconsistent_references`): it is named in a warning and
dropped. A frame without a usable reference is invalid once the camera is known to move.

References
----------
.. [1] Wiener, N. (1949) *Extrapolation, Interpolation, and Smoothing of Stationary Time
   Series*, MIT Press.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from stvision.camera_motion.estimate import MIN_EFFECT_PX
from stvision.camera_motion.fit import MAX_AMPLIFICATION, admissible, inconsistent_references, model
from stvision.camera_motion.points import FixedPoints, interaction_matrix
from stvision.camera_motion.spectral import significance
from stvision.records import Observation

__all__ = ["OnlineCameraMotion"]

log = logging.getLogger(__name__)


class OnlineCameraMotion:
    """Per-frame camera motion for the live pipeline (see module docstring).

    Parameters
    ----------
    points : FixedPoints
        The references' fixed points (from the pose warm-up frames).
    G0 : (3, 3)
        The plane at rest (:meth:`stvision.geometry.PlaneMapper.plane_matrix`).
    X_targets : (T, 3)
        Rest 3-D positions of the published targets.
    fs_hz : float
        Frame rate (for the significance test's spectrum).
    mode : {"auto", "on", "off"}
        ``on``: every component always applied (gain 1); ``off``: measured, never applied.
    first_s : float
        Frames before the first assessment (seconds).
    window_s : float
        Length of the window the gains and the consistency check use.

    Each point has unit weight (the references' own uncertainties are not used live).
    """

    def __init__(
        self,
        points: FixedPoints,
        G0: np.ndarray,
        X_targets: np.ndarray,
        fs_hz: float,
        *,
        mode: str = "auto",
        window_s: float = 2.0,
        first_s: float = 0.5,
    ) -> None:
        self.points = points
        self.G0 = np.asarray(G0, dtype=np.float64)
        self.mode = mode
        self.fs_hz = float(fs_hz)
        self.Jt = interaction_matrix(X_targets, points.z_c) if len(X_targets) else points.jacobian()
        J = points.jacobian()
        self.model = admissible(J, np.ones(points.n_points), self.Jt).name
        self.idx = list(model(self.model).params)
        k = len(self.idx)
        A = np.einsum("pai,paj->ij", J[:, :, self.idx], J[:, :, self.idx])
        lam, V = np.linalg.eigh(A)
        lam = np.clip(lam, 1e-300, None)
        self._W = np.sqrt(lam)[:, None] * V.T
        self._Winv = V / np.sqrt(lam)[None, :]
        self.gain = np.ones(k) if mode == "on" else np.zeros(k)
        self.assessed = False
        self.excluded: dict[str, str] = {}
        self._on = np.ones(points.n_points, bool)
        self._patterns: dict[bytes, tuple[list[int], np.ndarray, np.ndarray] | None] = {}
        n = max(32, int(round(window_s * self.fs_hz)))
        self._q = np.zeros((n, k))
        self._qok = np.zeros(n, bool)
        self._obs = np.zeros((n, points.n_points, 2))
        self._w = np.zeros((n, points.n_points))
        self._i = 0
        self._filled = 0
        self._first = min(n, max(32, int(round(first_s * self.fs_hz))))
        self.noise_var = np.full(k, np.nan)
        self.signal_var = np.zeros(k)
        self.cov = np.zeros((6, 6))  # error covariance of the applied motion (latest gains)
        self.last_p = np.zeros(6)
        self.frames_without_reference = 0
        import scipy.fft  # noqa: F401 - imported here, not in a frame's time budget

    @property
    def active(self) -> bool:
        """Whether any component is applied (``mode="off"``: never)."""
        return self.mode != "off" and bool(np.any(self.gain > 0))

    def _pattern(self, seen: np.ndarray) -> tuple[list[int], np.ndarray, np.ndarray] | None:
        """Model indices, ``(J^T J)^-1 J^T``-ready Jacobian and inverse for a visibility."""
        key = seen.tobytes()
        if key not in self._patterns:
            J = self.points.jacobian()[seen]
            m = admissible(J, np.ones(len(J)), self.Jt, self.model, MAX_AMPLIFICATION)
            if not m.params:
                self._patterns[key] = None
            else:
                idx = list(m.params)
                Jm = J[:, :, idx]
                A = np.einsum("pai,paj->ij", Jm, Jm)
                self._patterns[key] = (idx, Jm, np.linalg.inv(A))
        return self._patterns[key]

    def step(self, by_name: Mapping[str, Observation]) -> tuple[np.ndarray | None, bool]:
        """This frame's rest homography ``(3, 3)`` (None: no correction) and validity.

        Invalid (False) when no reference is usable while the motion is applied: never
        mapped with a stale pose.
        """
        pts = self.points
        uv = np.full((pts.n_points, 2), np.nan)
        for r, name in enumerate(pts.names):
            o = by_name.get(name)
            if o is None or not o.valid:
                continue
            sel = np.flatnonzero(pts.point_ref == r)
            for q in sel:
                k = int(pts.point_corner[q])
                if k < 0:
                    uv[q] = o.u_px, o.v_px
                elif o.corners_px is not None:
                    uv[q] = o.corners_px[k]
        seen = np.isfinite(uv).all(axis=1) & self._on
        pat = self._pattern(seen) if seen.any() else None
        if pat is None:
            self.frames_without_reference += 1
            self._push(None, None, None)
            return None, not self.active
        xy = pts.image.normalise(uv[seen])
        idx, Jm, Ainv = pat
        p = np.zeros(6)
        X0 = pts.X0[seen]
        for _ in range(2):
            e = xy - _project(X0, p, pts.z_c)
            p[idx] += Ainv @ np.einsum("pai,pa->i", Jm, e)
        obs = np.zeros((pts.n_points, 2))
        obs[seen] = xy
        full = idx == self.idx
        q = self._W @ p[self.idx] if full else None
        self._push(q, obs, seen.astype(float))
        if not self.active:
            return None, True
        if q is not None:
            p = np.zeros(6)
            p[self.idx] = self._Winv @ (self.gain * q)
        self.last_p = p
        return _homography(p, self.G0, pts.z_c), True

    def _push(self, q: np.ndarray | None, obs: np.ndarray | None, w: np.ndarray | None) -> None:
        i = self._i % len(self._q)
        if q is None:
            self._qok[i] = False
        else:
            self._q[i] = q
            self._qok[i] = True
        if obs is None:
            self._w[i] = 0.0
        else:
            self._obs[i] = obs
            self._w[i] = w  # type: ignore[assignment]
        self._i += 1
        self._filled = min(self._filled + 1, len(self._q))

    def update(self) -> bool:
        """Re-learn the gains (and check the references) over the frames of the window so far.

        Returns True when it ran. Cheap (a DCT of the window per component); the live
        pipeline calls it every half window, after a frame's feedback is sent.
        """
        n = len(self._q)
        if self._filled < self._first:
            return False
        order = np.roll(np.arange(n), -(self._i % n))[n - self._filled :]
        q, ok = self._q[order], self._qok[order]
        self._check_references(self._obs[order], self._w[order])
        f = self.points.image.f_px
        gains = np.zeros(len(self.idx))
        var_c = np.zeros(len(self.idx))
        Jc = np.einsum("tai,ic->tac", self.Jt[:, :, self.idx], self._Winv)
        effect_gain = np.sqrt(np.mean(np.sum(Jc**2, axis=1) / 2, axis=0))
        for c in range(len(self.idx)):
            st = significance(q[:, c], ok, self.fs_hz)
            self.noise_var[c], self.signal_var[c] = st.noise_var, st.signal_var
            effect = np.sqrt(max(st.signal_var, 0.0)) * effect_gain[c] * f
            if self.mode == "on" or (st.significant and effect >= MIN_EFFECT_PX):
                total = st.signal_var + st.noise_var
                gains[c] = max(0.0, 1.0 - st.noise_var / total) if total > 0 else 0.0
                var_c[c] = gains[c] * st.noise_var
            else:
                var_c[c] = max(st.signal_var, 0.0)
        if self.mode != "off":
            self.gain = gains
        full = np.zeros((6, 6))
        full[np.ix_(self.idx, self.idx)] = (self._Winv * var_c[None, :]) @ self._Winv.T
        self.cov = full
        self.assessed = True
        return True

    def _check_references(self, obs: np.ndarray, w: np.ndarray) -> None:
        """Drop references that move relative to the others (warned once)."""
        if len(self.points.names) < 2:
            return
        pts = self.points
        x = np.where(w[..., None] > 0, obs, np.nan)
        # a live window has no per-point weights beyond seen / not seen: unit noise
        ww = np.where(w > 0, 1.0 / (1e-3 / pts.image.f_px) ** 2, 0.0)
        bad = inconsistent_references(pts, np.nan_to_num(x), ww)
        for name, why in bad.items():
            if name in self.excluded:
                continue
            self.excluded[name] = why
            log.warning("reference %r excluded from the camera motion: %s", name, why)
            self._on[pts.point_ref == pts.names.index(name)] = False
            self._patterns.clear()

    def target_cov(self, xy0: np.ndarray) -> np.ndarray:
        """``(T, 2, 2)`` covariance the applied motion adds at rest positions ``xy0``."""
        J = interaction_matrix(self.points.on_plane(xy0), self.points.z_c)
        return np.einsum("tai,ij,tbj->tab", J, self.cov, J)

    def summary(self) -> str:
        """The camera-stability check of the run so far."""
        names = ", ".join(n for n in self.points.names if n not in self.excluded)
        if not self.assessed:
            return f"camera motion: not assessed yet (references {names}; not compensated)"
        if not self.active:
            return f"camera still within the noise (references {names}): not compensated"
        rot = np.sqrt(
            np.clip(np.diag(self._Winv @ np.diag(self.signal_var) @ self._Winv.T), 0, None)
        )
        return (
            f"camera motion compensated live ({self.model}; references {names}; "
            f"{int(np.count_nonzero(self.gain))} of {len(self.gain)} components), "
            f"rotation RMS ~{1e3 * float(np.sqrt(np.sum(rot[: min(3, len(rot))] ** 2))):.3g} mrad"
            + (
                f", {self.frames_without_reference} frames without a reference"
                if self.frames_without_reference
                else ""
            )
        )


def _project(X0: np.ndarray, p: np.ndarray, z_c: float) -> np.ndarray:
    """Normalised positions of points ``X0`` (P, 3) under one motion ``p`` (6,)."""
    import cv2

    R = cv2.Rodrigues(p[:3])[0]
    X1 = X0 @ R.T + z_c * p[3:]
    return X1[:, :2] / X1[:, 2:3]


def _homography(p: np.ndarray, G0: np.ndarray, z_c: float) -> np.ndarray:
    """:func:`~stvision.camera_motion.estimate.plane_homographies` of one motion."""
    import cv2

    G1 = cv2.Rodrigues(p[:3])[0] @ G0
    G1[:, 2] += z_c * p[3:]
    return G0 @ np.linalg.inv(G1)
