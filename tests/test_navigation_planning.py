"""Planning on vertebra meshes: loading, automatic plans, margins and grades, Slicer markups."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest
import trimesh

from calib_helpers import slicer_schema_path
from common.errors import InputError
from navigation.formats.mesh import load_mesh
from navigation.formats.plan import load_plan, save_plan
from navigation.formats.slicer import load_markups, save_markups
from navigation.planning.autoplan import evaluate_trajectory, plan_vertebra
from navigation.planning.margins import grade, screw_margins
from navigation.planning.raycast import raycasting_scene, signed_distance
from navigation.screws import Screw, Trajectory
from workflow.cli import main

SCHEMA = slicer_schema_path()


def test_every_level_is_planned_in_bone_and_on_the_true_axis(phantom_dir):
    out, truth = phantom_dir
    for lvl in truth["levels"]:
        mesh = load_mesh(out / f"{lvl['level']}_outer.stl")
        plans = plan_vertebra(mesh, lvl["level"])
        assert [p.info["side"] for p in plans] == ["left", "right"]
        for p in plans:
            gt = next(g for g in lvl["pedicles"] if g["side"] == p.info["side"])
            axis = np.array(gt["axis"])
            offset = np.linalg.norm(
                np.cross(np.array(gt["isthmus_center_mm"]) - p.entry_ct, p.direction)
            )
            angle = np.rad2deg(np.arccos(np.clip(p.direction @ axis, -1, 1)))
            assert offset < 2.0  # mm from the true isthmus centre
            # The corridor's bisector, not the drawn axis: within 6 deg of it.
            assert angle < 6.0
            assert p.info["margins"]["grade"] == "A"
            assert p.info["margins"]["margin_mm"] >= 1.0 - 1e-6  # the default margin
            assert abs(p.info["isthmus_width_mm"] - gt["isthmus_width_mm"]) < 0.7
            assert p.screw.diameter_mm <= p.info["isthmus_width_mm"] - 2 * 1.0 + 1e-9
            # Short of the anterior cortex: the tip stays inside the bone.
            assert p.screw.length_mm < p.info["path_to_anterior_cortex_mm"]
            # Issue 36's length rule on the phantom's drawn pedicle axis (its ground truth, a
            # ray cast on the raw triangles: no code of the planner's): at least 70 % of its
            # chord from the posterior to the anterior cortex.
            assert p.screw.length_mm >= 0.7 * _chord(mesh, gt["isthmus_center_mm"], axis)


def _chord(mesh, through, d) -> float:
    """The line through ``through`` along ``d`` (ct, mm): its chord through the bone, from the
    last surface crossing behind the point to the first ahead of it (trimesh's ray test)."""
    d = np.asarray(d, float) / np.linalg.norm(d)
    origin = np.asarray(through, float) - 200.0 * d
    hits, _, _ = mesh.ray.intersects_location(origin[None], d[None], multiple_hits=True)
    s = (hits - through) @ d
    return float(s[s > 0].min() - s[s < 0].max())


def test_grades():
    assert [grade(x) for x in (-1.0, 0.0, 0.5, 1.99, 2.0, 3.9, 4.0, 5.99, 6.0, 9.0)] == [
        "A",
        "A",
        "B",
        "B",
        "C",
        "C",
        "D",
        "D",
        "E",
        "E",
    ]


def test_open3d_distance_matches_trimesh(phantom_dir):
    out, _ = phantom_dir
    mesh = load_mesh(out / "L3_outer.stl")
    rng = np.random.default_rng(0)
    pts = mesh.bounds[0] + rng.random((60, 3)) * mesh.extents
    ours = signed_distance(raycasting_scene(mesh), pts)
    theirs = -trimesh.proximity.signed_distance(mesh, pts)  # trimesh: positive inside
    np.testing.assert_allclose(ours, theirs, atol=1e-3)  # mm


def test_margin_of_a_screw_on_a_cylinder_is_analytic():
    cyl = trimesh.creation.cylinder(radius=4.0, height=60.0, sections=256)  # along z
    scene = raycasting_scene(cyl)
    m = screw_margins(scene, np.array([0.0, 0.0, -25.0]), np.array([0.0, 0.0, 1.0]), 40.0, 5.0)
    assert m.grade == "A" and m.margin_mm == pytest.approx(4.0 - 2.5, abs=0.01)
    off = screw_margins(scene, np.array([3.0, 0.0, -25.0]), np.array([0.0, 0.0, 1.0]), 40.0, 5.0)
    assert off.grade == "B" and off.breach_mm == pytest.approx(3.0 + 2.5 - 4.0, abs=0.01)


def test_a_trajectory_that_leaves_the_bone_is_flagged(phantom_dir):
    out, truth = phantom_dir
    mesh = load_mesh(out / "L3_outer.stl")
    gt = truth["levels"][2]["pedicles"][0]
    entry = np.array(gt["entry_mm"])
    wrong = Trajectory(
        "L3 lateral", entry, entry + 30 * np.array([1.0, -1.0, 0.0]) / np.sqrt(2), Screw(5.0, 30.0)
    )
    info = evaluate_trajectory(mesh, wrong)
    assert info["margins"]["grade"] in "BCDE" and info["margins"]["breach_mm"] > 0
    assert "leaves the bone" in info["warnings"][0]


def test_bad_meshes_are_refused(tmp_path):
    box = trimesh.creation.box([30.0, 30.0, 30.0])
    open_box = box.copy()
    open_box.update_faces(np.arange(len(box.faces)) != 0)
    open_box.export(tmp_path / "open.stl")
    with pytest.raises(InputError, match="watertight"):
        load_mesh(tmp_path / "open.stl")
    metres = box.copy()
    metres.apply_scale(0.001)
    metres.export(tmp_path / "m.stl")
    with pytest.raises(InputError, match=r"units.*metres"):
        load_mesh(tmp_path / "m.stl")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(InputError, match="STL, PLY or OBJ"):
        load_mesh(tmp_path / "x.txt")
    box.export(tmp_path / "ok.obj")
    assert load_mesh(tmp_path / "ok.obj").is_watertight


def test_plan_file_round_trip(tmp_path):
    t = Trajectory(
        "L2 left",
        np.array([1.0, 2.0, 3.0]),
        np.array([1.0, -20.0, 3.0]),
        Screw(5.5, 30.0),
        {"side": "left"},
    )
    back = load_plan(save_plan([t], tmp_path / "p.json"))[0]
    np.testing.assert_array_equal(back.entry_ct, t.entry_ct)
    np.testing.assert_array_equal(back.target_ct, t.target_ct)
    np.testing.assert_allclose(back.direction, [0.0, -1.0, 0.0])
    assert back.screw == t.screw and back.info["side"] == "left"
    bad = json.loads((tmp_path / "p.json").read_text())
    bad["trajectories"][0]["screw"]["diameter_mm"] = 20.0  # no pedicle screw is 20 mm
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(InputError, match=r"trajectories\[0\].diameter_mm"):
        load_plan(tmp_path / "bad.json")


@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_slicer_markups_are_valid_and_read_back_in_lps(tmp_path, system):
    t = Trajectory(
        "L4 right", np.array([-12.0, 22.0, -30.0]), np.array([-8.0, -2.0, -29.0]), Screw(6.0, 25.0)
    )
    path = save_markups([t], tmp_path / "plan.mrk.json", system)
    doc = json.loads(path.read_text())
    jsonschema.validate(doc, json.loads(SCHEMA.read_text()))  # the shared schema
    markup = doc["markups"][0]
    assert markup["type"] == "Line" and markup["coordinateSystem"] == system
    pos = np.array(markup["controlPoints"][0]["position"])
    expected = t.entry_ct * (np.array([-1, -1, 1]) if system == "RAS" else 1)
    np.testing.assert_allclose(pos, expected)
    back = load_markups(path)[0]
    np.testing.assert_allclose(back.entry_ct, t.entry_ct)
    np.testing.assert_allclose(back.target_ct, t.target_ct)
    assert back.screw == t.screw


def test_slicer_file_that_breaks_the_schema(tmp_path):
    (tmp_path / "bad.mrk.json").write_text(json.dumps({"markups": [{"type": "Line"}]}))
    with pytest.raises(InputError, match="Slicer markups"):
        load_markups(tmp_path / "bad.mrk.json")


def test_plan_command_auto_and_manual(phantom_dir, tmp_path, capsys):
    out, _ = phantom_dir
    assert (
        main(
            [
                "plan",
                "--mesh",
                str(out / "L2_outer.stl"),
                "--auto",
                "--out",
                str(tmp_path / "a.json"),
                "--slicer",
                str(tmp_path / "a.mrk.json"),
            ]
        )
        == 0
    )
    assert "grade A" in capsys.readouterr().out
    assert len(load_plan(tmp_path / "a.json")) == 2
    manual = [
        "plan",
        "--mesh",
        str(out / "L2_outer.stl"),
        "--entry=10,20,30",
        "--target",
        "10,-5,30",
        "--out",
        str(tmp_path / "m.json"),
    ]
    capsys.readouterr()
    # A manual trajectory that leaves the bone is not written, unless asked for.
    assert main(manual) == 2 and not (tmp_path / "m.json").exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "leaves the bone" in err[0] and "--allow-breach" in err[0]
    assert main([*manual, "--allow-breach"]) == 0
    assert (
        main(
            [
                "plan",
                "--mesh",
                str(out / "L2_outer.stl"),
                "--entry",
                "1,2,3",
                "--out",
                str(tmp_path / "x.json"),
            ]
        )
        == 2
    )
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_slicer_point_list_round_trip_to_lps(tmp_path, system):
    from navigation.formats.points import read_points
    from navigation.formats.slicer import save_point_markups

    points = {"F1": np.array([10.0, -20.0, 30.0]), "F2": np.array([-1.5, 2.5, -3.5])}
    path = save_point_markups(points, tmp_path / "f.mrk.json", system)
    doc = json.loads(path.read_text())
    jsonschema.validate(doc, json.loads(SCHEMA.read_text()))
    stored = np.array(doc["markups"][0]["controlPoints"][0]["position"])
    np.testing.assert_allclose(
        stored, points["F1"] * (np.array([-1, -1, 1]) if system == "RAS" else 1)
    )
    back = read_points(path)  # register's --fixed reads it through the points reader
    assert list(back) == ["F1", "F2"]
    for name, p in points.items():
        np.testing.assert_allclose(back[name], p)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda m: m["controlPoints"][1].update(positionStatus="undefined"), "positionStatus"),
        (lambda m: m["controlPoints"][1].update(label="F1"), "unique point names"),
        (lambda m: m["controlPoints"][0].update(label=" "), "label"),
        (lambda m: m.update(coordinateUnits="um"), "coordinateUnits"),
        (lambda m: m.update(type="Line"), "point list"),
    ],
)
def test_slicer_point_list_bad_inputs(tmp_path, change, message):
    from navigation.formats.points import read_points
    from navigation.formats.slicer import save_point_markups

    path = save_point_markups({"F1": np.zeros(3), "F2": np.ones(3)}, tmp_path / "f.mrk.json")
    doc = json.loads(path.read_text())
    change(doc["markups"][0])
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=message):
        read_points(path)
