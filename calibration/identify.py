"""Parameter identification: Levenberg-Marquardt (gauge fixed, robust) and the paper's PSO.

Both minimise the weighted pose errors between measured and predicted platform motions
(paper eq. 22 for the PSO's linearised form). Weights: translation in mm, rotation in rad x
50 mm, both divided by the noise the ball measurements put on a pose (estimated from the data),
so a residual of 1 is one standard deviation of measurement noise.

- :func:`identify_lm`: scipy's trust-region least squares on the full nonlinear model with the
  analytic Jacobian; the gauge is fixed by solving only in the 36-dimensional identifiable
  subspace at nominal (minimum-norm: no change along the 12 gauge directions); the soft-L1 loss
  keeps outlier poses from dragging the fit. Parameter uncertainty from the Gauss-Newton
  covariance.
- :func:`identify_pso`: the paper's loop (Fig. 8): build the numerical Jacobian at the current
  parameters, measure ``dY``, find ``dX`` with the particle swarm on ``||dY - J dX||``, update,
  repeat until the error stops falling. No gauge fixing: the PSO's bounds are its regulariser,
  as in the paper.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from calibration.error_model import (
    MotionModel,
    analytic_jacobian,
    full_vector,
    numerical_jacobian,
    pose_delta,
    predicted_motion,
    robot_with,
)
from calibration.identifiability import analyse, expected_rank, parameter_scales, row_weights
from calibration.pso import particle_swarm
from calibration.tolerances import TOL
from common.errors import InputError
from common.threads import single_threaded_blas
from robot.model import StewartRobot

LM_TOLERANCE = TOL.lm  # relative step and cost change: far below the noise
PSO_BOUND_SCALED = 3.0  # +/- 3 mm, +/- 0.03 rad, +/- 0.3 % per parameter


@dataclass(frozen=True)
class CalibrationData:
    """Measured motions paired with what was commanded.

    Attributes
    ----------
    pose_id : (K,) ndarray of int
    model : MotionModel
        Commanded displacements and seeds of the K poses.
    Y_measured : (K, 4, 4) ndarray
        Measured platform motions (paper eq. 5, 10).
    pose_sigma : (6,) ndarray
        Measurement-noise standard deviation of one pose's weighted error (translation mm,
        rotation rad x 50 mm).
    """

    pose_id: np.ndarray
    model: MotionModel
    Y_measured: np.ndarray
    pose_sigma: np.ndarray

    def subset(self, rows: np.ndarray) -> CalibrationData:
        """The data of some poses only."""
        m = self.model
        sub = MotionModel(m.q_mm[rows], m.q_home_mm, m.seed_home_platform[rows], m.N)
        return CalibrationData(self.pose_id[rows], sub, self.Y_measured[rows], self.pose_sigma)


@dataclass(frozen=True)
class Identification:
    """Result of one identification."""

    robot: StewartRobot
    method: str
    extended: bool
    rank: int
    residual_rms: float
    cost_history: list[float]
    seconds: float
    parameter_sd: np.ndarray | None
    iterations: int
    converged: bool = True
    termination: str = ""


def weighted_residuals(robot: StewartRobot, data: CalibrationData) -> np.ndarray:
    """Weighted pose errors (K, 6): measured minus predicted, in noise standard deviations."""
    e = pose_delta(data.Y_measured, predicted_motion(robot, data.model))
    return e * row_weights() / data.pose_sigma


def _require_rank(rank: int, expected: int, k: int) -> None:
    if rank < expected:
        needed = int(np.ceil(expected / 6)) + 1
        raise InputError(
            "calibration data",
            "poses",
            f"enough independent poses for the identifiable rank {expected} "
            f"(at least {needed}, recommended >= {3 * needed})",
            f"{k} poses giving rank {rank}",
        )


@single_threaded_blas
def identify_lm(
    nominal: StewartRobot,
    data: CalibrationData,
    extended: bool = False,
    robust: bool = True,
    max_nfev: int = 60,
) -> Identification:
    """Levenberg-Marquardt identification with the gauge fixed (minimum-norm) and a robust loss.

    Raises
    ------
    InputError
        Too few poses for the identifiable rank (36, or 42 with actuator scales).
    """
    t0 = time.perf_counter()
    theta0 = full_vector(nominal, extended)
    J0 = analytic_jacobian(nominal, data.model, extended)
    ident = analyse(J0)
    _require_rank(ident.rank, expected_rank(extended), len(data.pose_id))
    B = parameter_scales(extended)[:, None] * ident.identifiable  # theta = theta0 + B z
    w = row_weights() / data.pose_sigma
    costs: list[float] = []

    def fun(z: np.ndarray) -> np.ndarray:
        r = weighted_residuals(robot_with(nominal, theta0 + B @ z), data).ravel()
        costs.append(float(np.sqrt(np.mean(r**2))))
        return r

    def jac(z: np.ndarray) -> np.ndarray:
        J = analytic_jacobian(robot_with(nominal, theta0 + B @ z), data.model, extended)
        return -(J * w[None, :, None]).reshape(-1, theta0.size) @ B

    sol = least_squares(
        fun,
        np.zeros(B.shape[1]),
        jac=jac,
        method="trf",
        loss="soft_l1" if robust else "linear",
        f_scale=3.0,
        xtol=LM_TOLERANCE,
        ftol=LM_TOLERANCE,
        gtol=LM_TOLERANCE,
        max_nfev=max_nfev,
    )
    theta = theta0 + B @ sol.x
    robot = robot_with(nominal, theta)
    r = weighted_residuals(robot, data).ravel()
    dof = max(r.size - B.shape[1], 1)
    s2 = float(np.sum(r**2) / dof)
    Jz = sol.jac
    cov_z = s2 * np.linalg.pinv(Jz.T @ Jz)
    sd = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", B, cov_z, B), 0.0))
    return Identification(
        robot,
        "lm",
        extended,
        ident.rank,
        float(np.sqrt(np.mean(r**2))),
        costs,
        time.perf_counter() - t0,
        sd,
        int(sol.nfev),
        bool(sol.status > 0),
        str(sol.message),
    )


@single_threaded_blas
def identify_pso(
    nominal: StewartRobot,
    data: CalibrationData,
    rng: np.random.Generator,
    extended: bool = False,
    max_loops: int = 8,
    particles: int = 80,
    iterations: int = 1500,
    progress: Callable[[int, float], None] | None = None,
) -> Identification:
    """The paper's identification loop with the particle swarm (Fig. 8, eqs. 21-22)."""
    t0 = time.perf_counter()
    theta = full_vector(nominal, extended)
    scales = parameter_scales(extended)
    w = row_weights() / data.pose_sigma
    P = theta.size
    rank = analyse(analytic_jacobian(nominal, data.model, extended)).rank
    _require_rank(rank, expected_rank(extended), len(data.pose_id))
    cost = float(np.sqrt(np.mean(weighted_residuals(robot_with(nominal, theta), data) ** 2)))
    history = [cost]
    evaluations = 0
    for loop in range(max_loops):
        robot = robot_with(nominal, theta)
        J = numerical_jacobian(robot, data.model, extended)
        A = (J * w[None, :, None]).reshape(-1, P) * scales
        dY = weighted_residuals(robot, data).ravel()

        def objective(X: np.ndarray, A=A, dY=dY) -> np.ndarray:
            return np.linalg.norm(dY[None, :] - X @ A.T, axis=1)  # paper eq. 22

        bound = np.full(P, PSO_BOUND_SCALED)
        swarm = particle_swarm(
            objective,
            -bound,
            bound,
            rng,
            particles=particles,
            iterations=iterations,
            initial=np.zeros(P),
        )
        evaluations += swarm.evaluations
        candidate = theta + scales * swarm.x
        new_cost = float(
            np.sqrt(np.mean(weighted_residuals(robot_with(nominal, candidate), data) ** 2))
        )
        if progress is not None:
            progress(loop + 1, new_cost)
        if new_cost >= cost * (1.0 - 1e-3):
            break
        theta, cost = candidate, new_cost
        history.append(cost)
    return Identification(
        robot_with(nominal, theta),
        "pso",
        extended,
        rank,
        cost,
        history,
        time.perf_counter() - t0,
        None,
        evaluations,
        len(history) > 1,  # a loop that improved on the start, then one that did not
        (
            f"the error stopped falling after {len(history)} loops"
            if len(history) > 1
            else "no loop improved on the starting (nominal) model"
        ),
    )
