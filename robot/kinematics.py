"""Stewart kinematics: closed-form IK, the leg geometry and its analytic Jacobian.

Leg i joins base joint ``b_i`` to platform joint ``p_i``; for ``T_base_platform = (R, t)`` its
length is ``l_i = |R p_i + t - b_i|`` and the actuator displacement ``q_i = l_i - l0_i``
(docs/design.md section 4). Poses the user sees are relative to home, ``T_home_platform``,
where home is the platform pose at ``q = 0``; ``T_base_platform = T_base_home @ T_home_platform``.

Forward kinematics (and the home pose it defines) is :mod:`robot.fk`, the one FK module.
"""

from __future__ import annotations

import numpy as np

from robot.home import home_pose
from robot.model import KinematicParameters, StewartRobot
from robot.transforms import as_transforms

__all__ = [
    "as_transforms",
    "home_pose",
    "ik_jacobian",
    "inverse_kinematics",
    "leg_lengths",
    "leg_units",
    "leg_vectors",
]


def leg_vectors(params: KinematicParameters, T_base_platform: np.ndarray) -> np.ndarray:
    """Leg vectors ``R p_i + t - b_i`` from base to platform joint, base frame, mm.

    Parameters
    ----------
    params : KinematicParameters
    T_base_platform : (N, 4, 4) ndarray

    Returns
    -------
    (N, 6, 3) ndarray
    """
    R = T_base_platform[:, :3, :3]
    t = T_base_platform[:, :3, 3]
    return np.einsum("nij,kj->nki", R, params.platform_joints) + t[:, None, :] - params.base_joints


def leg_lengths(params: KinematicParameters, T_base_platform: np.ndarray) -> np.ndarray:
    """Leg lengths ``l_i``, mm, (N, 6), for platform poses in the base frame (N, 4, 4)."""
    return np.linalg.norm(leg_vectors(params, T_base_platform), axis=2)


def leg_units(
    params: KinematicParameters, T_base_platform: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Unit leg vectors ``u_i`` (N, 6, 3) and the leg-length Jacobian (N, 6, 6) of
    :func:`ik_jacobian` (the calibration's error model needs both)."""
    R = T_base_platform[:, :3, :3]
    Rp = np.einsum("nij,kj->nki", R, params.platform_joints)
    legs = Rp + T_base_platform[:, None, :3, 3] - params.base_joints
    u = legs / np.linalg.norm(legs, axis=2, keepdims=True)
    return u, np.concatenate([u, np.cross(Rp, u)], axis=2)


def ik_jacobian(params: KinematicParameters, T_base_platform: np.ndarray) -> np.ndarray:
    """Analytic Jacobian of the leg lengths against the platform twist, (N, 6, 6).

    ``dl = J @ [v; omega]`` with ``v`` the velocity of the platform origin (mm) and ``omega``
    the angular velocity (rad), both in the base frame: row i is ``[u_i, (R p_i) x u_i]``,
    ``u_i`` the unit leg vector.
    """
    return leg_units(params, T_base_platform)[1]


def inverse_kinematics(robot: StewartRobot, T_home_platform: np.ndarray) -> np.ndarray:
    """Closed-form IK: actuator displacements for poses relative to home.

    Parameters
    ----------
    robot : StewartRobot
    T_home_platform : (4, 4) or (N, 4, 4) ndarray
        Platform poses relative to home (translation mm).

    Returns
    -------
    (6,) or (N, 6) ndarray
        Displacements ``q_i = l_i - l0_i``, mm.
    """
    T, single = as_transforms(T_home_platform)
    T_base_platform = home_pose(robot.params) @ T
    q = robot.displacements_for(leg_lengths(robot.params, T_base_platform))
    return q[0] if single else q
