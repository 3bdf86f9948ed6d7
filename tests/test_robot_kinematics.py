"""IK, FK and the analytic Jacobian: round trips, derivatives, seeds, non-convergence."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import InputError
from robot.errors import ForwardKinematicsError
from robot.fk import forward_kinematics
from robot.kinematics import (
    home_pose,
    ik_jacobian,
    inverse_kinematics,
    leg_lengths,
)
from robot.learned_seed import seed_network
from robot.transforms import make_transform, pose_error, pose_to_matrix, rotvec_to_matrix
from robot.workspace import workspace_samples


def test_home_is_zero_displacement(robot, perturbed_robot):
    for r in (robot, perturbed_robot):
        np.testing.assert_allclose(inverse_kinematics(r, np.eye(4)), 0.0, atol=1e-10)
    # The default design puts home 170 mm below the base, unrotated.
    np.testing.assert_allclose(
        home_pose(robot.params), make_transform(np.eye(3), [0, 0, 170]), atol=1e-9
    )


@pytest.mark.parametrize("which", ["robot", "perturbed_robot"])
def test_fk_of_ik_is_identity_over_thousands_of_poses(request, which):
    r = request.getfixturevalue(which)
    pose, _ = workspace_samples(r, 3000, np.random.default_rng(11))
    T = pose_to_matrix(pose)
    q = inverse_kinematics(r, T)
    for seed in ("learned", "home"):
        result = forward_kinematics(r, q, seed=seed)
        assert result.converged.all()
        dt, dr = pose_error(result.T_home_platform, T)
        assert dt.max() < 1e-9  # mm
        assert dr.max() < 1e-9  # rad
        assert result.residual_mm.max() < 1e-10


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-25.0, 25.0), min_size=3, max_size=3),
    st.lists(st.floats(-np.deg2rad(18), np.deg2rad(18)), min_size=3, max_size=3),
)
def test_round_trip_property(translation, euler):
    from robot.default import default_robot

    r = default_robot()
    T = pose_to_matrix(np.array(translation + euler))
    q = inverse_kinematics(r, T)
    if np.any(q < r.limits.stroke_mm[0]) or np.any(q > r.limits.stroke_mm[1]):
        return
    result = forward_kinematics(r, q, seed="home")
    assert result.converged[0]
    dt, dr = pose_error(result.T_home_platform[0], T)
    assert dt < 1e-9 and dr < 1e-9


def test_analytic_jacobian_matches_central_differences(perturbed_robot):
    rng = np.random.default_rng(3)
    pose, _ = workspace_samples(perturbed_robot, 20, rng)
    T = home_pose(perturbed_robot.params) @ pose_to_matrix(pose)
    J = ik_jacobian(perturbed_robot.params, T)
    h = 1e-6
    for k in range(6):
        twist = np.zeros(6)
        twist[k] = h
        plus, minus = T.copy(), T.copy()
        plus[:, :3, 3] += twist[:3]
        minus[:, :3, 3] -= twist[:3]
        # Rotations are applied in the base frame about the platform origin.
        plus[:, :3, :3] = rotvec_to_matrix(twist[3:]) @ T[:, :3, :3]
        minus[:, :3, :3] = rotvec_to_matrix(-twist[3:]) @ T[:, :3, :3]
        numeric = (
            leg_lengths(perturbed_robot.params, plus) - leg_lengths(perturbed_robot.params, minus)
        ) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], numeric, rtol=0, atol=1e-6)


def test_learned_seed_beats_home_on_iterations(robot):
    pose, q = workspace_samples(robot, 2000, np.random.default_rng(5))
    learned = forward_kinematics(robot, q, seed="learned", fallback=False)
    home = forward_kinematics(robot, q, seed="home", fallback=False)
    assert learned.converged.all() and home.converged.all()
    assert np.median(learned.iterations) <= 4
    assert learned.iterations.mean() < home.iterations.mean()
    # The network's guess is close: well under a millimetre at the median.
    guess = seed_network(robot).predict_pose(q)
    assert np.median(np.linalg.norm(guess[:, :3] - pose[:, :3], axis=1)) < 1.0


def test_previous_pose_seed_converges_in_few_iterations(robot):
    pose, _ = workspace_samples(robot, 500, np.random.default_rng(9))
    T = pose_to_matrix(pose)
    nearby = pose + np.array([0.2, -0.2, 0.1, 1e-3, -1e-3, 1e-3])
    q = inverse_kinematics(robot, pose_to_matrix(nearby))
    result = forward_kinematics(robot, q, seed=T)
    assert result.converged.all()
    assert result.iterations.max() <= 3


def test_a_solve_reported_converged_has_solved_the_leg_equations(robot):
    """FK never calls an unfinished solve converged: after one or two Newton steps from home,
    every pose it reports converged reproduces its legs within the tolerance, and the poses far
    from home are reported not converged (the full solve converges them all)."""
    from robot.fk import FK_TOLERANCE_MM

    pose, _ = workspace_samples(robot, 300, np.random.default_rng(21))
    q = inverse_kinematics(robot, pose_to_matrix(pose))
    for max_iter in (1, 2):
        r = forward_kinematics(robot, q, seed="home", fallback=False, max_iter=max_iter)
        assert 0 < r.converged.sum() < len(q) or not r.converged.any()
        assert not r.converged.all()
        k = r.converged
        if k.any():
            q_back = inverse_kinematics(robot, r.T_home_platform[k])
            assert np.abs(q_back - q[k]).max() <= FK_TOLERANCE_MM + 1e-9  # mm
        assert (r.residual_mm[k] <= FK_TOLERANCE_MM + 1e-12).all()
        assert (r.residual_mm[~k] > FK_TOLERANCE_MM).all() or not (~k).any()
    assert forward_kinematics(robot, q, seed="home", fallback=False).converged.all()


def test_unreachable_lengths_are_reported_not_returned(robot):
    q = np.array([[100.0, 100.0, 100.0, 100.0, 100.0, -100.0], [0, 0, 0, 0, 0, 0]])
    result = forward_kinematics(robot, q)
    assert not result.converged[0] and result.converged[1]
    assert result.residual_mm[0] > 1e-3
    with pytest.raises(ForwardKinematicsError, match="1 of 2"):
        result.raise_if_failed()


def test_other_assembly_mode_is_not_accepted(robot):
    # Seed Newton with the platform mirrored through the base plane: the leg equations have a
    # solution there too, but it is not the robot's pose.
    q = np.zeros((1, 6))
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    T_seed = np.linalg.inv(home_pose(robot.params)) @ mirror @ home_pose(robot.params)
    T_seed[:3, :3] = np.eye(3)  # keep it a rotation
    result = forward_kinematics(robot, q, T_seed[None], fallback=False)
    assert result.residual_mm[0] < 1e-9  # Newton solved the leg equations...
    assert result.T_home_platform[0, 2, 3] == pytest.approx(-340.0)  # ...through the base
    assert not result.converged[0]  # and the result is refused


def test_fk_bad_input(robot):
    with pytest.raises(InputError, match="finite"):
        forward_kinematics(robot, np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(InputError, match="6 displacements"):
        forward_kinematics(robot, np.zeros(5))
    with pytest.raises(InputError, match="seed"):
        forward_kinematics(robot, np.zeros(6), seed="magic")


def test_actuator_scale_round_trip_and_file(tmp_path, robot):
    import dataclasses

    from robot.formats import load_robot, save_robot

    scaled = dataclasses.replace(robot, actuator_scale=np.array([2e-3, -1e-3, 0, 5e-3, 0, -4e-3]))
    pose, _ = workspace_samples(robot, 200, np.random.default_rng(2))
    T = pose_to_matrix(pose)
    q = inverse_kinematics(scaled, T)
    q_plain = inverse_kinematics(robot, T)
    # The same leg length needs a smaller displacement on a leg that overshoots.
    np.testing.assert_allclose(q * (1 + scaled.actuator_scale), q_plain, atol=1e-9)
    result = forward_kinematics(scaled, q, seed="home")
    assert pose_error(result.T_home_platform, T)[0].max() < 1e-9
    back = load_robot(save_robot(scaled, tmp_path / "s.json"))
    np.testing.assert_array_equal(back.actuator_scale, scaled.actuator_scale)


def test_the_learned_seed_is_cached_by_content_and_keeps_no_robot_alive(robot):
    """Issue 24: two equal robots (distinct objects) share one trained network, and the
    cache holds no reference to a robot."""
    import gc
    import weakref

    from robot.formats import robot_from_dict, robot_to_dict

    twin = robot_from_dict(robot_to_dict(robot))
    assert twin is not robot
    assert seed_network(twin) is seed_network(robot)
    alive = weakref.ref(twin)
    del twin
    gc.collect()
    assert alive() is None
