"""Limits just inside and just outside each bound; the guide-tube solver."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import brentq

from common.errors import InputError
from robot.errors import UnreachableError
from robot.guide import line_frame, platform_poses_for_guide, solve_guide_pose
from robot.kinematics import home_pose
from robot.limits import check_pose, limit_state
from robot.transforms import pose_to_matrix


def boundary_names(robot, direction: np.ndarray, name_prefix: str) -> tuple[set, set]:
    """Scale a pose direction to the first violation; names just inside and just outside."""

    def worst(s: float) -> float:
        return limit_state(robot, pose_to_matrix(s * direction)[None]).min_margin[0]

    s_star = brentq(worst, 0.0, 1.0, xtol=1e-12)
    inside = {v.name for v in check_pose(robot, pose_to_matrix((s_star - 1e-6) * direction))}
    outside = {v.name for v in check_pose(robot, pose_to_matrix((s_star + 1e-6) * direction))}
    assert any(n.startswith(name_prefix) for n in outside), outside
    return inside, outside


@pytest.mark.parametrize(
    ("direction", "prefix"),
    [
        (np.array([0, 0, 0, np.deg2rad(30), 0, 0]), "alpha_deg"),  # yaw: orientation binds
        (np.array([0, 0, 0, 0, 0, -np.deg2rad(30)]), "gamma_deg"),
        (np.array([0, 0, 60.0, 0, 0, 0]), "leg"),  # pure lift: stroke binds
        (np.array([0, 0, -60.0, 0, 0, 0]), "leg"),
        # Sideways with a roll: a platform joint cone binds before stroke or orientation.
        (np.array([-17.24, 94.46, -25.97, -0.37, 0.12, 0.52]), "platform_joint6_cone_deg"),
    ],
)
def test_just_inside_and_just_outside(robot, direction, prefix):
    inside, outside = boundary_names(robot, direction, prefix)
    assert inside == set()
    assert outside


def test_stroke_violation_reports_value_and_bound(robot):
    found = check_pose(robot, pose_to_matrix(np.array([0, 0, 40.0, 0, 0, 0])))
    stroke = [v for v in found if v.name.endswith("_stroke_mm")]
    assert len(stroke) == 6
    assert all(v.bound == 30.0 and v.value > 30.0 for v in stroke)


def test_condition_number_limit(robot):
    tight = dataclasses.replace(robot, limits=dataclasses.replace(robot.limits, condition_max=4.5))
    inside, outside = boundary_names(
        tight, np.array([0, 0, 0, 0, np.deg2rad(30), 0]), "condition_number"
    )
    assert inside == set() and "condition_number" in outside


def test_base_joint_cone_limit(robot):
    tight = dataclasses.replace(
        robot, limits=dataclasses.replace(robot.limits, base_cone=np.deg2rad(15.0))
    )
    inside, outside = boundary_names(tight, np.array([80.0, 0, 0, 0, 0, 0]), "base_joint")
    assert inside == set() and all(n.startswith("base_joint") for n in outside)


def test_every_violation_is_listed(robot):
    found = check_pose(robot, pose_to_matrix(np.array([0, 0, 45.0, np.deg2rad(25), 0, 0])))
    names = {v.name for v in found}
    assert "alpha_deg" in names and any(n.endswith("_stroke_mm") for n in names)


def tip_at_home(robot) -> np.ndarray:
    return home_pose(robot.params)[:3, 3] + robot.guide.tip_platform


@pytest.mark.parametrize(
    ("offset", "direction"),
    [
        ([0.0, 0.0, 20.0], [0.0, 0.0, 1.0]),
        ([5.0, -3.0, 20.0], [0.15, 0.1, 1.0]),
        ([-8.0, 4.0, 10.0], [-0.2, 0.25, 1.0]),
    ],
)
def test_solution_is_on_the_line_and_inside_every_limit(perturbed_robot, offset, direction):
    r = perturbed_robot
    entry = tip_at_home(r) + np.array(offset)
    d = np.array(direction) / np.linalg.norm(direction)
    s = solve_guide_pose(r, entry, d, standoff_mm=15.0)
    assert check_pose(r, s.T_home_platform) == []
    assert s.min_margin >= 0.0
    # The tube frame the platform pose produces, computed independently of the solver.
    T_base_guide = home_pose(r.params) @ s.T_home_platform @ r.guide.T_platform_guide()
    tip = T_base_guide[:3, 3]
    axis = T_base_guide[:3, 2]
    off_line = np.linalg.norm(np.cross(tip - entry, d))
    assert off_line < 1e-6  # mm
    assert np.linalg.norm(tip - (entry - 15.0 * d)) < 1e-6  # mm: the standoff
    assert np.linalg.norm(np.cross(axis, d)) < 1e-9 and axis @ d > 0
    # The chosen roll is at least as good as any of a fine independent scan.
    rolls = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    T = platform_poses_for_guide(r, line_frame(entry - 15.0 * d, d, rolls))
    assert s.min_margin >= limit_state(r, T).min_margin.max() - 1e-4


def test_unreachable_trajectory_names_the_limit(robot):
    d = np.array([np.sin(np.deg2rad(35)), 0.0, np.cos(np.deg2rad(35))])
    with pytest.raises(UnreachableError) as err:
        solve_guide_pose(robot, tip_at_home(robot) + [0, 0, 20], d, standoff_mm=20.0)
    message = str(err.value)
    assert "beta_deg" in message and "beyond 20.000 by" in message
    assert any(v.name == "beta_deg" and v.value > 20.0 for v in err.value.violations)


def test_far_away_trajectory_is_unreachable_by_stroke(robot):
    with pytest.raises(UnreachableError, match="stroke_mm"):
        solve_guide_pose(robot, tip_at_home(robot) + [0, 0, 120], np.array([0, 0, 1.0]), 10.0)


def test_guide_bad_input(robot):
    entry = tip_at_home(robot)
    with pytest.raises(InputError, match="direction"):
        solve_guide_pose(robot, entry, np.zeros(3), 10.0)
    with pytest.raises(InputError, match="entry_mm"):
        solve_guide_pose(robot, np.array([np.nan, 0, 0]), np.array([0, 0, 1.0]), 10.0)
    with pytest.raises(InputError, match="standoff_mm"):
        solve_guide_pose(robot, entry, np.array([0, 0, 1.0]), -1.0)
