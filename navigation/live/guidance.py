"""Guidance: from the plan, the registration and what the tracker sees to a robot command.

The chain of docs/design.md section 5a: the goal tube pose ``T_ct_guide`` puts the tube tip at the
standoff before the entry with z along the trajectory (roll free). The motion the robot must
make, relative to where the tracker sees the tool now::

    T_tool_now_goal = inv(T_tracker_robot_marker) @ T_tracker_ref @ T_ref_ct @ T_ct_guide
                      @ inv(T_robot_marker_guide)

expressed on the tube itself (``T_robot_marker_guide`` is the tool calibration). A round tube
is a line: its calibration measures the tip and the axis, never the roll about it, so the
tube frame guidance uses (:func:`tube_in_marker`) takes the calibration's tip and axis and the
roll from the robot's marker-array mounting (its design), and the legs do not depend on
whatever roll a tool file carries. The calibrated model turns the motion into leg
displacements: FK of the current legs gives the tube's pose
in the base frame, the goal line follows by composition, and the guide-tube solver picks the
roll with the most margin to every limit (or refuses, naming the limit). After the move the
tracker measures the achieved tube axis in ``ct``: entry and angular errors are reported
before any drilling, and one tracked correction step may follow.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navigation.interlocks import check_tube_design
from navigation.screws import Trajectory
from navigation.tolerances import TOL
from robot.fk import forward_kinematics
from robot.guide import GuideSolution, line_frame, solve_guide_pose
from robot.kinematics import home_pose
from robot.model import StewartRobot
from robot.transforms import invert_transform, make_transform

DEFAULT_STANDOFF_MM = TOL.standoff_mm


@dataclass(frozen=True)
class TrackedScene:
    """What the optical tracker reports in one frame (tracker frame, mm)."""

    T_tracker_ref: np.ndarray
    T_tracker_robot_marker: np.ndarray


def tube_in_marker(robot: StewartRobot, T_robot_marker_guide: np.ndarray) -> np.ndarray:
    """The tube frame guidance composes with the model, in the robot marker frame, (4, 4).

    Origin and z are the calibration's tube tip and axis (what sliding a pointer down the
    tube measures); x, the roll about the axis, is the robot model's guide x axis seen through
    the robot's marker-array mounting (``robot.marker``: design), made perpendicular to the
    measured axis. Without a marker array in the robot, the calibration's own frame (the
    caller has checked that its roll came from a design: :func:`navigation.interlocks.tube_roll`).
    """
    T = np.asarray(T_robot_marker_guide, float)
    if robot.marker is None:
        return T
    T_marker_guide_design = (
        invert_transform(robot.marker.T_fixture_marker())
        @ robot.params.T_fixture_platform()
        @ robot.guide.T_platform_guide()
    )
    check_tube_design(T, T_marker_guide_design)
    axis = T[:3, 2]
    x = T_marker_guide_design[:3, 0] - (T_marker_guide_design[:3, 0] @ axis) * axis
    x /= np.linalg.norm(x)  # the axis is within the design's few degrees: x is across it
    return make_transform(np.column_stack([x, np.cross(axis, x), axis]), T[:3, 3])


def goal_guide_ct(trajectory: Trajectory, standoff_mm: float) -> np.ndarray:
    """``T_ct_guide`` on the trajectory: tip at the standoff before the entry, z along it."""
    d = trajectory.direction
    return line_frame(trajectory.entry_ct - standoff_mm * d, d, np.zeros(1))[0]


@dataclass(frozen=True)
class GuidanceCommand:
    """A checked robot command.

    Attributes
    ----------
    q_mm : (6,) ndarray
        Leg displacements to command, mm.
    solution : GuideSolution
        Pose, roll and margins from the guide-tube solver.
    T_tool_now_goal : (4, 4) ndarray
        The tube's motion, in its own current frame.
    entry_base, direction_base : (3,) ndarray
        The trajectory line in the robot base frame.
    """

    q_mm: np.ndarray
    solution: GuideSolution
    T_tool_now_goal: np.ndarray
    entry_base: np.ndarray
    direction_base: np.ndarray


def command_for(
    robot: StewartRobot,
    q_now: np.ndarray,
    scene: TrackedScene,
    T_ref_ct: np.ndarray,
    T_robot_marker_guide: np.ndarray,
    trajectory: Trajectory,
    standoff_mm: float = DEFAULT_STANDOFF_MM,
) -> GuidanceCommand:
    """The command that puts the tube on the trajectory (docs/design.md section 5a).

    Raises
    ------
    ForwardKinematicsError
        The current legs have no pose on this model.
    UnreachableError
        No roll puts the tube on the trajectory within every limit.
    """
    # Seeded from home: a calibrated robot has no trained learned seed of its own, and home
    # converges in ~4 Newton steps anywhere in the workspace.
    fk = forward_kinematics(robot, np.asarray(q_now, float), seed="home")
    fk.raise_if_failed("current legs")
    T_base_guide_now = (
        home_pose(robot.params) @ fk.T_home_platform[0] @ robot.guide.T_platform_guide()
    )
    T_tracker_guide_now = scene.T_tracker_robot_marker @ tube_in_marker(robot, T_robot_marker_guide)
    T_tool_now_goal = (
        invert_transform(T_tracker_guide_now)
        @ scene.T_tracker_ref
        @ T_ref_ct
        @ goal_guide_ct(trajectory, standoff_mm)
    )
    T_base_guide_goal = T_base_guide_now @ T_tool_now_goal
    direction = T_base_guide_goal[:3, 2]
    entry = T_base_guide_goal[:3, 3] + standoff_mm * direction
    solution = solve_guide_pose(robot, entry, direction, standoff_mm)
    return GuidanceCommand(solution.q_mm, solution, T_tool_now_goal, entry, direction)


@dataclass(frozen=True)
class Alignment:
    """The achieved tube axis against the plan, in ``ct`` (before drilling)."""

    entry_error_mm: float
    angle_error_deg: float
    tip_error_mm: float
    axis_ct: np.ndarray
    tip_ct: np.ndarray

    def to_dict(self) -> dict:
        return {
            "entry_error_mm": self.entry_error_mm,
            "angle_error_deg": self.angle_error_deg,
            "tube_tip_error_mm": self.tip_error_mm,
            "axis_ct": self.axis_ct.tolist(),
            "tube_tip_ct_mm": self.tip_ct.tolist(),
        }


def measure_alignment(
    scene: TrackedScene,
    T_ref_ct: np.ndarray,
    T_robot_marker_guide: np.ndarray,
    trajectory: Trajectory,
    standoff_mm: float = DEFAULT_STANDOFF_MM,
) -> Alignment:
    """Errors of the tracked tube against the plan: the planned entry's distance from the tube
    axis (mm), the angle between tube and trajectory (deg), and the tube tip's distance from
    its planned position (mm)."""
    T_ct_guide = (
        invert_transform(scene.T_tracker_ref @ T_ref_ct)
        @ scene.T_tracker_robot_marker
        @ T_robot_marker_guide
    )
    tip, axis = T_ct_guide[:3, 3], T_ct_guide[:3, 2]
    d = trajectory.direction
    entry_error = float(np.linalg.norm(np.cross(trajectory.entry_ct - tip, axis)))
    angle = float(np.rad2deg(np.arccos(np.clip(axis @ d, -1.0, 1.0))))
    planned_tip = trajectory.entry_ct - standoff_mm * d
    return Alignment(entry_error, angle, float(np.linalg.norm(tip - planned_tip)), axis, tip)
