"""A vertebra mesh as planning queries it: open3d ray casting, signed distance, occupancy.

The mesh files (STL, PLY, OBJ in mm) are read and checked in :mod:`navigation.formats.mesh`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import open3d as o3d
import trimesh

# Rays cast to decide inside/outside (open3d's parity test): one ray that grazes an edge can
# flip a sign, so a point 3 mm inside can read 3 mm outside; the majority of five cannot flip
# without three coincident grazes.
SIGN_RAYS = 5


def raycasting_scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    """An open3d scene for signed distances (negative inside) to a mesh."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    return scene


def signed_distance(scene: o3d.t.geometry.RaycastingScene, points: np.ndarray) -> np.ndarray:
    """Signed distance (mm, negative inside) of points (N, 3) to the scene's surface."""
    pts = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_signed_distance(pts, nsamples=SIGN_RAYS).numpy().astype(float)


FIRST_MM = 0.25  # the largest estimates measured first: within this of the largest


class DistanceEstimate(Protocol):
    """An approximation of a scene's signed distance (mm, negative inside) with a bound:
    ``estimate(points)`` returns the values (M,) and their error bounds (M,), mm (inf where
    it has none)."""

    def estimate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def signed_distance_deciding(
    scene: o3d.t.geometry.RaycastingScene,
    points: np.ndarray,
    estimate: DistanceEstimate,
    pools: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    always: int,
) -> np.ndarray:
    """Signed distances (M,) of ``points`` (M, 3), right in sign everywhere and in value
    where they can decide the largest of a pool: what :func:`signed_distance` gives there, at
    a fraction of its queries (the closest-point query is the costly part: ~25 us a point deep
    in the bone against ~3 us near the surface; the sign's rays ~3 us).

    The sign: the estimate's where it lies farther from 0 than its bound (the signed distance
    cannot change sign within it), else the majority of ``SIGN_RAYS`` rays, as
    :func:`signed_distance` decides it. ``pools(sign)`` gives, from the signs (+-1), two
    masks: ``judged`` and ``walls``. The pool is the judged points outside the surface if any
    (a breach: its depth is their largest distance), else ``walls`` (the margin: their largest
    signed distance). Measured first: the pool's points whose estimates lie within
    ``FIRST_MM`` of its largest, and point ``always``. A pool point whose estimate plus its
    bound lies below the floor (the largest of the pool's estimates less their bounds and of
    the values measured) cannot hold the largest value: its closest-point query is left out,
    its value set to -inf inside and to 1e-30 outside (its sign kept); the pool's other points
    are measured, and so is every point whose sign the rays decide. Where a measured value
    lies outside its estimate's bound (the estimate is wrong there: its sign disagrees with
    the rays, or its bound does not hold) or is 0 (a sample on the surface, neither inside nor
    outside), every point is measured (:func:`signed_distance`).
    """
    pts = np.ascontiguousarray(points, dtype=np.float32)
    values, error = estimate.estimate(points)
    inside = values < 0.0
    rays = np.abs(values) <= error  # elsewhere the estimate's bound decides the sign
    query = o3d.core.Tensor(pts[rays])
    inside[rays] = scene.compute_occupancy(query, nsamples=SIGN_RAYS).numpy() > 0.5
    sign = np.where(inside, -1.0, 1.0)
    exact = np.full(len(pts), np.nan)
    # Near the surface the distance too: a sample on it (0) is neither inside nor outside.
    if not _measure(scene, pts, rays, sign, values, error, exact):
        return signed_distance(scene, points)
    judged, walls = pools(sign)
    breach = judged & ~inside
    pool = breach if breach.any() else walls
    # First the pool's largest estimates: the largest exact value among them raises the floor
    # (the pool's largest is at least that), which leaves out more of the rest.
    floor = float(np.max(np.where(pool, values - error, -np.inf), initial=-np.inf))
    top = float(np.max(np.where(pool, values, -np.inf), initial=-np.inf))
    first = pool & (values >= top - FIRST_MM)
    first[always] = True
    if not _measure(scene, pts, first & ~rays, sign, values, error, exact):
        return signed_distance(scene, points)
    known = first | rays
    floor = max(floor, float(np.max(np.where(pool & known, exact, -np.inf), initial=-np.inf)))
    rest = pool & ~known & (values + error >= floor)
    if not _measure(scene, pts, rest, sign, values, error, exact):
        return signed_distance(scene, points)
    measured = known | rest
    out = np.where(inside, -np.inf, 1e-30)
    out[measured] = exact[measured]
    return out


def _measure(
    scene: o3d.t.geometry.RaycastingScene,
    pts: np.ndarray,
    where: np.ndarray,
    sign: np.ndarray,
    values: np.ndarray,
    error: np.ndarray,
    exact: np.ndarray,
) -> bool:
    """The signed distances (mm) of the points ``pts[where]`` (``where`` (M,) bool; signs
    ``sign`` (M,)) into ``exact`` (M,); False if one is 0 or lies outside its estimate's
    bound (``values``, ``error`` (M,)): then the estimate cannot be trusted."""
    if not where.any():
        return True
    dist = scene.compute_distance(o3d.core.Tensor(pts[where])).numpy().astype(float)
    exact[where] = sign[where] * dist
    return not (np.any(dist <= 0.0) or np.any(np.abs(exact[where] - values[where]) > error[where]))


# Scan-line rays start this far (mm) off the grid's lines, along no axis of the grid: a mesh
# from a label map has faces in the planes and edges along the lines of a voxel grid, where a
# ray run exactly along them would graze. The voxel centre a ray judges moves by as much.
SCAN_OFFSET_MM = np.array([1.3e-3, 0.7e-3, 1.1e-3])


def occupancy(
    scene: o3d.t.geometry.RaycastingScene, lo: np.ndarray, shape: tuple[int, ...], step: float
) -> np.ndarray:
    """Inside/outside of a closed mesh at the centres ``lo + step * (i, j, k)`` of a grid.

    Ray parity along the grid's lines: one ray along every line of the grid in each of the
    three axis directions lists where it crosses the surface (open3d ``list_intersections``);
    the crossings before a voxel centre, odd or even, say inside or out, for the whole line at
    once. A voxel is decided where its three lines agree; where they do not (a ray grazing an
    edge, or a point on the surface itself) or a line's crossings do not pair up (odd: it hit
    an edge twice or a vertex once), by open3d's own test, the majority of ``SIGN_RAYS``
    random rays. open3d's test alone casts those rays from every voxel, each through the whole
    mesh: ~20x the time (0.30 s a vertebra at 1 mm against 0.015 s). open3d offers no filled
    voxelisation (its ``VoxelGrid`` holds the surface's voxels only), trimesh's fill is slower
    still: so the scan is written here.

    Returns
    -------
    (I, J, K) bool ndarray
        True inside, indexed like ``lo + step * (i, j, k)``.
    """
    lo = np.asarray(lo, float)
    shape = tuple(int(n) for n in shape)
    votes = np.zeros(shape, np.int8)
    valid = np.zeros(shape, np.int8)
    for a in range(3):
        b, c = (k for k in range(3) if k != a)
        jb, jc = np.meshgrid(np.arange(shape[b]), np.arange(shape[c]), indexing="ij")
        origins = np.empty((jb.size, 3))
        origins[:, b] = lo[b] + step * jb.ravel() + SCAN_OFFSET_MM[b]
        origins[:, c] = lo[c] + step * jc.ravel() + SCAN_OFFSET_MM[c]
        origins[:, a] = lo[a] - step
        rays = np.zeros((jb.size, 6), np.float32)
        rays[:, :3], rays[:, 3 + a] = origins, 1.0  # unit direction: t_hit in mm
        hits = scene.list_intersections(o3d.core.Tensor(rays))
        per_ray = np.diff(hits["ray_splits"].numpy())
        ray = np.repeat(np.arange(jb.size), per_ray)
        # A crossing at t lies before the voxel centres at t_j = step * (j + 1) > t.
        first = np.clip(np.floor(hits["t_hit"].numpy() / step).astype(int), 0, shape[a])
        crossings = np.bincount(
            ray * (shape[a] + 1) + first, minlength=jb.size * (shape[a] + 1)
        ).reshape(jb.size, shape[a] + 1)
        inside = (np.cumsum(crossings, axis=1)[:, : shape[a]] & 1).astype(np.int8)
        paired = np.broadcast_to((per_ray % 2 == 0)[:, None], inside.shape).astype(np.int8)
        order = np.argsort([b, c, a])  # (line b, line c, along a) -> (i, j, k)
        votes += np.transpose((inside * paired).reshape(shape[b], shape[c], shape[a]), order)
        valid += np.transpose(paired.reshape(shape[b], shape[c], shape[a]), order)
    occ = 2 * votes > valid
    unsure = (valid < 3) | ((votes != 0) & (votes != valid))
    if unsure.any():
        points = lo + step * np.argwhere(unsure)
        query = o3d.core.Tensor(points.astype(np.float32))
        occ[unsure] = scene.compute_occupancy(query, nsamples=SIGN_RAYS).numpy() > 0.5
    return occ


def occupancy_grid(
    scene: o3d.t.geometry.RaycastingScene, bounds: np.ndarray, step: float, pad: float = 2.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inside/outside of the scene on a regular grid over ``bounds`` (2, 3) padded by ``pad``
    (:func:`occupancy`).

    Returns
    -------
    inside : (K, 3) ndarray
        Centres of the inside voxels, mm.
    lo : (3,) ndarray
        The grid's first voxel centre, mm.
    occ : (I, J, K) bool ndarray
        Occupancy, indexed like ``lo + step * (i, j, k)``.
    """
    lo = np.asarray(bounds[0], float) - pad
    shape = tuple(int(n) for n in np.ceil((np.asarray(bounds[1]) + pad - lo) / step) + 1)
    occ = occupancy(scene, lo, shape, step)
    idx = np.argwhere(occ)
    return lo + step * idx, lo, occ
