"""Validation on poses not used for identification (paper Fig. 10-11), and the noise floor.

Errors are gauge invariant: the motion of the guide-tube tip, a point fixed to the tool
interface (the fixture frame), predicted by a model versus measured; and the rotation angle
between predicted and measured motions. The noise floor is what the laser-tracker noise alone
puts on these errors (Monte Carlo on the fixture's balls with the noise estimated from the
data), the level a perfect model would show.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.error_model import pose_delta, predicted_motion
from calibration.identifiability import row_weights
from calibration.measurement import fit_fixture_pose
from robot.model import StewartRobot
from robot.transforms import invert_transform, transform_points


def tool_tip_fixture(nominal: StewartRobot) -> np.ndarray:
    """The guide-tube tip in the fixture frame A (design), (3,) mm."""
    return transform_points(nominal.params.T_fixture_platform(), nominal.guide.tip_platform[None])[
        0
    ]


def motion_errors(
    Y_measured: np.ndarray, Y_predicted: np.ndarray, N: np.ndarray, tip_fixture: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Tool-tip translation error (mm) and orientation error (deg) per pose, (K,) each."""
    N_inv = invert_transform(N)
    M_meas = N @ Y_measured @ N_inv
    M_pred = N @ Y_predicted @ N_inv
    tip_meas = np.einsum("kij,j->ki", M_meas[:, :3, :3], tip_fixture) + M_meas[:, :3, 3]
    tip_pred = np.einsum("kij,j->ki", M_pred[:, :3, :3], tip_fixture) + M_pred[:, :3, 3]
    rot = np.linalg.norm(pose_delta(M_meas, M_pred)[:, 3:], axis=1)
    return np.linalg.norm(tip_meas - tip_pred, axis=1), np.rad2deg(rot)


def model_errors(
    robot: StewartRobot, data, tip_fixture: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Held-out style errors of a robot model on calibration data (mm, deg per pose)."""
    Y_pred = predicted_motion(robot, data.model)
    return motion_errors(data.Y_measured, Y_pred, data.model.N, tip_fixture)


@dataclass(frozen=True)
class NoiseFloor:
    """What measurement noise alone gives: RMS tool-tip error (mm), RMS rotation (deg), and the
    per-component standard deviation of one pose's weighted error (for the residual weights)."""

    tip_mm: float
    rotation_deg: float
    pose_sigma: np.ndarray


def noise_floor(
    nominal: StewartRobot, ball_sigma_mm: float, samples: int = 4000, seed: int = 0
) -> NoiseFloor:
    """Monte Carlo of the measurement scheme with noisy balls at home and at a pose."""
    rng = np.random.default_rng(seed)
    balls = nominal.fixture_balls
    noisy0 = balls + rng.normal(0.0, ball_sigma_mm, (samples, *balls.shape))
    noisy1 = balls + rng.normal(0.0, ball_sigma_mm, (samples, *balls.shape))
    M = invert_transform(fit_fixture_pose(balls, noisy0)) @ fit_fixture_pose(balls, noisy1)
    N = nominal.params.T_fixture_platform()
    Y = invert_transform(N) @ M @ N
    e = pose_delta(Y, np.broadcast_to(np.eye(4), Y.shape)) * row_weights()
    sigma = np.maximum(e.std(axis=0), 1e-9)
    tip, rot = motion_errors(Y, np.broadcast_to(np.eye(4), Y.shape), N, tool_tip_fixture(nominal))
    return NoiseFloor(float(np.sqrt(np.mean(tip**2))), float(np.sqrt(np.mean(rot**2))), sigma)


def kfold_indices(n: int, folds: int, seed: int) -> list[np.ndarray]:
    """Held-out index sets of a seeded k-fold split of n poses."""
    order = np.random.default_rng(seed).permutation(n)
    return [np.sort(part) for part in np.array_split(order, folds)]
