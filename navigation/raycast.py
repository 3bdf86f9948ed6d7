"""A vertebra mesh as planning queries it: open3d ray casting, signed distance, occupancy.

The mesh files (STL, PLY, OBJ in mm) are read and checked in :mod:`navigation.formats.mesh`.
"""

from __future__ import annotations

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


def occupancy_grid(
    scene: o3d.t.geometry.RaycastingScene, bounds: np.ndarray, step: float, pad: float = 2.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inside/outside of the scene on a regular grid over ``bounds`` (2, 3) padded by ``pad``.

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
    axes = [lo[i] + step * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)
    occ = scene.compute_occupancy(o3d.core.Tensor(grid), nsamples=SIGN_RAYS).numpy() > 0.5
    idx = np.argwhere(occ)
    return lo + step * idx, lo, occ
