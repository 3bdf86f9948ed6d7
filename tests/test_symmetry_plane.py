"""The left-right symmetry plane (navigation.planning.frame_symmetry.symmetry_plane, mirror ICP):
found on a shape with one known plane of symmetry, turned and moved, and on a real vertebra
the same plane as the robust cost's own minimum."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from anatomy_helpers import human
from navigation.planning.frame_symmetry import SYMMETRY_CAP_MM, symmetry_plane
from navigation.planning.frame_symmetry import mirror as _mirror
from navigation.planning.raycast import occupancy_grid, raycasting_scene


def _mirror_symmetric_shape() -> trimesh.Trimesh:
    """Three disjoint closed parts, symmetric about x = 0 only (not about y or z)."""
    a = trimesh.creation.box(extents=[24.0, 8.0, 6.0])
    b = trimesh.creation.icosphere(subdivisions=3, radius=4.0)
    b.apply_translation([0.0, 12.0, 4.0])
    c = trimesh.creation.box(extents=[10.0, 4.0, 4.0])
    c.apply_translation([0.0, -9.0, -3.0])
    return trimesh.util.concatenate([a, b, c])


@pytest.mark.parametrize(("z_deg", "y_deg"), [(7.0, 4.0), (-12.0, 0.0), (3.0, -9.0)])
def test_a_shape_turned_and_moved_gives_its_own_plane(z_deg, y_deg):
    shape = _mirror_symmetric_shape()
    R = Rotation.from_euler("zy", [z_deg, y_deg], degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [30.0, -20.0, 15.0]
    shape.apply_transform(T)
    scene = raycasting_scene(shape)
    inside = occupancy_grid(scene, shape.bounds, 1.0)[0]
    n, c, rms = symmetry_plane(shape, scene, inside)
    expected = R[:, 0]
    assert np.degrees(np.arccos(min(1.0, abs(n @ expected)))) < 0.05
    assert c * np.sign(n @ expected) == pytest.approx(expected @ T[:3, 3], abs=0.02)
    assert rms < 0.05  # mm: the mirror image lies on the surface


def test_on_a_real_vertebra_it_is_the_robust_costs_minimum():
    """The ICP's plane against a simplex search on the robust cost itself (the mean capped
    squared distance of the mirrored surface samples, the plane's definition)."""
    mesh = human("L4")
    scene = raycasting_scene(mesh)
    inside = occupancy_grid(scene, mesh.bounds, 1.0)[0]
    n, c, rms = symmetry_plane(mesh, scene, inside)
    pts = np.asarray(trimesh.sample.sample_surface(mesh, 1000, seed=0)[0])

    def cost(x: np.ndarray) -> float:
        m = n + x[0] * np.cross(n, [0.0, 0.0, 1.0]) + x[1] * np.cross(n, [0.0, 1.0, 0.0])
        m /= np.linalg.norm(m)
        q = o3d.core.Tensor(_mirror(pts, m, c + x[2]).astype(np.float32))
        d = scene.compute_distance(q).numpy().astype(float)
        return float(np.mean(np.minimum(d, SYMMETRY_CAP_MM) ** 2))

    simplex = np.vstack([np.zeros(3), np.diag([0.02, 0.02, 0.5])])
    res = minimize(cost, np.zeros(3), method="Nelder-Mead", options={"initial_simplex": simplex})
    assert np.degrees(np.hypot(*res.x[:2])) < 0.05 and abs(res.x[2]) < 0.05
    assert res.fun >= cost(np.zeros(3)) - 1e-3
    assert rms == pytest.approx(np.sqrt(cost(np.zeros(3))), rel=1e-6)
