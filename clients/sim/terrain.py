"""Terrain height field for hills: a sum of anisotropic Gaussian bumps.

``z(x, y) = sum_k h_k exp(-((x - x_k)^2 / (2 sx_k^2) + (y - y_k)^2 / (2 sy_k^2)))`` [m].
The road surface, sidewalks and actors all sit on this surface, so the two lanes of a road
and the camera's view agree. The grade along a heading ``psi`` is the directional
derivative ``dz/ds = grad z . [cos psi, sin psi]`` (dimensionless, 0.08 = 8 %).
A terrain with no bumps is flat at ``z = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Terrain"]


@dataclass(frozen=True)
class Terrain:
    """Sum of Gaussian bumps.

    Attributes:
        bumps: tuples ``(x_m, y_m, height_m, sigma_x_m, sigma_y_m)``; a negative height is a valley.
    """

    bumps: tuple[tuple[float, float, float, float, float], ...] = ()

    @property
    def flat(self) -> bool:
        """True when the terrain is the plane ``z = 0``."""
        return len(self.bumps) == 0

    def height(self, x_m: np.ndarray | float, y_m: np.ndarray | float) -> np.ndarray:
        """Height ``z(x, y)`` [m], broadcasting ``x_m`` against ``y_m``."""
        x = np.asarray(x_m, dtype=float)
        y = np.asarray(y_m, dtype=float)
        z = np.zeros(np.broadcast(x, y).shape)
        for bx, by, h, sx, sy in self.bumps:
            z = z + h * np.exp(-((x - bx) ** 2 / (2 * sx * sx) + (y - by) ** 2 / (2 * sy * sy)))
        return z

    def gradient(self, x_m: np.ndarray | float, y_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """``(dz/dx, dz/dy)`` (dimensionless), analytic."""
        x = np.asarray(x_m, dtype=float)
        y = np.asarray(y_m, dtype=float)
        gx = np.zeros(np.broadcast(x, y).shape)
        gy = np.zeros_like(gx)
        for bx, by, h, sx, sy in self.bumps:
            e = h * np.exp(-((x - bx) ** 2 / (2 * sx * sx) + (y - by) ** 2 / (2 * sy * sy)))
            gx = gx - e * (x - bx) / (sx * sx)
            gy = gy - e * (y - by) / (sy * sy)
        return gx, gy

    def grade(self, x_m: float, y_m: float, yaw_rad: float) -> float:
        """Grade ``dz/ds`` along heading ``yaw_rad`` at one point."""
        if self.flat:
            return 0.0
        gx, gy = self.gradient(x_m, y_m)
        return float(gx * np.cos(yaw_rad) + gy * np.sin(yaw_rad))
