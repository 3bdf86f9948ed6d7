"""A simulated laser tracker (Leica AT960 class) measuring the fixture's three target balls.

Noise follows the ISO 10360-10 style specification of docs/design.md section 8: maximum permissible
error ``MPE(d) = 15 um + 6 um/m * d``; the typical error is half the MPE, and the per-coordinate
standard deviation is set so that the typical error is two standard deviations:
``sigma(d) = 0.5 * MPE(d) / 2``. Every shot is independent; repeated shots average down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from robot.transforms import make_transform


@dataclass(frozen=True)
class LaserTracker:
    """A laser tracker placed in the room.

    Attributes
    ----------
    T_laser_base : (4, 4) ndarray
        The robot base in the tracker frame O.
    mpe_constant_mm, mpe_per_m_mm : float
        MPE = constant + per_m * distance (m).
    typical_fraction : float
        Typical error as a fraction of the MPE.
    """

    T_laser_base: np.ndarray
    mpe_constant_mm: float = 0.015
    mpe_per_m_mm: float = 0.006
    typical_fraction: float = 0.5

    def sigma_mm(self, distance_mm: np.ndarray) -> np.ndarray:
        """Per-coordinate standard deviation of one shot at a distance, mm."""
        mpe = self.mpe_constant_mm + self.mpe_per_m_mm * np.asarray(distance_mm) / 1000.0
        return self.typical_fraction * mpe / 2.0

    def shoot(self, points_laser: np.ndarray, shots: int, rng: np.random.Generator) -> np.ndarray:
        """Noisy shots of points (N, 3) in the laser frame: (N, shots, 3), mm."""
        d = np.linalg.norm(points_laser, axis=1)
        noise = rng.normal(size=(len(points_laser), shots, 3)) * self.sigma_mm(d)[:, None, None]
        return points_laser[:, None, :] + noise


def random_placement(rng: np.random.Generator) -> LaserTracker:
    """A tracker 2-4 m from the robot, anywhere around it, at 0.5-1.5 m height difference."""
    distance = rng.uniform(2000.0, 4000.0)
    azimuth = rng.uniform(0, 2 * np.pi)
    position = np.array(
        [distance * np.cos(azimuth), distance * np.sin(azimuth), rng.uniform(-1500.0, -500.0)]
    )
    R = Rotation.random(random_state=rng).as_matrix()
    T_base_laser = make_transform(R, position)
    R_lb = T_base_laser[:3, :3].T
    return LaserTracker(T_laser_base=make_transform(R_lb, -R_lb @ position))
