"""Keyframed values: linear interpolation between keyed frames, held constant outside the keys."""

from __future__ import annotations

import numpy as np


class Keyed:
    """A vector-valued function of the frame number given by keys ``{frame: vector}``."""

    def __init__(self, keys: dict[int, np.ndarray]):
        if not keys:
            raise ValueError("keys: need at least one key")
        self.frames = np.array(sorted(keys), dtype=np.float64)
        self.values = np.stack([np.asarray(keys[int(f)], dtype=np.float64) for f in self.frames])

    def at(self, frame: float) -> np.ndarray:
        f = self.frames
        if frame <= f[0]:
            return self.values[0].copy()
        if frame >= f[-1]:
            return self.values[-1].copy()
        i = int(np.searchsorted(f, frame, side="right")) - 1
        t = (frame - f[i]) / (f[i + 1] - f[i])
        return (1.0 - t) * self.values[i] + t * self.values[i + 1]


def rotation_matrix(degrees_xyz) -> np.ndarray:
    """3x3 rotation: about x, then y, then z (angles in degrees): ``Rz @ Ry @ Rx``."""
    ax, ay, az = np.radians(np.asarray(degrees_xyz, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx
