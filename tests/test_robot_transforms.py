"""Transforms and ZYX Euler angles against scipy and against direct composition."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from robot.transforms import (
    euler_to_matrix,
    invert_transform,
    matrix_to_pose,
    pose_error,
    pose_to_matrix,
    transform_points,
)


def test_euler_matches_scipy_and_paper_order():
    rng = np.random.default_rng(1)
    euler = rng.uniform(-1.2, 1.2, (500, 3))
    np.testing.assert_allclose(
        euler_to_matrix(euler), Rotation.from_euler("ZYX", euler).as_matrix(), atol=1e-14
    )
    a, b, g = 0.3, -0.2, 0.1
    Rz = Rotation.from_euler("z", a).as_matrix()
    Ry = Rotation.from_euler("y", b).as_matrix()
    Rx = Rotation.from_euler("x", g).as_matrix()
    np.testing.assert_allclose(euler_to_matrix(np.array([a, b, g])), Rz @ Ry @ Rx, atol=1e-15)


def test_pose_round_trip_and_inverse():
    rng = np.random.default_rng(2)
    pose = np.column_stack([rng.uniform(-50, 50, (200, 3)), rng.uniform(-1.0, 1.0, (200, 3))])
    T = pose_to_matrix(pose)
    np.testing.assert_allclose(matrix_to_pose(T), pose, atol=1e-12)
    np.testing.assert_allclose(
        T @ invert_transform(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12
    )
    pts = rng.normal(size=(10, 3))
    back = transform_points(invert_transform(T[0]), transform_points(T[0], pts))
    np.testing.assert_allclose(back, pts, atol=1e-12)
    dt, dr = pose_error(T, T)
    assert dt.max() == 0.0 and dr.max() < 1e-7
