"""The simulated calibration bench: commanded poses -> as-built robot -> laser-tracker shots."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from phantoms.as_built import AsBuiltRobot
from phantoms.laser_tracker import LaserTracker
from robot.kinematics import inverse_kinematics
from robot.model import StewartRobot
from robot.transforms import invert_transform, pose_to_matrix, transform_points


@dataclass(frozen=True)
class BenchData:
    """What a calibration run produces: the two CSVs' contents.

    Attributes
    ----------
    pose_id : (K,) ndarray of int
        0 = home.
    pose : (K, 6) ndarray
        Commanded poses relative to home, mm and rad.
    rows : (R, 5) ndarray
        Measurement rows ``pose_id, ball, x_mm, y_mm, z_mm`` (laser frame).
    """

    pose_id: np.ndarray
    pose: np.ndarray
    rows: np.ndarray


def run_bench(
    nominal: StewartRobot,
    as_built: AsBuiltRobot,
    tracker: LaserTracker,
    pose: np.ndarray,
    rng: np.random.Generator,
    shots: int = 3,
) -> BenchData:
    """Command every pose (the controller uses the nominal IK) and measure the balls.

    Parameters
    ----------
    pose : (K, 6) ndarray
        Commanded poses relative to home, mm and rad; home (zeros) is prepended if absent.
    """
    pose = np.asarray(pose, dtype=float)
    if not np.allclose(pose[0], 0.0):
        pose = np.vstack([np.zeros(6), pose])
    q = inverse_kinematics(nominal, pose_to_matrix(pose))
    q[0] = 0.0
    T_base_platform = as_built.achieved(q, rng)
    F_true = as_built.truth.params.T_fixture_platform()
    T_laser_fixture = tracker.T_laser_base @ T_base_platform @ invert_transform(F_true)
    rows = []
    for k in range(len(pose)):
        balls = transform_points(T_laser_fixture[k], as_built.truth.fixture_balls)
        shot = tracker.shoot(balls, shots, rng)
        for b in range(len(balls)):
            for s in range(shots):
                rows.append([k, b + 1, *shot[b, s]])
    return BenchData(np.arange(len(pose)), pose, np.array(rows))
