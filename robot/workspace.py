"""Poses sampled over the robot's reachable workspace (within every limit): what the learned FK
seed is trained on, and what the tests and the demo sweep."""

from __future__ import annotations

import numpy as np

from robot.kinematics import inverse_kinematics
from robot.limits import limit_state
from robot.model import StewartRobot
from robot.transforms import pose_to_matrix


def workspace_samples(
    robot: StewartRobot, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Poses sampled uniformly over the reachable workspace and their displacements.

    Translations are drawn in a cube of half-side the largest stroke and orientations in the
    orientation limit; only poses within every limit are kept.

    Returns
    -------
    pose : (n, 6) ndarray
        Poses relative to home, mm and rad.
    q : (n, 6) ndarray
        Displacements, mm.
    """
    reach = float(np.max(np.abs(robot.limits.stroke_mm)))
    angle = robot.limits.orientation_max
    poses, qs = [], []
    count = 0
    while count < n:
        m = 4 * (n - count) + 64
        pose = np.column_stack(
            [rng.uniform(-reach, reach, (m, 3)), rng.uniform(-angle, angle, (m, 3))]
        )
        T = pose_to_matrix(pose)
        ok = limit_state(robot, T).ok
        poses.append(pose[ok])
        qs.append(inverse_kinematics(robot, T[ok]))
        count += int(ok.sum())
    return np.concatenate(poses)[:n], np.concatenate(qs)[:n]
