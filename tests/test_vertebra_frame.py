"""The vertebra frame belongs to the bone (navigation.planning.vertebra_frame): the endplate's fixed
point does not depend on where its search starts, the canal's front wall and the weighted
plane fit are continuous, a turned copy of a real vertebra gets the same frame, and the
planner's distance grid samples the same bone points whatever box its landmarks give."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from anatomy_helpers import human
from benchmarks.bench_planning import moved_copy
from navigation.planning.corridor import GRID_MM, SdfGrid
from navigation.planning.frame_symmetry import symmetry_plane
from navigation.planning.raycast import occupancy_grid, raycasting_scene
from navigation.planning.vertebra_frame import (
    GRID_MM as FRAME_GRID_MM,
)
from navigation.planning.vertebra_frame import (
    _about_x,
    _canal_front,
    _endplate_frame,
    _fit_plane,
    canal_axis,
    find_frame,
)


def test_weighted_plane_fit_ignores_outliers_and_fades_weights():
    rng = np.random.default_rng(4)
    normal = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-15.0, 15.0, (2, 400))
    points = np.array([5.0, 2.0, 30.0]) + a[:, None] * u + b[:, None] * v
    points += rng.normal(0.0, 0.1, (400, 1)) * normal  # 0.1 mm of noise across the plane
    points[:40] += 6.0 * normal  # an osteophyte: 10 % of the points 6 mm off the plane
    c, n = _fit_plane(points, np.ones(len(points)))
    assert np.degrees(np.arccos(abs(n @ normal))) < 0.2
    assert abs((c - np.array([5.0, 2.0, 30.0])) @ normal) < 0.05  # mm
    # A weight of zero is no point; a weight changed a little moves the plane a little.
    c0, n0 = _fit_plane(points[40:], np.ones(360))
    weights = np.ones(len(points))
    weights[:40] = 0.0
    c1, n1 = _fit_plane(points, weights)
    np.testing.assert_allclose(c1, c0, atol=1e-9)
    assert abs(n1 @ n0) > 1.0 - 1e-12
    weights[40] = 0.999
    _, n2 = _fit_plane(points, weights)
    assert np.degrees(np.arccos(min(1.0, abs(n2 @ n1)))) < 1e-3


@pytest.fixture(scope="module")
def l4_start():
    """What find_frame has before the endplates: the symmetry plane and the canal axis."""
    mesh = human("L4")
    scene = raycasting_scene(mesh)
    inside = occupancy_grid(scene, mesh.bounds, FRAME_GRID_MM)[0]
    n, c, _ = symmetry_plane(mesh, scene, inside)
    d, canal_ct, _ = canal_axis(inside, n, c)
    ap = np.cross(n, d)
    if ap[1] < 0:
        ap = -ap
    R0 = np.column_stack([np.cross(ap, d), ap, d])
    pivot = canal_ct + (c - canal_ct @ n) * n
    return mesh, scene, R0, pivot


def test_the_endplate_fixed_point_does_not_depend_on_the_start(l4_start):
    mesh, scene, R0, pivot = l4_start
    vertices, normals = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)
    front = _canal_front(scene, R0, pivot, np.arange(-5.0, 5.1, 1.0))
    found = []
    for start_deg in (-3.0, 0.0, 3.0):  # the canal axis's search is 1 deg coarse
        R_start = R0 @ _about_x(np.array([0.0, -np.sin(np.radians(start_deg)), 1.0]))
        R, fit, _ = _endplate_frame(vertices, normals, R_start, pivot, front, 0.0)
        # At the fixed point the fit made in the frame is level in it.
        assert abs(np.degrees(np.arctan2(fit.superior_n[1], fit.superior_n[2]))) < 1e-5
        found.append(R[:, 2])
    for z in found[1:]:
        assert np.degrees(np.arccos(min(1.0, z @ found[0]))) < 1e-4


def test_the_canal_front_is_continuous_in_the_frame(l4_start):
    _, scene, R0, pivot = l4_start
    heights = np.arange(-5.0, 5.1, 1.0)
    front = _canal_front(scene, R0, pivot, heights)
    assert (front - pivot) @ R0[:, 1] < -3.0  # the wall lies in front of the canal's centre
    R1 = R0 @ Rotation.from_euler("x", 0.01, degrees=True).as_matrix()
    moved = _canal_front(scene, R1, pivot, heights)
    assert abs((moved - front) @ R0[:, 1]) < 0.01  # mm, for a hundredth of a degree


@pytest.mark.parametrize(
    ("level", "axis", "deg"),
    [("L2", "x", 10.0), ("L2", "z", 30.0), ("L3", "y", 30.0), ("L4", "x", 30.0)],
)
def test_a_turned_vertebra_gets_the_same_frame(level, axis, deg):
    """L2 and L4 turned 10-30 deg moved the frame by up to 0.6 deg / 0.4 mm when the endplate
    was fitted in the canal axis's frame and the body bounded by a silhouette's pixels."""
    mesh = human(level)
    f0 = find_frame(mesh)
    moved, T = moved_copy(mesh, axis, deg)
    f1 = find_frame(moved)
    expected = T @ f0.T_ct_vertebra
    turn = Rotation.from_matrix(expected[:3, :3].T @ f1.T_ct_vertebra[:3, :3]).magnitude()
    assert np.degrees(turn) < 0.01
    assert np.linalg.norm(expected[:3, 3] - f1.T_ct_vertebra[:3, 3]) < 0.01  # mm
    np.testing.assert_allclose(f1.canal_center_vertebra, f0.canal_center_vertebra, atol=0.01)
    assert f1.canal_half_depth_mm == pytest.approx(f0.canal_half_depth_mm, abs=1e-6)
    assert f1.body_front_y_mm == pytest.approx(f0.body_front_y_mm, abs=0.01)


def test_the_distance_grid_keeps_to_the_frame_lattice():
    mesh = human("L3")
    scene = raycasting_scene(mesh)
    centre = mesh.bounds.mean(axis=0)
    a = SdfGrid(scene, centre - 10.3, centre + 10.2)
    b = SdfGrid(scene, centre - 10.7, centre + 10.9)  # another box from other landmarks
    assert np.allclose(a.lo / GRID_MM, np.round(a.lo / GRID_MM))
    k = np.round((a.lo - b.lo) / GRID_MM).astype(int)
    np.testing.assert_allclose(a.lo, b.lo + k * GRID_MM, atol=1e-9)
    common = b.values[k[0] : k[0] + a.values.shape[0], k[1] : k[1] + a.values.shape[1]]
    common = common[:, :, k[2] : k[2] + a.values.shape[2]]
    near = np.abs(a.values) < 1.5  # the exact band, where margins are decided
    np.testing.assert_allclose(common[near], a.values[near], atol=1e-5)


def test_the_canal_front_ignores_rays_that_start_inside_bone():
    """A bar of bone across the canal at mid-height (a lamina's edge, an ossified ligament):
    the rays that start inside it leave it through its front face, which is not the wall."""
    import trimesh

    body = trimesh.creation.box(bounds=[[-20.0, -30.0, -12.0], [20.0, -10.0, 12.0]])
    bar = trimesh.creation.box(bounds=[[-15.0, -2.0, -1.0], [15.0, 2.0, 1.0]])
    scene = raycasting_scene(trimesh.util.concatenate([body, bar]))
    front = _canal_front(scene, np.eye(3), np.zeros(3), np.arange(-5.0, 5.1, 1.0))
    np.testing.assert_allclose(front, [0.0, -10.0, 0.0], atol=1e-4)  # the body's back, mm
