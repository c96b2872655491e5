"""Per-frame observation arrays of an offline extraction: :class:`ObservationStore`."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from stvision.records import Frame, Observation

__all__ = ["ObservationStore"]


class ObservationStore:
    """Growable per-frame arrays of the observations of T targets (no images).

    A frame costs a few hundred bytes: frame index, time, capture time, and per target
    the pixel centre, its covariance (``cuu, cuv, cvv``, float32), quality, validity and,
    when any target is a tag, its four corners. Capacity doubles as frames arrive.

    Parameters
    ----------
    names : sequence of str
        The targets, one column each, in this order.
    corners : bool
        Keep the tag corners (needed for the reference-tag plane pose).
    """

    _KEYS = ("frame", "t_s", "t_capture_ns", "uv", "cov", "quality", "valid")

    def __init__(self, names: Sequence[str], corners: bool, *, capacity: int = 1024) -> None:
        self.names = list(names)
        #: column of each target name
        self.col = {n: j for j, n in enumerate(self.names)}
        #: number of frames stored
        self.n = 0
        self._has_corners = bool(corners)
        self._cap = 0
        self._a: dict[str, np.ndarray] = {}
        self._grow(capacity)

    @property
    def has_corners(self) -> bool:
        """Whether tag corners are stored (``view("corners")``)."""
        return self._has_corners

    @property
    def keys(self) -> tuple[str, ...]:
        """The names of the stored arrays."""
        return self._KEYS + (("corners",) if self._has_corners else ())

    def _grow(self, cap: int) -> None:
        T = len(self.names)
        new = {
            "frame": np.zeros(cap, np.int64),
            "t_s": np.zeros(cap, np.float64),
            "t_capture_ns": np.zeros(cap, np.int64),
            "uv": np.full((cap, T, 2), np.nan),
            "cov": np.full((cap, T, 3), np.nan, np.float32),  # cuu, cuv, cvv
            "quality": np.full((cap, T), np.nan, np.float32),
            "valid": np.zeros((cap, T), bool),
        }
        if self._has_corners:
            new["corners"] = np.full((cap, T, 4, 2), np.nan)
        for k, a in new.items():
            if self.n:
                a[: self.n] = self._a[k][: self.n]
        self._a = new
        self._cap = cap

    def append(self, frame: Frame, observations: Iterable[Observation]) -> None:
        """Store one frame's observations (targets not in ``names`` are ignored)."""
        if self.n == self._cap:
            self._grow(max(1024, 2 * self._cap))
        a, i = self._a, self.n
        a["frame"][i] = frame.index
        a["t_s"][i] = frame.t_s
        a["t_capture_ns"][i] = frame.t_capture_ns
        for o in observations:
            j = self.col.get(o.target)
            if j is None:
                continue
            ok = bool(o.valid) and math.isfinite(o.u_px) and math.isfinite(o.v_px)
            a["valid"][i, j] = ok
            a["quality"][i, j] = o.quality
            if not ok:
                continue
            a["uv"][i, j] = (o.u_px, o.v_px)
            c = np.asarray(o.cov_px2, dtype=np.float64).reshape(2, 2)
            a["cov"][i, j] = (c[0, 0], c[0, 1], c[1, 1])
            if self._has_corners and o.corners_px is not None:
                a["corners"][i, j] = np.asarray(o.corners_px, dtype=np.float64).reshape(4, 2)
        self.n += 1

    def view(self, key: str) -> np.ndarray:
        """The stored frames of array ``key`` (a view, not a copy)."""
        return self._a[key][: self.n]

    def cov_full(self) -> np.ndarray:
        """Pixel covariances as (N, T, 2, 2) float64 matrices."""
        c = self.view("cov").astype(np.float64)
        out = np.empty(c.shape[:2] + (2, 2))
        out[..., 0, 0] = c[..., 0]
        out[..., 0, 1] = out[..., 1, 0] = c[..., 1]
        out[..., 1, 1] = c[..., 2]
        return out

    def observation(self, i: int, j: int) -> Observation:
        """The :class:`Observation` of stored frame ``i``, target column ``j``."""
        a = self._a
        ok = bool(a["valid"][i, j])
        c = a["cov"][i, j].astype(np.float64)
        cov = np.array([[c[0], c[1]], [c[1], c[2]]])
        corners = None
        if self._has_corners and np.all(np.isfinite(a["corners"][i, j])):
            corners = a["corners"][i, j].copy()
        u, v = a["uv"][i, j]
        return Observation(
            int(a["frame"][i]),
            float(a["t_s"][i]),
            self.names[j],
            float(u),
            float(v),
            cov,
            corners,
            float(a["quality"][i, j]),
            ok,
        )

    def subset(self, columns: Sequence[int]) -> ObservationStore:
        """A store of the same frames with only the target ``columns`` (in that order)."""
        cols = list(columns)
        out = ObservationStore([self.names[j] for j in cols], self._has_corners, capacity=0)
        for k in self.keys:
            v = self.view(k)
            out._a[k] = v if v.ndim == 1 else v[:, cols]
        out.n = out._cap = self.n
        return out

    @classmethod
    def merge(cls, stores: Sequence[ObservationStore]) -> ObservationStore:
        """Concatenate stores of the same targets (in the given order) into one."""
        first = stores[0]
        n = sum(s.n for s in stores)
        out = cls(first.names, first._has_corners, capacity=max(n, 1))
        i = 0
        for st in stores:
            for k in out.keys:
                out._a[k][i : i + st.n] = st.view(k)
            i += st.n
        out.n = n
        return out
