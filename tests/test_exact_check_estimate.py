"""The exact margin check with the grid's estimate
(navigation.planning.raycast.signed_distance_deciding,
navigation.planning.margins.screw_margins(..., estimate)): the same margins, breach, grade, worst
point
and full entry as the check that measures every sample, on a real vertebra and on the surface of
a label map of it, for screws that keep a margin, graze or breach; a wrong estimate is caught and
every sample measured; and the grid's bound holds against open3d's exact signed distance."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomy_helpers import human, write_label_map
from navigation.planning.corridor import EXACT_ERROR_MM, SdfGrid
from navigation.planning.labelmap import read_label_map, surface_of
from navigation.planning.margins import BreachContext, screw_margins
from navigation.planning.raycast import raycasting_scene, signed_distance


@pytest.fixture(scope="module", params=["stl", "label map"])
def bone(request, tmp_path_factory):
    """A real vertebra (L3) as its STL or as the surface of a 0.8 mm label map of it: its
    scene, grid (over the mesh's box) and mesh."""
    mesh = human("L3")
    if request.param == "label map":
        seg = tmp_path_factory.mktemp("seg") / "seg.nii.gz"
        write_label_map([(mesh, 22)], seg, voxel=0.8)
        data, affine = read_label_map(seg)
        mesh = surface_of(data, affine, 22, "L3", "test").mesh
    scene = raycasting_scene(mesh)
    return scene, SdfGrid(scene, mesh.bounds[0] - 4.0, mesh.bounds[1] + 4.0), mesh


def _lines(mesh, count: int, seed: int):
    """Screws from points inside the bone toward random directions: deep, grazing, breaching,
    some running out of the grid's box (mm)."""
    rng = np.random.default_rng(seed)
    inside = mesh.vertices[rng.choice(len(mesh.vertices), count)]
    inside = inside + rng.normal(0.0, 3.0, inside.shape)
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lengths = rng.uniform(15.0, 60.0, count)
    diameters = rng.choice([3.5, 4.5, 5.5, 6.5, 7.5, 8.5], count)
    return zip(inside, d, lengths, diameters, strict=True)


def test_the_estimate_changes_nothing_the_check_reports(bone):
    scene, grid, mesh = bone
    c = mesh.centroid
    context = BreachContext(np.eye(3), c, -5.0, 5.0)  # arch and body walls through the middle
    kinds = set()
    for entry, d, length, diameter in _lines(mesh, 60, seed=3):
        for ctx in (None, context):
            full = screw_margins(scene, entry, d, length, diameter, None, ctx)
            fast = screw_margins(scene, entry, d, length, diameter, None, ctx, grid)
            assert fast.to_dict() == full.to_dict()
            kinds.add(full.grade == "A")
    assert kinds == {True, False}  # both margins and breaches were compared


def test_screws_along_the_pedicles_keep_the_same_margins(bone):
    """Screws where the planner puts them (through the pedicles into the body, margins of a
    millimetre or so), moved across the pedicle in 0.5 mm steps."""
    scene, grid, mesh = bone
    count = 0
    for sign in (1.0, -1.0):
        # The human mesh is LPS: the pedicles lie either side of the canal, behind the body.
        c = mesh.centroid
        for dx in np.arange(-2.0, 2.01, 0.5):
            entry = c + np.array([sign * (12.0 + dx), 25.0, 0.0])
            d = np.array([-sign * 0.2, -1.0, 0.0])
            d /= np.linalg.norm(d)
            for diameter in (4.5, 6.5, 8.5):
                full = screw_margins(scene, entry, d, 45.0, diameter)
                fast = screw_margins(scene, entry, d, 45.0, diameter, estimate=grid)
                assert fast.to_dict() == full.to_dict()
                count += 1
    assert count == 54


class _Wrong:
    """An estimate that claims a bound it does not keep (values 3 mm off)."""

    def __init__(self, grid):
        self.grid = grid

    def estimate(self, points):
        values, error = self.grid.estimate(points)
        return values + 3.0, np.minimum(error, 0.5)


def test_a_wrong_estimate_is_caught_and_every_sample_measured(bone):
    scene, grid, mesh = bone
    for entry, d, length, diameter in _lines(mesh, 10, seed=5):
        full = screw_margins(scene, entry, d, length, diameter)
        assert screw_margins(
            scene, entry, d, length, diameter, estimate=_Wrong(grid)
        ).to_dict() == (full.to_dict())


def test_the_grids_bound_holds(bone):
    """Against open3d's signed distance on points near the surface and deep in the bone."""
    scene, grid, mesh = bone
    rng = np.random.default_rng(11)
    lo, hi = mesh.bounds
    pts = rng.uniform(lo - 3.0, hi + 3.0, size=(40000, 3))
    values, error = grid.estimate(pts)
    exact = signed_distance(scene, pts)
    bounded = np.isfinite(error)
    assert bounded.mean() > 0.99
    assert np.all(np.abs(values - exact)[bounded] <= error[bounded])
    assert (error == EXACT_ERROR_MM).sum() > 2000  # the band's bound tried on many points


class _Noisy:
    """An estimate that keeps its bound at the edge: the exact signed distance moved by its
    full bound (1 mm) up or down at random, point by point."""

    def __init__(self, scene, seed: int):
        self.scene, self.rng = scene, np.random.default_rng(seed)

    def estimate(self, points):
        exact = signed_distance(self.scene, points)
        bound = np.full(len(exact), 1.0)
        return exact + bound * (1.0 - 1e-6) * self.rng.choice([-1.0, 1.0], len(exact)), bound


def test_any_estimate_within_its_bound_gives_the_same_result(bone):
    """The rule that leaves a sample unmeasured holds for every estimate within its bound, the
    worst one included (each value off by the whole bound, either way)."""
    scene, _, mesh = bone
    for k, (entry, d, length, diameter) in enumerate(_lines(mesh, 30, seed=7)):
        full = screw_margins(scene, entry, d, length, diameter)
        fast = screw_margins(scene, entry, d, length, diameter, estimate=_Noisy(scene, k))
        assert fast.to_dict() == full.to_dict()


def test_samples_on_the_surface_are_neither_inside_nor_outside():
    """A box whose top face the screw's first ring lies in (signed distance exactly 0): that
    ring is not inside, so the full entry is the next station (0.25 mm), as the full check
    says; down the axis, off it to the side and breaching, grazing a wall by 0.01 mm."""
    box = trimesh.creation.box((20.0, 20.0, 60.0))
    scene = raycasting_scene(box)
    grid = SdfGrid(scene, box.bounds[0] - 3.0, box.bounds[1] + 3.0)
    down = np.array([0.0, 0.0, -1.0])
    for entry in ([0.0, 0.0, 30.0], [0.0, 0.0, 29.5], [9.0, 0.0, 30.0], [0.0, 6.99, 30.0]):
        full = screw_margins(scene, np.array(entry), down, 40.0, 6.0)
        fast = screw_margins(scene, np.array(entry), down, 40.0, 6.0, estimate=grid)
        assert fast.to_dict() == full.to_dict()
    assert full.margin_mm == pytest.approx(0.01, abs=1e-4)
