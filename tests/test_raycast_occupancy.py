"""Occupancy by ray parity along a grid's lines (navigation.planning.raycast.occupancy): against the
analytic inside of shapes, against open3d's own random-ray test on real vertebrae, on a grid
whose lines run in a mesh's faces, and on a mesh with a hole (crossings that do not pair up)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh

from anatomy_helpers import human
from navigation.planning.raycast import SIGN_RAYS, occupancy, occupancy_grid, raycasting_scene


def _grid(lo: np.ndarray, shape: tuple[int, ...], step: float) -> np.ndarray:
    axes = [lo[i] + step * np.arange(shape[i]) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def test_a_sphere_is_inside_where_its_radius_says():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=20.0)  # faces 0.03 mm inside
    lo, step = np.array([-23.3, -22.9, -24.1]), 0.7
    shape = (68, 66, 70)
    occ = occupancy(raycasting_scene(sphere), lo, shape, step)
    r = np.linalg.norm(_grid(lo, shape, step), axis=-1)
    clear = np.abs(r - 20.0) > 0.05  # the facets lie within 0.03 mm of the true sphere
    assert occ.shape == shape
    np.testing.assert_array_equal(occ[clear], (r < 20.0)[clear])
    assert occ.sum() > 0.9 * (4 / 3) * np.pi * 20.0**3 / step**3


def test_a_box_whose_faces_lie_in_the_grid_planes():
    """A label map's mesh has faces in the planes and edges along the lines of a voxel grid:
    the rays run beside them, not in them, and every voxel off the faces is judged right."""
    box = trimesh.creation.box(extents=[10.0, 12.0, 8.0])  # faces at +/-5, +/-6, +/-4 mm
    lo, step = np.array([-8.0, -8.0, -8.0]), 1.0
    shape = (17, 17, 17)
    occ = occupancy(raycasting_scene(box), lo, shape, step)
    g = _grid(lo, shape, step)
    half = np.array([5.0, 6.0, 4.0])
    strictly_in = np.all(np.abs(g) < half - 1e-6, axis=-1)
    strictly_out = np.any(np.abs(g) > half + 1e-6, axis=-1)
    assert occ[strictly_in].all()
    assert not occ[strictly_out].any()
    assert strictly_in.sum() == 9 * 11 * 7


def test_it_agrees_with_open3ds_random_rays_on_a_real_vertebra():
    mesh = human("L3")
    scene = raycasting_scene(mesh)
    inside, lo, occ = occupancy_grid(scene, mesh.bounds, 1.0)
    g = _grid(lo, occ.shape, 1.0).astype(np.float32)
    theirs = scene.compute_occupancy(o3d.core.Tensor(g), nsamples=SIGN_RAYS).numpy() > 0.5
    differ = occ != theirs
    # Where the two differ the point lies on the surface itself (a tie either test may break).
    if differ.any():
        d = scene.compute_distance(o3d.core.Tensor(g[differ])).numpy()
        assert d.max() < 0.01
    assert differ.sum() < 1e-3 * theirs.sum()
    np.testing.assert_allclose(inside, lo + np.argwhere(occ), atol=1e-9)


def test_a_mesh_with_a_hole_falls_back_to_random_rays_where_crossings_do_not_pair():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=15.0)
    keep = ~(sphere.triangles_center[:, 2] > 14.0)  # a cap cut off: rays through it cross once
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    scene = raycasting_scene(holed)
    lo, step = np.array([-17.1, -16.8, -17.3]), 1.0
    shape = (35, 35, 35)
    occ = occupancy(scene, lo, shape, step)
    g = _grid(lo, shape, step).astype(np.float32)
    theirs = scene.compute_occupancy(o3d.core.Tensor(g), nsamples=SIGN_RAYS).numpy() > 0.5
    r = np.linalg.norm(g, axis=-1)
    # An open mesh has no inside for any ray test: open3d's own random rays call some deep
    # voxels outside (those that escape through the hole). A line whose crossings do not pair
    # is not trusted, so the column under the hole is not flipped: no more mistakes than
    # open3d's, and nothing outside called inside.
    deep = r < 10.0
    assert np.sum(deep & ~occ) <= np.sum(deep & ~theirs) < 0.05 * deep.sum()
    assert not occ[r > 16.0].any()
    column = deep & (np.hypot(g[..., 0], g[..., 1]) < 4.0)
    assert occ[column].mean() > 0.9


@pytest.mark.parametrize("step", [0.5, 1.0])
def test_the_grid_is_indexed_like_lo_plus_step_times_ijk(step):
    """A small cube placed off the grid's centre: its voxels at the indices its place gives."""
    cube = trimesh.creation.box(extents=[3.0, 3.0, 3.0])
    cube.apply_translation([4.25, -2.25, 1.25])
    lo = np.array([-6.0, -6.0, -6.0])
    shape = (25, 25, 25) if step == 1.0 else (49, 49, 49)
    occ = occupancy(raycasting_scene(cube), lo, shape, step)
    idx = np.argwhere(occ)
    pts = lo + step * idx
    assert np.all(np.abs(pts - [4.25, -2.25, 1.25]) < 1.5)
    assert len(idx) == (3 if step == 1.0 else 6) ** 3
