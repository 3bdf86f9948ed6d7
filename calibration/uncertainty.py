"""Honest uncertainty of a calibration: parameters and the tool point over the workspace.

Every measured motion shares the one home measurement (``M_k = inv(A_0) A_k``), so the
motions' errors are correlated and a covariance from the residuals alone (``s^2 (J^T J)^-1``)
is too small. Here the measurement noise is propagated instead: every averaged ball of the
session, home included, is perturbed by the session's own ball sigma, the measured motions are
rebuilt through the measurement scheme, and the gauge-fixed least-squares step is solved
linearised at the solution for each draw (``dz = -pinv(J_z) dr``, the minimum-norm gauge of
:func:`calibration.identify.identify_lm`). The spread of ``theta + B dz`` over the draws is
the parameter covariance, the correlation of ``dz`` that of the identifiable combinations;
the spread of the predicted tool tip over workspace poses is the propagated tool-point
uncertainty.

That spread is what measurement noise leaves; it says nothing of what the 48 (or 54)
parameters cannot represent (joint play, lead error, compliance), which on a real robot is
most of the error (a Monte Carlo of the simulator with its "typical" unmodeled errors: 0.006 mm
propagated against 0.11 mm true). :func:`tool_point_uncertainty` therefore adds a
model-inadequacy term estimated from residuals on poses the fit did not see (the k-fold
held-out poses, or an independent validation session): their mean square less what noise and
parameter uncertainty alone predict there, the GUM's combination of a type-A estimate with the
propagated one (JCGM 100:2008, 5.1.2). A k-fold estimate comes from the calibration poses; where
the workspace lies beyond them (the propagated spread is larger there), the inadequacy is
scaled by the same ratio, as errors absorbed into the parameters extrapolate like them.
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
    calibration_tip_sd_mm : (K,) ndarray
        The same at the calibration poses themselves, mm.
    draws : int
    """

    parameter_sd: np.ndarray
    combination_correlation: np.ndarray
    tip_sd_mm: np.ndarray
    calibration_tip_sd_mm: np.ndarray
    draws: int


KFOLD = "k-fold held-out poses"
INDEPENDENT = "independent validation"
NOISE, INADEQUACY = "measurement noise", "model inadequacy"


@dataclass(frozen=True)
class ToolPointUncertainty:
    """The tool point's uncertainty a user sees over the workspace (mm, RMS of the 3D error).

    Attributes
    ----------
    propagated_mm : (W,) ndarray
        Measurement noise propagated to the tool tip at the workspace poses.
    inadequacy_mm : float
        What the model cannot explain, one RMS value over the workspace.
    total_mm : (W,) ndarray
        ``sqrt(propagated_mm**2 + inadequacy_mm**2)``.
    source : str
        Where the inadequacy was estimated (:data:`KFOLD` or :data:`INDEPENDENT`).
    residual_rms_mm, expected_rms_mm : float
        The residuals' RMS there, and what noise and parameter uncertainty alone predict.
    extrapolation : float
        Factor (>= 1, on variances) from the calibration poses to the workspace (k-fold only).
    dominant : str
        :data:`NOISE` or :data:`INADEQUACY`, the larger term.
    """

    propagated_mm: np.ndarray
    inadequacy_mm: float
    total_mm: np.ndarray
    source: str
    residual_rms_mm: float
    expected_rms_mm: float
    extrapolation: float
    dominant: str


def tool_point_uncertainty(
    u: Uncertainty,
    residual_mm: np.ndarray,
    floor_mm: float,
    source: str,
    folds: int | None = None,
) -> ToolPointUncertainty:
    """Combine the propagated spread with the model inadequacy the residuals show.

    Parameters
    ----------
    residual_mm : (R,) ndarray
        Tool-tip errors (3D norms, mm) of poses the model was not fitted on: the k-fold
        held-out poses (``source=KFOLD``, with ``folds``) or an independent validation session.
    floor_mm : float
        RMS tool-tip error measurement noise alone puts on one measured motion (mm).

    Notes
    -----
    ``inadequacy**2 = max(0, mean(r**2) - floor**2 - s**2) * x``: ``s`` is the fitted model's
    own propagated spread at those poses (a k-fold model is fitted on ``(k-1)/k`` of the poses,
    so its variance is ``k/(k-1)`` times the full fit's at the calibration poses; an independent
    session's poses are taken as the workspace's), ``x`` the workspace-to-calibration-poses
    ratio of mean propagated variance (k-fold only, at least 1).
    """
    r = np.asarray(residual_mm, dtype=float)
    ws2 = float(np.mean(u.tip_sd_mm**2))
    if source == KFOLD:
        if folds is None or folds < 2:
            raise ValueError("a k-fold inadequacy estimate needs the number of folds (>= 2)")
        cal2 = float(np.mean(u.calibration_tip_sd_mm**2))
        model2 = cal2 * folds / (folds - 1)
        extrapolation = max(1.0, ws2 / cal2) if cal2 > 0 else 1.0
    elif source == INDEPENDENT:
        model2, extrapolation = ws2, 1.0
    else:
        raise ValueError(
            f"inadequacy source: expected {KFOLD!r} or {INDEPENDENT!r}, got {source!r}"
        )
    expected2 = floor_mm**2 + model2
    residual2 = float(np.mean(r**2))
    inadequacy = float(np.sqrt(max(0.0, residual2 - expected2) * extrapolation))
    total = np.sqrt(u.tip_sd_mm**2 + inadequacy**2)
    return ToolPointUncertainty(
        propagated_mm=u.tip_sd_mm,
        inadequacy_mm=inadequacy,
        total_mm=total,
        source=source,
        residual_rms_mm=float(np.sqrt(residual2)),
        expected_rms_mm=float(np.sqrt(expected2)),
        extrapolation=float(extrapolation),
        dominant=INADEQUACY if inadequacy**2 > ws2 else NOISE,
    )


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
    tips, tips_cal = [], []
    for k in range(min(draws, 100)):
        drawn = robot_with(fit_robot, theta + dtheta[k])
        for out, model in ((tips, workspace_model), (tips_cal, data.model)):
            M = predicted_fixture_motion(drawn, model)
            out.append(np.einsum("kij,j->ki", M[:, :3, :3], tip_fixture) + M[:, :3, 3])
    tip_sd, tip_sd_cal = (np.sqrt(np.sum(np.var(t, axis=0), axis=1)) for t in (tips, tips_cal))
    return Uncertainty(sd, corr, tip_sd, tip_sd_cal, draws)
