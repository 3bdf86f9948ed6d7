"""Trilinear lookups on a voxel grid, compiled (numba), equal bit for bit to scipy's.

The planner's searches read its signed-distance grid
(:class:`navigation.planning.corridor.SdfGrid`) at several million points a vertebra, in
batches of a few thousand to a few hundred thousand. ``scipy.ndimage.map_coordinates(order=1)``
runs its generic spline code there (a table of the filter's offsets, a switch on the data type
and the boundary mode per corner: ~85 ns a point on points along lines), a fifth to a quarter
of the planner's time. Here one loop compiled with numba (~18 ns a point) does the same
arithmetic in the same order as scipy's ``NI_GeometricTransform`` with order 1: the index
``(p - lo) / step``; beyond a face, for ``nearest``, the corners the face's voxels, for
``constant`` no value; the weights ``w0 = 1 - f``, ``w1 = 1 - w0`` of the fraction ``f``; the
eight corners summed in C order from 0.0, each the corner's value times the x, y, z weights in
turn, in double precision; the sum rounded to the grid's float32. So the planner's choices and
plans do not change by a bit (tests/test_trilinear.py compares the two on points inside, on
and beyond the grid's faces and exactly on voxel centres). No IEEE shortcut is allowed
(numba's default: no fastmath, no fused multiply-add). A point with a non-finite coordinate
is left to scipy.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import ndimage


@numba.njit(cache=True, inline="always")
def _axis(
    c: float, size: int, nearest: bool
) -> tuple[bool, int, int, float, float]:  # pragma: no cover - compiled
    """One axis of a lookup at index ``c`` on ``size`` voxels, as scipy takes it: inside,
    the lower and upper voxels and their weights. Beyond the grid (``nearest``) the weights
    stay those of ``c``'s own fraction and both voxels are the face's, as scipy does it (a
    clamped index would round differently)."""
    if not nearest and (c < 0.0 or c > size - 1.0):
        return False, 0, 0, 0.0, 0.0
    floor = np.floor(c)
    start = int(floor)
    w0 = 1.0 - (c - floor)
    # Corners past a face are the face's voxel (at c == size - 1 the upper one weighs 0).
    lower = min(max(start, 0), size - 1)
    upper = min(max(start + 1, 0), size - 1)
    return True, lower, upper, w0, 1.0 - w0


@numba.njit(cache=True)
def _lookup(
    values: np.ndarray, points: np.ndarray, lo: np.ndarray, step: float, nearest: bool
) -> tuple[np.ndarray, bool]:  # pragma: no cover - compiled
    """Trilinear values (M,) of ``values`` (I, J, K) float32 at points (M, 3) (float64, the
    grid's frame, mm); the grid's voxel (0, 0, 0) at ``lo``, voxels ``step`` apart. False
    when a coordinate is not finite (the caller asks scipy)."""
    n = points.shape[0]
    out = np.empty(n, np.float32)
    ni, nj, nk = values.shape
    for m in range(n):
        ci = (points[m, 0] - lo[0]) / step
        cj = (points[m, 1] - lo[1]) / step
        ck = (points[m, 2] - lo[2]) / step
        if not (np.isfinite(ci) and np.isfinite(cj) and np.isfinite(ck)):
            return out, False
        in_i, i0, i1, wi0, wi1 = _axis(ci, ni, nearest)
        in_j, j0, j1, wj0, wj1 = _axis(cj, nj, nearest)
        in_k, k0, k1, wk0, wk1 = _axis(ck, nk, nearest)
        if not (in_i and in_j and in_k):
            out[m] = 0.0
            continue
        # The eight corners in C order, each value * wx * wy * wz, summed from 0.0.
        t = 0.0
        t += np.float64(values[i0, j0, k0]) * wi0 * wj0 * wk0
        t += np.float64(values[i0, j0, k1]) * wi0 * wj0 * wk1
        t += np.float64(values[i0, j1, k0]) * wi0 * wj1 * wk0
        t += np.float64(values[i0, j1, k1]) * wi0 * wj1 * wk1
        t += np.float64(values[i1, j0, k0]) * wi1 * wj0 * wk0
        t += np.float64(values[i1, j0, k1]) * wi1 * wj0 * wk1
        t += np.float64(values[i1, j1, k0]) * wi1 * wj1 * wk0
        t += np.float64(values[i1, j1, k1]) * wi1 * wj1 * wk1
        out[m] = np.float32(t)
    return out, True


def trilinear(
    values: np.ndarray, points: np.ndarray, lo: np.ndarray, step: float, mode: str
) -> np.ndarray:
    """Values of the grid ``values`` (I, J, K) float32, voxel (i, j, k) at
    ``lo + step * (i, j, k)`` (mm), interpolated trilinearly at ``points`` (..., 3) (mm, the
    grid's frame): what ``scipy.ndimage.map_coordinates(values, ((points - lo) / step).T,
    order=1, mode=mode)`` returns (``mode``: ``"nearest"``, or ``"constant"`` with 0 outside
    the grid), bit for bit, shape ``points.shape[:-1]``, float32."""
    flat = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
    lo = np.asarray(lo, float)
    out, finite = _lookup(values, flat, lo, float(step), mode == "nearest")
    if not finite:
        idx = ((flat - lo) / step).T
        out = ndimage.map_coordinates(values, idx, order=1, mode=mode, cval=0.0)
    return out.reshape(points.shape[:-1])


def load_kernel() -> None:
    """Load the compiled lookup now (numba's on-disk cache, and numba's own start on its first
    dispatch in a process: ~0.25-0.35 s of CPU) with the one signature the planner calls it
    with (float32 grid, float64 points, C order), so that a process forked after this has it
    loaded too (:func:`workflow.plan_spine.plan_spine`). It starts no thread."""
    trilinear(np.zeros((2, 2, 2), np.float32), np.zeros((1, 3)), np.zeros(3), 1.0, "nearest")
