"""Honest uncertainty of a calibration: parameters and the tool point over the workspace.

Every measured motion shares the one home measurement (``M_k = inv(A_0) A_k``), so the
motions' errors are correlated and a covariance from the residuals alone (``s^2 (J^T J)^-1``)
is too small. Here the measurement noise is propagated instead: every averaged ball of the
session, home included, is perturbed by the session's own ball sigma, the measured motions are
rebuilt through the measurement scheme, and the gauge-fixed least-squares step is solved
linearised at the solution for each draw (``dz = -pinv(J_z) dr``, the minimum-norm gauge of
:func:`calibration.identify.identify_lm`). The spread of ``theta + B dz`` over the draws is
the parameter covariance, the correlation of ``dz`` that of the identifiable combinations;
the spread of the predicted tool tip over workspace poses is the tool-point uncertainty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.error_model import (
    analytic_jacobian,
    full_vector,
    pose_delta,
    predicted_fixture_motion,
    robot_with,
)
from calibration.identifiability import analyse, parameter_scales, row_weights
from calibration.identify import CalibrationData
from calibration.measurement import fit_fixture_pose
from robot.model import StewartRobot
from robot.transforms import invert_transform, transform_points

DRAWS = 200


@dataclass(frozen=True)
class Uncertainty:
    """Parameter and tool-point uncertainty of one calibration.

    Attributes
    ----------
    parameter_sd : (P,) ndarray
        Standard deviation of each parameter (mm, rad; the 48 or 54 of the fit).
    combination_correlation : (R, R) ndarray
        Correlation matrix of the R identifiable combinations (36, or 42 extended).
    tip_sd_mm : (W,) ndarray
        RMS (3D) standard deviation of the predicted tool tip at the workspace poses, mm.
    draws : int
    """

    parameter_sd: np.ndarray
    combination_correlation: np.ndarray
    tip_sd_mm: np.ndarray
    draws: int


def propagate(
    nominal: StewartRobot,
    fit_robot: StewartRobot,
    data: CalibrationData,
    balls_home: np.ndarray,
    balls_poses: np.ndarray,
    ball_sigma_mm: float,
    workspace_model,
    extended: bool = False,
    draws: int = DRAWS,
    seed: int = 0,
) -> Uncertainty:
    """Propagate the ball noise of a session to the parameters and the tool point.

    Parameters
    ----------
    balls_home : (B, 3) ndarray
        The averaged home balls (laser frame), mm.
    balls_poses : (K, B, 3) ndarray
        The averaged balls of the K identified poses, in ``data``'s order.
    workspace_model : MotionModel
        Workspace poses at which to predict the tool tip.
    """
    rng = np.random.default_rng(seed)
    design = nominal.fixture_balls
    N = data.model.N
    theta = full_vector(fit_robot, extended)
    J = analytic_jacobian(fit_robot, data.model, extended)
    B = (
        parameter_scales(extended)[:, None]
        * analyse(analytic_jacobian(nominal, data.model, extended)).identifiable
    )
    w = row_weights() / data.pose_sigma
    Jz = -(J * w[None, :, None]).reshape(-1, theta.size) @ B
    G = np.linalg.pinv(Jz)
    dz = np.zeros((draws, B.shape[1]))
    for k in range(draws):
        h = balls_home + rng.normal(0.0, ball_sigma_mm, balls_home.shape)
        p = balls_poses + rng.normal(0.0, ball_sigma_mm, balls_poses.shape)
        M = invert_transform(fit_fixture_pose(design, h)) @ fit_fixture_pose(design, p)
        Y = invert_transform(N) @ M @ N
        dr = (pose_delta(Y, data.Y_measured) * w).ravel()
        dz[k] = -G @ dr
    dtheta = dz @ B.T
    sd = dtheta.std(axis=0)
    corr = np.corrcoef(dz, rowvar=False)
    # The tool tip over the workspace: predicted with each draw's parameters.
    tip_fixture = transform_points(
        nominal.params.T_fixture_platform(), nominal.guide.tip_platform[None]
    )[0]
    tips = []
    for k in range(min(draws, 100)):
        M = predicted_fixture_motion(robot_with(fit_robot, theta + dtheta[k]), workspace_model)
        tips.append(np.einsum("kij,j->ki", M[:, :3, :3], tip_fixture) + M[:, :3, 3])
    tips = np.array(tips)
    tip_sd = np.sqrt(np.sum(tips.var(axis=0), axis=1))
    return Uncertainty(sd, corr, tip_sd, draws)
