"""The planner's compiled trilinear lookup (navigation.planning.trilinear) returns what scipy's
``map_coordinates(order=1)`` returns, bit for bit: inside the grid, exactly on voxel centres
and faces, beyond the faces (``nearest``: the face's value; ``constant``: 0), on grids one or
two voxels thick, and through the planner's own signed-distance grid of a real vertebra; the
fused line and ring lookups (``along_lines``, ``ring_max``) what numpy's points and ``max`` give
through it. The plans stay the same only if every lookup does (benchmarks/plan_identity.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from anatomy_helpers import human
from navigation.planning.corridor import SdfGrid
from navigation.planning.raycast import raycasting_scene
from navigation.planning.trilinear import along_lines, ring_max, trilinear


def _scipy(values: np.ndarray, points: np.ndarray, lo: np.ndarray, step: float, mode: str):
    idx = ((points.reshape(-1, 3) - lo) / step).T
    out = ndimage.map_coordinates(values, idx, order=1, mode=mode, cval=0.0)
    return out.reshape(points.shape[:-1])


def _points(rng: np.random.Generator, shape: tuple, lo: np.ndarray, step: float) -> np.ndarray:
    """Points (M, 3), mm: uniform over the box and 3 voxels beyond it, exactly on voxel
    centres (some one voxel outside), on the first and last faces, and on half voxels."""
    hi = lo + step * (np.array(shape) - 1)
    p = rng.uniform(lo - 3 * step, hi + 3 * step, size=(40_000, 3))
    k = len(p) // 5
    p[:k] = lo + step * rng.integers(-1, np.array(shape) + 1, size=(k, 3))
    p[k : 2 * k, 0] = hi[0]
    p[2 * k : 3 * k, 1] = lo[1]
    half = 0.5 * step  # on half and quarter voxels, beyond the faces too
    p[3 * k : 4 * k] = lo + np.round((p[3 * k : 4 * k] - lo) / half) * half
    p[4 * k :: 2] = lo + np.round((p[4 * k :: 2] - lo) / (0.5 * half)) * (0.5 * half)
    return p


@pytest.mark.parametrize("shape", [(23, 31, 17), (1, 6, 5), (2, 2, 2), (4, 1, 9)])
@pytest.mark.parametrize("mode", ["nearest", "constant"])
def test_equals_scipy_bit_for_bit(shape, mode):
    rng = np.random.default_rng(sum(shape))
    values = (rng.normal(size=shape) * 7.0).astype(np.float32)
    lo, step = rng.normal(size=3) * 40.0, 1.0
    points = _points(rng, shape, lo, step)
    ours, theirs = trilinear(values, points, lo, step, mode), _scipy(values, points, lo, step, mode)
    assert ours.dtype == theirs.dtype == np.float32
    assert np.array_equal(ours.view(np.int32), theirs.view(np.int32))  # every bit, signs of 0


def test_other_step_and_shape_of_points():
    rng = np.random.default_rng(5)
    values = rng.normal(size=(12, 9, 14)).astype(np.float32)
    lo, step = np.array([-3.0, 2.5, 7.0]), 0.8
    points = _points(rng, values.shape, lo, step).reshape(100, 400, 3)  # (..., 3) kept
    ours = trilinear(values, points, lo, step, "nearest")
    assert ours.shape == (100, 400)
    assert np.array_equal(ours, _scipy(values, points, lo, step, "nearest"))


def test_non_finite_points_are_left_to_scipy():
    values = np.arange(27, dtype=np.float32).reshape(3, 3, 3)
    points = np.array([[0.5, 0.5, 0.5], [np.nan, 1.0, 1.0], [1.0, np.inf, 1.0]])
    ours = trilinear(values, points, np.zeros(3), 1.0, "nearest")
    theirs = _scipy(values, points, np.zeros(3), 1.0, "nearest")
    assert np.array_equal(ours, theirs, equal_nan=True)


def test_the_planner_grid_reads_as_scipy_on_a_real_vertebra():
    """The signed-distance grid of the real L3 (open3d, 1 mm) read along lines through the
    bone and the box's edges, and its error bound's exact-voxel flags: as scipy reads them."""
    mesh = human("L3")
    grid = SdfGrid(raycasting_scene(mesh), mesh.bounds[0] - 4.0, mesh.bounds[1] + 4.0)
    rng = np.random.default_rng(3)
    start = rng.uniform(mesh.bounds[0] - 6.0, mesh.bounds[1] + 6.0, size=(300, 3))
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = start[:, None] + np.arange(-40.0, 40.0, 0.5)[None, :, None] * d[:, None]
    assert np.array_equal(grid(points), _scipy(grid.values, points, grid.lo, 1.0, "nearest"))
    flags = trilinear(grid._exact, points, grid.lo, 1.0, "constant")
    assert np.array_equal(flags, _scipy(grid._exact, points, grid.lo, 1.0, "constant"))
    assert 0.0 < float((flags >= 1.0 - 1e-6).mean()) < 1.0  # the band and beyond both seen


def _lines(rng: np.random.Generator, shape: tuple, lo: np.ndarray, n: int):
    """Pivots (n, 3) over and beyond the box (a quarter exactly on voxel centres), unit
    directions (n, 3) (a quarter along the grid's axes), mm."""
    hi = lo + np.array(shape) - 1.0
    p = rng.uniform(lo - 3.0, hi + 3.0, size=(n, 3))
    p[: n // 4] = lo + rng.integers(-1, np.array(shape) + 1, size=(n // 4, 3))
    d = rng.normal(size=(n, 3))
    d[: n // 4] = np.eye(3)[rng.integers(0, 3, n // 4)]
    return p, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("shape", [(23, 31, 17), (1, 6, 5), (2, 2, 2)])
def test_line_and_ring_lookups_equal_numpy_bit_for_bit(shape):
    rng = np.random.default_rng(len(shape) + shape[0])
    values = (rng.normal(size=shape) * 7.0).astype(np.float32)
    lo = rng.normal(size=3) * 40.0
    p, d = _lines(rng, shape, lo, 400)
    s = np.arange(-6.0, 30.0, 0.5)
    pts = p[:, None, :] + s[None, :, None] * d[:, None, :]
    ours = along_lines(values, p, s, d, lo, 1.0)
    assert ours.dtype == np.float32 and ours.shape == (400, len(s))
    assert np.array_equal(
        ours.view(np.int32), trilinear(values, pts, lo, 1.0, "nearest").view(np.int32)
    )
    ring = rng.normal(size=(400, 12, 3)) * 3.0
    pts = p[:, None, None, :] + s[None, :, None, None] * d[:, None, None, :] + ring[:, None, :, :]
    theirs = trilinear(values, pts, lo, 1.0, "nearest").max(axis=2)
    ours = ring_max(values, p, s, d, ring, lo, 1.0)
    assert ours.dtype == np.float32 and np.array_equal(ours.view(np.int32), theirs.view(np.int32))


def test_line_and_ring_lookups_of_non_finite_points_as_numpy():
    values = np.arange(27, dtype=np.float32).reshape(3, 3, 3)
    p = np.array([[0.5, 0.5, 0.5], [np.nan, 1.0, 1.0]])
    d, s, ring = np.ones((2, 3)), np.arange(3.0), np.zeros((2, 4, 3))
    pts = p[:, None, :] + s[None, :, None] * d[:, None, :]
    theirs = trilinear(values, pts, np.zeros(3), 1.0, "nearest")
    assert np.array_equal(along_lines(values, p, s, d, np.zeros(3), 1.0), theirs, equal_nan=True)
    ours = ring_max(values, p, s, d, ring, np.zeros(3), 1.0)
    assert np.array_equal(ours, theirs, equal_nan=True)  # a ring of one point, four times
