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


def test_closest_pair_and_line_likeness_against_scipy_and_by_invariance():
    from scipy.spatial.distance import pdist, squareform

    from common.geometry import closest_pair, line_likeness

    rng = np.random.default_rng(4)
    for _ in range(50):
        p = rng.normal(0.0, 50.0, (int(rng.integers(2, 12)), 3))
        d = squareform(pdist(p)) + np.diag(np.full(len(p), np.inf))
        i, j, dist = closest_pair(p)
        assert i < j and dist == d.min() and d[i, j] == d.min()
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    assert line_likeness(line) < 1e-12
    assert abs(line_likeness(np.eye(3)) - 1.0) < 1e-12  # an equilateral triangle
    p = rng.normal(0.0, 10.0, (6, 3)) * [5.0, 1.0, 0.2]
    R = Rotation.random(random_state=5).as_matrix()
    moved = 2.5 * p @ R.T + [100.0, -3.0, 40.0]  # turned, scaled, moved: the same shape
    assert abs(line_likeness(moved) - line_likeness(p)) < 1e-12
