"""Every limit a commanded pose must respect, evaluated in one vectorised call.

Limits (docs/design.md section 4):

- orientation: each ZYX angle of ``T_home_platform`` within +/- ``orientation_max`` (paper
  sec. II: 20 deg, the anatomical constraint that also makes the Euler angles unique);
- stroke: each displacement ``q_i`` within ``stroke_mm``;
- joint cones: the angle between each leg and its joint's neutral axis (the leg direction at
  home, fixed in the base for base joints and in the platform for platform joints) within the
  joint's cone;
- singularity: the condition number of the IK Jacobian, its rotational columns scaled by the
  platform radius so that it is dimensionless, below ``condition_max``.

Margins are normalised so that they can be compared: 1 at the centre of a limit's range,
0 on the bound, negative beyond it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.errors import Violation
from robot.kinematics import as_transforms, home_pose, ik_jacobian, leg_vectors
from robot.model import StewartRobot
from robot.transforms import matrix_to_euler


@dataclass(frozen=True)
class LimitState:
    """Limit quantities of N poses (internal units: mm, rad).

    Attributes
    ----------
    euler_zyx : (N, 3) ndarray
        Orientation relative to home, rad.
    q_mm : (N, 6) ndarray
        Actuator displacements, mm.
    base_cone : (N, 6) ndarray
        Leg angle from each base joint's neutral axis, rad.
    platform_cone : (N, 6) ndarray
        Leg angle from each platform joint's neutral axis, rad.
    condition : (N,) ndarray
        Condition number of the scaled IK Jacobian.
    margins : (N, K) ndarray
        Normalised margins, see :func:`margin_names`.
    """

    euler_zyx: np.ndarray
    q_mm: np.ndarray
    base_cone: np.ndarray
    platform_cone: np.ndarray
    condition: np.ndarray
    margins: np.ndarray

    @property
    def min_margin(self) -> np.ndarray:
        """Smallest normalised margin of each pose, (N,)."""
        return self.margins.min(axis=1)

    @property
    def ok(self) -> np.ndarray:
        """True where every limit holds, (N,)."""
        return self.min_margin >= 0.0


def margin_names() -> list[str]:
    """Names of the margin columns of :class:`LimitState`, in order (K = 22)."""
    names = ["alpha_deg", "beta_deg", "gamma_deg"]
    names += [f"leg{i}_stroke_mm" for i in range(1, 7)]
    names += [f"base_joint{i}_cone_deg" for i in range(1, 7)]
    names += [f"platform_joint{i}_cone_deg" for i in range(1, 7)]
    names.append("condition_number")
    return names


def _neutral_axes(robot: StewartRobot) -> tuple[np.ndarray, np.ndarray]:
    """Joint neutral axes: home leg directions in the base and in the platform frame, (6, 3)."""
    T_base_home = home_pose(robot.params)
    legs = leg_vectors(robot.params, T_base_home[None])[0]
    u = legs / np.linalg.norm(legs, axis=1, keepdims=True)
    return u, u @ T_base_home[:3, :3]


def limit_state(robot: StewartRobot, T_home_platform: np.ndarray) -> LimitState:
    """Evaluate every limit for a batch of poses relative to home.

    Parameters
    ----------
    robot : StewartRobot
    T_home_platform : (N, 4, 4) ndarray

    Returns
    -------
    LimitState
    """
    T, _ = as_transforms(T_home_platform)
    lim = robot.limits
    T_base_platform = home_pose(robot.params) @ T
    legs = leg_vectors(robot.params, T_base_platform)
    length = np.linalg.norm(legs, axis=2)
    u = legs / length[:, :, None]
    q = robot.displacements_for(length)
    euler = matrix_to_euler(T[:, :3, :3])
    base_axes, platform_axes = _neutral_axes(robot)
    base_cone = np.arccos(np.clip(np.einsum("nki,ki->nk", u, base_axes), -1.0, 1.0))
    platform_axes_base = np.einsum("nij,kj->nki", T_base_platform[:, :3, :3], platform_axes)
    platform_cone = np.arccos(np.clip(np.einsum("nki,nki->nk", u, platform_axes_base), -1.0, 1.0))
    J = ik_jacobian(robot.params, T_base_platform)
    J[:, :, 3:] /= robot.platform_radius()
    singular_values = np.linalg.svd(J, compute_uv=False)
    with np.errstate(divide="ignore"):
        condition = singular_values[:, 0] / singular_values[:, -1]
    lo, hi = lim.stroke_mm
    half_stroke = (hi - lo) / 2.0
    margins = np.concatenate(
        [
            (lim.orientation_max - np.abs(euler)) / lim.orientation_max,
            np.minimum(q - lo, hi - q) / half_stroke,
            (lim.base_cone - base_cone) / lim.base_cone,
            (lim.platform_cone - platform_cone) / lim.platform_cone,
            ((lim.condition_max - condition) / lim.condition_max)[:, None],
        ],
        axis=1,
    )
    margins[~np.isfinite(margins)] = -np.inf
    return LimitState(euler, q, base_cone, platform_cone, condition, margins)


def violations(robot: StewartRobot, state: LimitState, k: int = 0) -> list[Violation]:
    """Every violated limit of pose k of ``state``, in report units (mm, deg).

    Returns
    -------
    list of Violation
        Empty when pose k is inside every limit.
    """
    lim = robot.limits
    out: list[Violation] = []
    for axis, name in enumerate(("alpha_deg", "beta_deg", "gamma_deg")):
        value = np.rad2deg(state.euler_zyx[k, axis])
        bound = np.rad2deg(lim.orientation_max)
        if abs(value) > bound:
            out.append(Violation(name, value, float(np.copysign(bound, value))))
    lo, hi = lim.stroke_mm
    for i, value in enumerate(state.q_mm[k], start=1):
        if value < lo or value > hi:
            out.append(Violation(f"leg{i}_stroke_mm", value, lo if value < lo else hi))
    for prefix, values, bound in (
        ("base", state.base_cone[k], lim.base_cone),
        ("platform", state.platform_cone[k], lim.platform_cone),
    ):
        for i, value in enumerate(values, start=1):
            if value > bound:
                name = f"{prefix}_joint{i}_cone_deg"
                out.append(Violation(name, np.rad2deg(value), np.rad2deg(bound)))
    if not state.condition[k] <= lim.condition_max:
        out.append(Violation("condition_number", state.condition[k], lim.condition_max))
    return out


def check_pose(robot: StewartRobot, T_home_platform: np.ndarray) -> list[Violation]:
    """Every violated limit of one pose relative to home, (4, 4); empty when it is allowed."""
    state = limit_state(robot, np.asarray(T_home_platform, dtype=float)[None])
    return violations(robot, state, 0)
