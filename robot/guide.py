"""Guide-tube pose solver: put the tube on a trajectory line, choosing the free roll.

The tube tip (the ``guide`` frame origin) goes to ``entry - standoff * direction`` with the
tube axis (guide z) along ``direction``; the roll about the axis is free. For each roll the
platform pose follows as ``T_base_platform = T_base_guide(roll) @ inv(T_platform_guide)``; the
roll chosen maximises the smallest normalised margin to every limit (:mod:`robot.limits`):
a dense vectorised scan over a full turn, then a bounded scalar refinement (scipy) around the
best sample. If no roll is inside every limit, :class:`UnreachableError` names the limits that
stay violated at the best roll and by how much.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from common.errors import InputError
from common.geometry import perpendicular_basis
from robot.errors import UnreachableError
from robot.kinematics import home_pose, inverse_kinematics
from robot.limits import limit_state, margin_names, violations
from robot.model import StewartRobot
from robot.transforms import invert_transform, make_transform, matrix_to_pose

ROLL_SAMPLES = 72


@dataclass(frozen=True)
class GuideSolution:
    """The pose that puts the guide tube on a trajectory.

    Attributes
    ----------
    T_home_platform : (4, 4) ndarray
        Platform pose relative to home.
    T_base_guide : (4, 4) ndarray
        Guide-tube pose in the base frame (origin at the tube tip).
    pose : (6,) ndarray
        ``T_home_platform`` as a pose vector, mm and rad (ZYX).
    q_mm : (6,) ndarray
        Actuator displacements, mm.
    roll : float
        Chosen roll about the tube axis, rad (0 = the reference roll of :func:`line_frame`).
    margins : dict of str to float
        Normalised margin of every limit (1 centre, 0 on the bound).
    """

    T_home_platform: np.ndarray
    T_base_guide: np.ndarray
    pose: np.ndarray
    q_mm: np.ndarray
    roll: float
    margins: dict[str, float]

    @property
    def min_margin(self) -> float:
        """Smallest normalised margin."""
        return min(self.margins.values())

    @property
    def limiting(self) -> str:
        """Name of the limit with the smallest margin."""
        return min(self.margins, key=self.margins.__getitem__)


def _unit(vector: np.ndarray, name: str) -> np.ndarray:
    vector = np.asarray(vector, dtype=float)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)):
        raise InputError("trajectory", name, "3 finite numbers", str(vector.tolist()))
    norm = np.linalg.norm(vector)
    if norm < 1e-9:
        raise InputError("trajectory", name, "a non-zero direction", str(vector.tolist()))
    return vector / norm


def line_frame(tip_base: np.ndarray, direction_base: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Guide frames on a line: origin ``tip_base``, z along ``direction_base``, rolled.

    Parameters
    ----------
    tip_base : (3,) ndarray
        Tube tip position, base frame, mm.
    direction_base : (3,) ndarray
        Unit insertion direction, base frame.
    roll : (M,) ndarray
        Roll angles about z, rad; roll 0 has x along base x made perpendicular to z.

    Returns
    -------
    (M, 4, 4) ndarray
        ``T_base_guide`` for each roll.
    """
    z = direction_base
    u, v = perpendicular_basis(z)
    x0, y0 = v, -u  # x0: the first coordinate axis made perpendicular to z
    roll = np.atleast_1d(np.asarray(roll, dtype=float))
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = c * x0 + s * y0
    y = -s * x0 + c * y0
    R = np.stack([x, y, np.broadcast_to(z, x.shape)], axis=2)
    return make_transform(R, np.broadcast_to(tip_base, x.shape))


def platform_poses_for_guide(robot: StewartRobot, T_base_guide: np.ndarray) -> np.ndarray:
    """``T_home_platform`` that puts the guide frame at ``T_base_guide``, (M, 4, 4)."""
    T_guide_platform = invert_transform(robot.guide.T_platform_guide())
    T_home_base = invert_transform(home_pose(robot.params))
    return T_home_base @ T_base_guide @ T_guide_platform


def solve_guide_pose(
    robot: StewartRobot,
    entry_base: np.ndarray,
    direction_base: np.ndarray,
    standoff_mm: float,
) -> GuideSolution:
    """Platform pose that puts the guide tube on a trajectory line, within every limit.

    Parameters
    ----------
    robot : StewartRobot
        The (calibrated) robot model.
    entry_base : (3,) ndarray
        Trajectory entry point, base frame, mm.
    direction_base : (3,) ndarray
        Insertion direction (toward the target), base frame; normalised here.
    standoff_mm : float
        Distance of the tube tip before the entry point along the line, mm (>= 0).

    Returns
    -------
    GuideSolution
        The pose with the roll that maximises the smallest limit margin.

    Raises
    ------
    InputError
        Non-finite entry, zero direction, or a negative standoff.
    UnreachableError
        No roll satisfies every limit; the message names what is violated and by how much.
    """
    entry = np.asarray(entry_base, dtype=float)
    if entry.shape != (3,) or not np.all(np.isfinite(entry)):
        raise InputError("trajectory", "entry_mm", "3 finite numbers", str(entry.tolist()))
    direction = _unit(direction_base, "direction")
    if not (np.isfinite(standoff_mm) and standoff_mm >= 0.0):
        raise InputError("trajectory", "standoff_mm", "a finite distance >= 0", str(standoff_mm))
    tip = entry - standoff_mm * direction

    def min_margins(roll: np.ndarray) -> np.ndarray:
        T = platform_poses_for_guide(robot, line_frame(tip, direction, roll))
        return limit_state(robot, T).min_margin

    rolls = np.linspace(-np.pi, np.pi, ROLL_SAMPLES, endpoint=False)
    scan = min_margins(rolls)
    best = int(np.argmax(scan))
    step = 2.0 * np.pi / ROLL_SAMPLES
    if np.isfinite(scan[best]):
        refined = minimize_scalar(
            lambda r: -min_margins(np.array([r]))[0],
            bounds=(rolls[best] - step, rolls[best] + step),
            method="bounded",
            options={"xatol": 1e-6},
        )
        roll = float(refined.x) if -refined.fun >= scan[best] else float(rolls[best])
    else:
        roll = float(rolls[best])
    roll = float(np.arctan2(np.sin(roll), np.cos(roll)))
    T_base_guide = line_frame(tip, direction, np.array([roll]))
    T_home_platform = platform_poses_for_guide(robot, T_base_guide)
    state = limit_state(robot, T_home_platform)
    if not state.ok[0]:
        found = violations(robot, state, 0)
        detail = "; ".join(v.describe() for v in found) or "no finite pose"
        raise UnreachableError(
            f"trajectory unreachable within the robot's limits: at the best roll "
            f"({np.rad2deg(roll):.1f} deg) {detail}",
            found,
        )
    return GuideSolution(
        T_home_platform=T_home_platform[0],
        T_base_guide=T_base_guide[0],
        pose=matrix_to_pose(T_home_platform[0]),
        q_mm=inverse_kinematics(robot, T_home_platform[0]),
        roll=roll,
        margins=dict(zip(margin_names(), state.margins[0].tolist(), strict=True)),
    )
