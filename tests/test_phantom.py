"""The synthetic pig-spine phantom: meshes, ground truth, markers, files, bad input."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import open3d as o3d
import pytest
import trimesh

from common.errors import InputError
from phantoms.markers import REF_MARKERS_MM, ROBOT_MARKERS_MM, pair_distances
from phantoms.spine import build_phantom, parse_levels
from phantoms.vertebra import DEFAULT_LEVELS
from workflow.cli import main


@pytest.fixture(scope="module")
def written(phantom_dir):
    return phantom_dir


def test_every_mesh_is_watertight_with_outward_normals(written):
    out, truth = written
    for level in DEFAULT_LEVELS:
        outer = trimesh.load(out / f"{level}_outer.stl")
        inner = trimesh.load(out / f"{level}_inner.stl")
        for mesh in (outer, inner):
            assert mesh.is_watertight and mesh.is_winding_consistent
            assert mesh.volume > 0  # outward normals
        # Porcine lumbar vertebrae: 20-30 cm^3 of bone; the cancellous core about 55-65 %.
        assert 18_000 < outer.volume < 32_000  # mm^3
        assert 0.45 < inner.volume / outer.volume < 0.75
        # The cortex lies between the surfaces: every inner vertex is inside the outer mesh.
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.t.geometry.TriangleMesh.from_legacy(
                o3d.io.read_triangle_mesh(str(out / f"{level}_outer.stl"))
            )
        )
        d = scene.compute_signed_distance(inner.vertices[::50].astype(np.float32)).numpy()
        assert d.max() < -0.9  # mm: at least ~1 mm of cortex (1.25 mm design)
        lvl = next(x for x in truth["levels"] if x["level"] == level)
        assert lvl["outer_volume_mm3"] == pytest.approx(outer.volume, rel=1e-6)


def test_pedicles_are_porcine_and_the_axis_stays_in_cancellous_bone(written):
    out, truth = written
    for lvl in truth["levels"]:
        inner = o3d.io.read_triangle_mesh(str(out / f"{lvl['level']}_inner.stl"))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(inner))
        for ped in lvl["pedicles"]:
            assert 7.0 <= ped["isthmus_width_mm"] <= 9.0
            assert 25.0 <= ped["cortex_to_cortex_mm"] <= 34.5
            assert ped["corridor_length_mm"] > 24.0
            a = np.array(ped["corridor_start_mm"])
            b = np.array(ped["corridor_end_mm"])
            axis = np.array(ped["axis"])
            np.testing.assert_allclose((b - a) / np.linalg.norm(b - a), axis, atol=1e-9)
            t = np.linspace(0.3, np.linalg.norm(b - a) - 0.3, 200)
            pts = (a + t[:, None] * axis).astype(np.float32)
            assert scene.compute_signed_distance(pts).numpy().max() < 0.0  # inside, all along
            # Laterality: the left pedicle (+x in LPS) aims medially, toward -x.
            assert (axis[0] < 0) == (ped["side"] == "left")


def test_seeds_reproduce_exactly_and_vary_anatomy():
    a = build_phantom(["L3"], seed=5, workers=1)
    b = build_phantom(["L3"], seed=5, workers=1)
    c = build_phantom(["L3"], seed=6, workers=1)
    np.testing.assert_array_equal(a.levels[0].outer.vertices, b.levels[0].outer.vertices)
    assert a.truth == b.truth
    assert a.levels[0].dims != c.levels[0].dims
    assert len(a.levels[0].outer.vertices) != len(c.levels[0].outer.vertices)


def test_marker_geometries_have_distinct_distances(written):
    out, _ = written
    ref = json.loads((out / "ref_geometry.json").read_text())
    robot = json.loads((out / "robot_marker_geometry.json").read_text())
    assert ref["format"] == robot["format"] == "marker-geometry/1"
    np.testing.assert_allclose(ref["markers_mm"], REF_MARKERS_MM)
    for geometry in (REF_MARKERS_MM, ROBOT_MARKERS_MM):
        assert np.diff(pair_distances(geometry)).min() > 2.0  # mm apart within one array
    gaps = np.abs(pair_distances(REF_MARKERS_MM)[:, None] - pair_distances(ROBOT_MARKERS_MM))
    assert gaps.min() > 4.0  # mm: no distance of one array is mistaken for the other's


def test_fiducials_surround_the_spine_and_are_not_coplanar(written):
    out, truth = written
    rows = (out / "fiducials_ct.csv").read_text().splitlines()
    assert rows[0] == "name,x_mm,y_mm,z_mm" and len(rows) == 9
    pts = np.array([[float(v) for v in r.split(",")[1:]] for r in rows[1:]])
    s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    assert s[2] > 0.1 * s[0]  # spread in all three directions
    centres = np.array([lvl["T_ct_level"] for lvl in truth["levels"]])[:, :3, 3]
    assert pts[:, 2].min() < centres[:, 2].min() and pts[:, 2].max() > centres[:, 2].max()
    T_ct_ref = np.array(truth["ref"]["T_ct_ref"])
    np.testing.assert_allclose(T_ct_ref[:3, :3] @ T_ct_ref[:3, :3].T, np.eye(3), atol=1e-12)


def test_files_reload_with_trimesh_and_open3d(written):
    out, _ = written
    for name in ("L1_outer.ply", "L6_inner.ply", "spine_outer.stl", "base_plate.stl"):
        mesh_t = trimesh.load(out / name)
        mesh_o = o3d.io.read_triangle_mesh(str(out / name))
        assert len(mesh_t.faces) == len(np.asarray(mesh_o.triangles)) > 1000
    spine = trimesh.load(out / "spine_outer.stl")
    assert spine.body_count == 6


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("L7", "a level or a range"),
        ("L4-L2", "backwards"),
        ("L1-L3-L5", "a level or a range"),
        ("", "a level"),
    ],
)
def test_bad_level_names_and_ranges(text, needle):
    with pytest.raises(InputError, match=needle):
        parse_levels(text)


def test_level_forms():
    assert parse_levels("L2-L4") == ["L2", "L3", "L4"]
    assert parse_levels("l3") == ["L3"]


def test_resolution_that_would_exhaust_memory_is_refused_with_the_estimate(tmp_path, capsys):
    code = main(["phantom", "--out", str(tmp_path / "p"), "--resolution", "0.03"])
    err = capsys.readouterr().err
    assert code == 2 and "GiB per vertebra" in err
    assert not (tmp_path / "p").exists()
    assert main(["phantom", "--out", str(tmp_path / "p"), "--resolution", "2"]) == 2


def test_unwritable_output_folder_leaves_nothing(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["phantom", "--out", str(blocker), "--levels", "L3"]) == 2
    assert "a folder" in capsys.readouterr().err
    if os.geteuid() != 0:  # root ignores permission bits
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert main(["phantom", "--out", str(locked / "p"), "--levels", "L3"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"] + (
        [] if os.geteuid() == 0 else ["locked"]
    )


def _build_two_levels() -> None:
    from phantoms.spine import build_phantom

    build_phantom(["L2", "L3"], seed=3)


@pytest.mark.slow  # a daemon process importing and building a phantom (~6 CPU-s)
def test_phantom_builds_inside_a_daemon_process():
    """A Dask worker (a daemonic process) may not start processes: the phantom is then meshed
    in the worker itself, not refused."""
    import multiprocessing as mp

    proc = mp.get_context("spawn").Process(target=_build_two_levels, daemon=True)
    proc.start()
    proc.join(timeout=300)
    assert proc.exitcode == 0


def test_stl_files_stay_closed_when_vertices_round_to_the_same_float32():
    """Seed 901's L1 had two vertices a hair apart that an STL (float32) merges: read back,
    the file was not watertight and a study aborted. Written meshes are float32-exact now.
    A closed sphere with one such pair (1e-9 mm apart, away from the origin) is open once it
    passes through an STL as it is, and closed (its volume kept to 0.1 %) through
    ``_float32_exact``; a mesh without a pair comes back as it was. Then seed 901's L1 itself
    (its dimensions and pose drawn as the six-level phantom draws them, meshed as
    ``build_phantom`` meshes each level)."""
    import io

    import trimesh

    from phantoms.spine import _build_level, _float32_exact, posed_levels

    def through_stl(mesh):
        return trimesh.load(io.BytesIO(mesh.export(file_type="stl")), file_type="stl")

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    sphere.apply_translation([20.0, 30.0, 40.0])
    a, b = sphere.edges_unique[0]
    v = sphere.vertices.copy()
    v[b] = v[a] + 1e-9 * np.array([1.0, 0.5, 0.25])
    paired = trimesh.Trimesh(v, sphere.faces, process=False)
    assert paired.is_watertight and not through_stl(paired).is_watertight
    back = through_stl(_float32_exact(paired))
    assert back.is_watertight and back.volume == pytest.approx(sphere.volume, rel=1e-3)
    assert _float32_exact(sphere) is sphere

    dims, poses, _ = posed_levels(list(DEFAULT_LEVELS), np.random.default_rng(901))
    level = _build_level(("L1", dims[0], poses[0], 0.5))
    for mesh in (level.outer, level.inner):
        back = through_stl(mesh)
        assert back.is_watertight and back.volume > 0


def test_truth_and_marker_files_read_back_and_bad_ones_are_refused(written, tmp_path):
    from phantoms.formats import read_marker_geometry, read_truth

    out, truth = written
    assert read_truth(out / "truth.json") == truth
    markers, diameter = read_marker_geometry(out / "ref_geometry.json")
    np.testing.assert_allclose(markers, REF_MARKERS_MM)
    assert diameter > 0
    for mutate, field in (
        (lambda t: t.pop("levels"), "levels"),
        (lambda t: t["levels"][1].update(T_ct_level=[[1, 0, 0]]), "levels[1].T_ct_level"),
        (lambda t: t["fiducials"][0].pop("center_mm"), "fiducials[0].center_mm"),
        (lambda t: t["ref"].pop("T_ct_ref"), "ref.T_ct_ref"),
    ):
        bad = json.loads(json.dumps(truth))
        mutate(bad)
        (tmp_path / "truth.json").write_text(json.dumps(bad))
        with pytest.raises(InputError, match=rf"truth.json: {re.escape(field)}: expected"):
            read_truth(tmp_path / "truth.json")
    geometry = json.loads((out / "ref_geometry.json").read_text())
    for key, value, field in (
        ("markers_mm", [[0, 0, 0], [0, 0, 50]], "markers_mm"),
        ("sphere_diameter_mm", -11.5, "sphere_diameter_mm"),
    ):
        (tmp_path / "g.json").write_text(json.dumps(dict(geometry, **{key: value})))
        with pytest.raises(InputError, match=rf"g.json: {field}: expected"):
            read_marker_geometry(tmp_path / "g.json")
