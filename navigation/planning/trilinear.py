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


@numba.njit(cache=True, inline="always")
def _at(
    values: np.ndarray, x: float, y: float, z: float, lo: np.ndarray, step: float, nearest: bool
) -> tuple[bool, float]:  # pragma: no cover - compiled
    """One trilinear value of ``values`` at the point (x, y, z) (:func:`_lookup`'s arithmetic);
    False when a coordinate is not finite."""
    ci = (x - lo[0]) / step
    cj = (y - lo[1]) / step
    ck = (z - lo[2]) / step
    if not (np.isfinite(ci) and np.isfinite(cj) and np.isfinite(ck)):
        return False, 0.0
    ni, nj, nk = values.shape
    in_i, i0, i1, wi0, wi1 = _axis(ci, ni, nearest)
    in_j, j0, j1, wj0, wj1 = _axis(cj, nj, nearest)
    in_k, k0, k1, wk0, wk1 = _axis(ck, nk, nearest)
    if not (in_i and in_j and in_k):
        return True, 0.0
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
    return True, t


@numba.njit(cache=True)
def _lookup(
    values: np.ndarray, points: np.ndarray, lo: np.ndarray, step: float, nearest: bool
) -> tuple[np.ndarray, bool]:  # pragma: no cover - compiled
    """Trilinear values (M,) of ``values`` (I, J, K) float32 at points (M, 3) (float64, the
    grid's frame, mm); the grid's voxel (0, 0, 0) at ``lo``, voxels ``step`` apart. False
    when a coordinate is not finite (the caller asks scipy)."""
    n = points.shape[0]
    out = np.empty(n, np.float32)
    for m in range(n):
        ok, t = _at(values, points[m, 0], points[m, 1], points[m, 2], lo, step, nearest)
        if not ok:
            return out, False
        out[m] = np.float32(t)
    return out, True


@numba.njit(cache=True)
def _ring_max(
    values: np.ndarray,
    entry: np.ndarray,
    t: np.ndarray,
    d: np.ndarray,
    ring: np.ndarray,
    lo: np.ndarray,
    step: float,
) -> tuple[np.ndarray, bool]:  # pragma: no cover - compiled
    """The largest value (N, S) over the ring points ``entry[n] + t[s] * d[n] + ring[n, r]``
    (``nearest``), each coordinate computed as numpy computes ``entry[:, None, None, :] +
    t[None, :, None, None] * d[:, None, None, :] + ring[:, None, :, :]``, the largest as
    numpy's ``max`` takes it (a NaN wins)."""
    out = np.empty((entry.shape[0], t.shape[0]), np.float32)
    for n in range(entry.shape[0]):
        for k in range(t.shape[0]):
            ax = entry[n, 0] + t[k] * d[n, 0]
            ay = entry[n, 1] + t[k] * d[n, 1]
            az = entry[n, 2] + t[k] * d[n, 2]
            best = np.float32(0.0)
            for r in range(ring.shape[1]):
                x, y, z = ax + ring[n, r, 0], ay + ring[n, r, 1], az + ring[n, r, 2]
                ok, v = _at(values, x, y, z, lo, step, True)
                if not ok:
                    return out, False
                value = np.float32(v)
                if r == 0 or value > best or value != value:  # once NaN, it stays
                    best = value
            out[n, k] = best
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


def along_lines(
    values: np.ndarray, p: np.ndarray, s: np.ndarray, d: np.ndarray, lo: np.ndarray, step: float
) -> np.ndarray:
    """``trilinear(values, p[:, None, :] + s[None, :, None] * d[:, None, :], lo, step,
    "nearest")`` (N, K), bit for bit, without the points' array: lines through ``p`` (N, 3)
    along ``d`` (N, 3) at the stations ``s`` (K,), mm. :func:`ring_max` over a ring of one
    point at the line itself (adding 0.0 leaves every coordinate as it is)."""
    p = np.asarray(p, dtype=float)
    return ring_max(values, p, s, d, np.zeros((len(p), 1, 3)), lo, step)


def ring_max(
    values: np.ndarray,
    entry: np.ndarray,
    t: np.ndarray,
    d: np.ndarray,
    ring: np.ndarray,
    lo: np.ndarray,
    step: float,
) -> np.ndarray:
    """``trilinear(values, entry[:, None, None, :] + t[None, :, None, None] * d[:, None, None,
    :] + ring[:, None, :, :], lo, step, "nearest").max(axis=2)`` (N, S), bit for bit, without
    the points' array: rings ``ring`` (N, R, 3) about lines from ``entry`` (N, 3) along ``d``
    (N, 3) at the stations ``t`` (S,), mm."""
    entry, d, ring = (np.ascontiguousarray(x, dtype=float) for x in (entry, d, ring))
    t = np.ascontiguousarray(t, dtype=float)
    out, finite = _ring_max(values, entry, t, d, ring, np.asarray(lo, float), float(step))
    if not finite:
        pts = entry[:, None, None, :] + t[None, :, None, None] * d[:, None, None, :]
        return trilinear(values, pts + ring[:, None, :, :], lo, step, "nearest").max(axis=2)
    return out


def load_kernel() -> None:
    """Load the compiled lookup now (numba's on-disk cache, and numba's own start on its first
    dispatch in a process: ~0.25-0.35 s of CPU) with the one signature the planner calls it
    with (float32 grid, float64 points, C order), so that a process forked after this has it
    loaded too (:func:`workflow.plan_spine.plan_spine`); the line and ring lookups likewise. It
    starts no thread."""
    grid, line = np.zeros((2, 2, 2), np.float32), np.zeros((1, 3))
    trilinear(grid, line, np.zeros(3), 1.0, "nearest")
    along_lines(grid, line, np.zeros(1), line, np.zeros(3), 1.0)
    ring_max(grid, line, np.zeros(1), line, np.zeros((1, 1, 3)), np.zeros(3), 1.0)
