"""Pinhole camera: orthonormal basis, primary rays and projection (numpy twin of the kernel's).

Image convention (docs/design.md §3.1): row 0 at the top, x right, y down, pixel centres at (x+0.5, y+0.5).
A view-space point (right r, up u, forward f) lands at
``px = (r / (f·tx) + 1)·W/2`` and ``py = (1 − u / (f·ty))·H/2`` with ``ty = tan(fov/2)``,
``tx = ty·W/H``. Linear depth is ``f`` (distance along the camera axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracer.scene import CameraKey


@dataclass(frozen=True)
class Camera:
    eye: np.ndarray
    right: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    tan_x: float
    tan_y: float
    width: int
    height: int

    @staticmethod
    def from_key(key: CameraKey, width: int, height: int) -> Camera:
        eye = np.asarray(key.eye, dtype=np.float64)
        fwd = np.asarray(key.target, dtype=np.float64) - eye
        n = np.linalg.norm(fwd)
        if n == 0:
            raise ValueError("camera: eye and target coincide")
        fwd /= n
        right = np.cross(fwd, np.asarray(key.up, dtype=np.float64))
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("camera: view direction is parallel to up")
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        ty = float(np.tan(np.radians(key.fov) / 2))
        return Camera(eye, right, up, fwd, ty * width / height, ty, width, height)

    def packed(self) -> np.ndarray:
        """(4,4) float32 rows for the kernel: eye, right·tan_x, up·tan_y, forward."""
        return np.array([[*self.eye, 0.0], [*(self.right * self.tan_x), 0.0],
                         [*(self.up * self.tan_y), 0.0], [*self.forward, 0.0]], dtype=np.float32)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (...,3) -> (pixel coords (...,2), linear depth (...))."""
        d = np.asarray(points, dtype=np.float64) - self.eye
        r, u, f = d @ self.right, d @ self.up, d @ self.forward
        with np.errstate(divide="ignore", invalid="ignore"):
            px = (r / (f * self.tan_x) + 1.0) * 0.5 * self.width
            py = (1.0 - u / (f * self.tan_y)) * 0.5 * self.height
        return np.stack([px, py], axis=-1), f

    def ray_directions(self) -> np.ndarray:
        """(H,W,3) unit directions through the pixel centres."""
        x = (np.arange(self.width) + 0.5) / self.width * 2.0 - 1.0
        y = 1.0 - (np.arange(self.height) + 0.5) / self.height * 2.0
        d = (self.forward + x[None, :, None] * self.tan_x * self.right
             + y[:, None, None] * self.tan_y * self.up)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)
