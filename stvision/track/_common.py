"""Small helpers shared by the trackers (image conversion, invalid observations, prediction)."""

from __future__ import annotations

import numpy as np

from stvision.records import Observation

__all__ = ["invalid_observation", "MotionPredictor", "NAN_COV"]

NAN_COV = np.full((2, 2), np.nan)


def invalid_observation(frame: int, t_s: float, target: str, quality: float = 0.0) -> Observation:
    """An invalid observation: NaN position and covariance."""
    nan = float("nan")
    return Observation(frame, t_s, target, nan, nan, NAN_COV.copy(), None, float(quality), False)


class MotionPredictor:
    """Constant-velocity prediction of a 2-D image position from the last valid positions.

    Velocity is estimated from the last two valid positions when they are at most
    ``max_gap`` frames apart; otherwise it is zero (a stale velocity after a long
    occlusion predicts garbage).
    """

    def __init__(self, max_gap: int = 3) -> None:
        self.max_gap = max_gap
        self.reset()

    def reset(self) -> None:
        self.last: np.ndarray | None = None
        self.last_frame: int | None = None
        self.velocity = np.zeros(2)  # px per frame

    def update(self, frame: int, position: np.ndarray) -> None:
        p = np.asarray(position, dtype=np.float64)
        if self.last is not None and self.last_frame is not None:
            gap = frame - self.last_frame
            if 0 < gap <= self.max_gap:
                self.velocity = (p - self.last) / gap
            else:
                self.velocity = np.zeros(2)
        self.last = p
        self.last_frame = frame

    def predict(self, frame: int) -> np.ndarray | None:
        """Predicted position at ``frame`` (None before the first update)."""
        if self.last is None or self.last_frame is None:
            return None
        gap = frame - self.last_frame
        if gap > self.max_gap:
            return self.last.copy()
        return self.last + self.velocity * gap

    def step(self, frame: int) -> np.ndarray:
        """Predicted motion from the last valid position to ``frame`` (px)."""
        p = self.predict(frame)
        if p is None or self.last is None:
            return np.zeros(2)
        return p - self.last
