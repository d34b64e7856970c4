"""The scenario frame: origin at the focal agent's last observed position, +x its heading."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    origin: np.ndarray  # (2,) city frame
    rotation: float  # city-frame heading of the local +x axis

    @property
    def matrix(self) -> np.ndarray:
        """R (2, 2): city = R @ local + origin."""
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        return np.array([[c, -s], [s, c]])

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) city -> local."""
        return (np.asarray(xy) - self.origin) @ self.matrix

    def to_city(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) local -> city."""
        return np.asarray(xy) @ self.matrix.T + self.origin

    def vec_to_local(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v) @ self.matrix

    def angle_to_local(self, a: np.ndarray) -> np.ndarray:
        return np.asarray(a) - self.rotation


def focal_frame(positions: np.ndarray, headings: np.ndarray, focal: int, t: int) -> Frame:
    """Frame of the focal agent at step ``t``."""
    return Frame(np.asarray(positions[focal, t], np.float64), float(headings[focal, t]))
