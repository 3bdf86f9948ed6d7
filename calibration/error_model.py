"""The error model: predicted relative motions and their Jacobian (paper eq. 1, section III).

What the laser tracker measures is the motion of the fixture frame A from home (docs/design.md
section 5). For parameters ``theta`` and commanded displacements ``q_k`` the model predicts it
as::

    M_k = F @ inv(T_0) @ T_k @ inv(F)        T_k = FK(theta, q_k), T_0 = FK(theta, q_home)

with ``F = T_fixture_platform(theta)``. The paper expresses it in the platform frame with the
*design* fixture transform ``N`` (eqs. 5, 10): ``Y_k = inv(N) @ M_k @ N``. A pose error is the
6-vector ``[t_a - t_b, rotvec(R_a @ R_b.T)]`` (mm, rad).

Two Jacobians ``J = dY/dtheta`` (K, 6, P), P = 48 (or 54 with per-leg actuator scales):

- :func:`numerical_jacobian`, the paper's procedure (section III-A/B): nominal IK gives ``q``;
  perturb parameter j; FK with the perturbed parameters at the same ``q``, for every pose and for
  home; the change of the relative motion is column j (central differences). The fixture
  columns follow eqs. 13-18: the perturbed fixture conjugates the motion.
- :func:`analytic_jacobian`, the independent check and what Levenberg-Marquardt uses: the
  implicit-function theorem on the leg equations gives the platform twist per parameter
  (``xi = -J_x^-1 df/dtheta``), and the fixture enters as ``dM = Phi M - M Phi``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from robot.errors import ForwardKinematicsError
from robot.fk import forward_kinematics
from robot.kinematics import home_pose, inverse_kinematics, leg_units
from robot.model import (
    N_ACTUATOR_SCALES,
    N_LEG_PARAMETERS,
    N_LEGS,
    N_PARAMETERS,
    StewartRobot,
    actuator_scale,
    leg_base,
    leg_length,
    leg_platform,
)
from robot.transforms import invert_transform, pose_to_matrix

N_SCALE = N_ACTUATOR_SCALES
FD_STEP = 1e-6  # mm or rad: central differences, error ~ h^2, roundoff ~ eps / h


def pose_delta(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Pose errors ``[t_a - t_b, rotvec(R_a R_b^T)]`` (mm, rad): (..., 4, 4) -> (..., 6)."""
    dR = T_a[..., :3, :3] @ np.swapaxes(T_b[..., :3, :3], -1, -2)
    shape = dR.shape[:-2]
    rotvec = Rotation.from_matrix(dR.reshape(-1, 3, 3)).as_rotvec().reshape(*shape, 3)
    return np.concatenate([T_a[..., :3, 3] - T_b[..., :3, 3], rotvec], axis=-1)


def robot_with(robot: StewartRobot, theta: np.ndarray) -> StewartRobot:
    """The robot with a parameter vector of 48 (kinematic + fixture) or 54 (+ actuator scales)."""
    import dataclasses

    theta = np.asarray(theta, dtype=float)
    out = robot.with_vector(theta[:N_PARAMETERS])
    if theta.size == N_PARAMETERS + N_SCALE:
        out = dataclasses.replace(out, actuator_scale=theta[N_PARAMETERS:])
    return out


def full_vector(robot: StewartRobot, extended: bool) -> np.ndarray:
    """The robot's parameter vector: 48, or 54 with the actuator scales appended."""
    v = robot.params.to_vector()
    return np.concatenate([v, robot.actuator_scale]) if extended else v


@dataclass(frozen=True)
class MotionModel:
    """Commanded data the model needs: displacements of every pose and of home.

    Attributes
    ----------
    q_mm : (K, 6) ndarray
        Displacements the controller applied at each measured pose, mm.
    q_home_mm : (6,) ndarray
        Displacements at the home measurement (zero for a true home).
    seed_home_platform : (K, 4, 4) ndarray
        FK seeds: the commanded poses relative to home.
    N : (4, 4) ndarray
        The design fixture transform ``T_fixture_platform`` used by the measurement scheme.
    """

    q_mm: np.ndarray
    q_home_mm: np.ndarray
    seed_home_platform: np.ndarray
    N: np.ndarray


def motion_model(
    nominal: StewartRobot,
    pose: np.ndarray,
    q_mm: np.ndarray | None = None,
    q_home_mm: np.ndarray | None = None,
) -> MotionModel:
    """Build the model inputs from commanded poses (K, 6) relative to home (mm, rad).

    Without ``q_mm`` the controller used the nominal IK (docs/design.md section 6).
    """
    T_cmd = pose_to_matrix(np.asarray(pose, dtype=float))
    q = inverse_kinematics(nominal, T_cmd) if q_mm is None else np.asarray(q_mm, dtype=float)
    q_home = np.zeros(6) if q_home_mm is None else np.asarray(q_home_mm, dtype=float)
    return MotionModel(q, q_home, T_cmd, nominal.params.T_fixture_platform())


def _fk_base(robot: StewartRobot, q: np.ndarray, seed_home: np.ndarray) -> np.ndarray:
    result = forward_kinematics(robot, q, seed_home, fallback=False)
    if not result.converged.all():
        raise ForwardKinematicsError(
            f"error model: FK failed for {np.sum(~result.converged)} poses with these parameters"
        )
    return home_pose(robot.params) @ result.T_home_platform


def predicted_fixture_motion(robot: StewartRobot, model: MotionModel) -> np.ndarray:
    """``M_k``: fixture-frame motions from home predicted by a robot, (K, 4, 4)."""
    T_k = _fk_base(robot, model.q_mm, model.seed_home_platform)
    T_0 = _fk_base(robot, model.q_home_mm[None], np.eye(4)[None])[0]
    F = robot.params.T_fixture_platform()
    return F @ invert_transform(T_0) @ T_k @ invert_transform(F)


def predicted_motion(robot: StewartRobot, model: MotionModel) -> np.ndarray:
    """``Y_k = inv(N) M_k N``: platform motions as the measurement scheme reports them."""
    M = predicted_fixture_motion(robot, model)
    return invert_transform(model.N) @ M @ model.N


def numerical_jacobian(
    robot: StewartRobot, model: MotionModel, extended: bool = False, step: float = FD_STEP
) -> np.ndarray:
    """The paper's numerical Jacobian ``dY/dtheta``, (K, 6, P), by central differences.

    Column j: perturb parameter j by +/- step, FK at the same commanded displacements for every
    pose and for home, and take the change of the predicted relative motion ``Y``.
    """
    theta = full_vector(robot, extended)
    Y = predicted_motion(robot, model)
    J = np.empty((len(Y), 6, theta.size))
    for j in range(theta.size):
        plus, minus = theta.copy(), theta.copy()
        plus[j] += step
        minus[j] -= step
        Y_plus = predicted_motion(robot_with(robot, plus), model)
        Y_minus = predicted_motion(robot_with(robot, minus), model)
        J[:, :, j] = pose_delta(Y_plus, Y_minus) / (2.0 * step)
    return J


def _skew(w: np.ndarray) -> np.ndarray:
    """Skew matrices of (..., 3) vectors, (..., 3, 3)."""
    S = np.zeros((*w.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def _adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoints of transforms (..., 4, 4) acting on spatial twists ``(v, omega)``, (..., 6, 6).

    ``T Xi inv(T)`` has ``omega' = R omega`` and ``v' = R v + p x (R omega)``.
    """
    R, p = T[..., :3, :3], T[..., :3, 3]
    Ad = np.zeros((*T.shape[:-2], 6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., :3, 3:] = _skew(p) @ R
    return Ad


def _twists(robot: StewartRobot, T_base: np.ndarray, q: np.ndarray, extended: bool) -> np.ndarray:
    """Spatial twists ``(v, omega)`` (dT = Xi T) of FK poses per kinematic parameter.

    Implicit function theorem on the leg equations ``f_i = |R p_i + t - b_i| - l_i = 0``:
    the platform moves by ``[dt; omega] = -J_x^-1 df/dtheta`` (``t += dt``, ``R <- exp(omega) R``),
    whose spatial twist is ``(dt - omega x t, omega)``.

    Returns
    -------
    (K, 6, P_kin) ndarray
        P_kin = N_LEG_PARAMETERS (42), or 48 with the actuator scales.
    """
    R, t = T_base[:, :3, :3], T_base[:, :3, 3]
    u, Jx = leg_units(robot.params, T_base)  # (K, 6, 3), (K, 6, 6)
    n_kin = N_LEG_PARAMETERS + (N_SCALE if extended else 0)
    dfdtheta = np.zeros((len(T_base), 6, n_kin))
    for i in range(N_LEGS):
        dfdtheta[:, i, leg_base(i)] = -u[:, i, :]
        dfdtheta[:, i, leg_platform(i)] = np.einsum("nji,nj->ni", R, u[:, i, :])
        dfdtheta[:, i, leg_length(i)] = -1.0
        if extended:
            dfdtheta[:, i, actuator_scale(i, N_LEG_PARAMETERS)] = -q[:, i]
    xi = -np.linalg.solve(Jx, dfdtheta)  # (K, 6, n_kin): [dt; omega] per parameter
    omega = xi[:, 3:, :]
    xi[:, :3, :] -= np.cross(omega, t[:, :, None], axis=1)
    return xi


def _fixture_twists(F: np.ndarray, euler_zyx: np.ndarray) -> np.ndarray:
    """Spatial twists ``phi_j`` (dF = Phi_j F) of the 6 fixture parameters, (6, 6) columns.

    Angles rotate about the ZYX axes as they stand in frame A (``dR/dalpha = [z] R``,
    ``dR/dbeta = [Rz y] R``, ``dR/dgamma = [Rz Ry x] R``) with the origin held: twist
    ``(-w x n, w)``; offsets translate: ``(e_j, 0)``.
    """
    a, b, _ = euler_zyx
    Rz = Rotation.from_euler("z", a).as_matrix()
    Ry = Rotation.from_euler("y", b).as_matrix()
    axes = np.array([[0.0, 0.0, 1.0], Rz @ [0.0, 1.0, 0.0], Rz @ Ry @ [1.0, 0.0, 0.0]])
    phi = np.zeros((6, 6))
    phi[:3, :3] = -np.cross(axes, F[:3, 3]).T
    phi[3:, :3] = axes.T
    phi[:3, 3:] = np.eye(3)
    return phi


def analytic_jacobian(
    robot: StewartRobot, model: MotionModel, extended: bool = False
) -> np.ndarray:
    """Analytic ``dY/dtheta``, (K, 6, P): implicit function theorem + fixture conjugation.

    With spatial twists: kinematic columns move ``Y`` by ``Ad(inv(N) F inv(T_0)) (xi_k - xi_0)``;
    fixture columns by ``Ad(inv(N)) (phi - Ad(M) phi)`` (from ``dM = Phi M - M Phi``). A twist
    ``(v, omega)`` of ``Y`` changes its translation by ``v + omega x t_Y`` and its rotation by
    ``omega``.
    """
    T_k = _fk_base(robot, model.q_mm, model.seed_home_platform)
    T_0 = _fk_base(robot, model.q_home_mm[None], np.eye(4)[None])
    xi_k = _twists(robot, T_k, model.q_mm, extended)
    xi_0 = _twists(robot, T_0, model.q_home_mm[None], extended)
    F = robot.params.T_fixture_platform()
    N_inv = invert_transform(model.N)
    T0_inv = invert_transform(T_0[0])
    M = F @ T0_inv @ T_k @ invert_transform(F)  # (K, 4, 4)
    Y = N_inv @ M @ model.N
    kin = _adjoint(N_inv @ F @ T0_inv) @ (xi_k - xi_0)  # (K, 6, n_kin)
    phi = _fixture_twists(F, robot.params.fixture_euler_zyx)
    fix = _adjoint(N_inv) @ (phi[None] - _adjoint(M) @ phi[None])  # (K, 6, 6)
    # The fixture's six columns sit between the leg blocks and the actuator scales.
    L = N_LEG_PARAMETERS
    twist = np.concatenate([kin[:, :, :L], fix, kin[:, :, L:]], axis=2)
    v, omega = twist[:, :3, :], twist[:, 3:, :]
    dt = v + np.cross(omega, Y[:, :3, 3][:, :, None], axis=1)
    return np.concatenate([dt, omega], axis=1)
