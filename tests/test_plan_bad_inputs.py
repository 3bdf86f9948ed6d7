"""The bad inputs issue 36 names for the planner: a pedicle too thin on one side, a mislabelled
level (L5 called L4), a catalogue with a misspelt field, a small human body (not a pig's)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from anatomy_helpers import human, write_label_map
from common.errors import InputError
from navigation.formats.catalogue import load_catalogue
from navigation.formats.mesh import load_mesh
from navigation.planning.labelmap import LABEL_SCHEMES
from navigation.planning.plan_checks import porcine_body
from navigation.planning.spine_labels import LevelLabel, review_levels
from navigation.planning.vertebra_frame import find_frame
from workflow.cli import main

TS = LABEL_SCHEMES["totalsegmentator"]


def _catalogue(tmp_path, **extra):
    path = tmp_path / "catalogue.json"
    data = {"format": "screw-catalogue/1", "diameters_mm": [5.0, 6.0], "lengths_mm": [35, 40]}
    path.write_text(json.dumps(data | extra))
    return path


def test_a_misspelt_catalogue_field_or_region_is_refused_naming_the_file(tmp_path):
    """A misspelt ``min_length_mm`` (or one of its regions) would be ignored and the planner's
    default minima used without a word: refused, naming the file and the field."""
    good = load_catalogue(_catalogue(tmp_path, min_length_mm={"lumbar": 40}, source="a set"))
    assert good.min_length_mm == {"lumbar": 40.0}
    for extra, field in (
        ({"min_lengths_mm": {"lumbar": 40}}, "min_lengths_mm"),
        ({"min_length_mm": {"lumber": 40}}, "min_length_mm.lumber"),
    ):
        path = _catalogue(tmp_path, **extra)
        with pytest.raises(InputError) as err:
            load_catalogue(path)
        assert err.value.source == str(path) and err.value.field == field, str(err.value)


def test_the_command_refuses_a_misspelt_catalogue_in_one_line(tmp_path, capsys):
    path = _catalogue(tmp_path, min_length_mm={"lumber": 40})
    mesh, out = tmp_path / "L3.stl", tmp_path / "plan.json"
    human("L3").export(mesh)
    args = ["plan", "--mesh", str(mesh), "--auto", "--name", "L3", "--catalogue", str(path)]
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and "lumber" in err
    assert not out.exists()


def _one_thin_side(path, thin: float, wide: float):
    """The phantom model's vertebra (a pig's proportions, thoracic-sized pedicles) with a left
    pedicle ``thin`` mm and a right one ``wide`` mm wide."""
    from phantoms.vertebra import mesh_vertebra, nominal_dims

    d = replace(
        nominal_dims("L1"),
        pedicle_width=0.5 * (thin + wide),
        pedicle_asymmetry_mm=wide - thin,  # right minus left
        pedicle_height=12.0,
        pedicle_medial_deg=6.0,
    )
    mesh_vertebra(d, 0.5).outer.export(path)
    return path


def test_a_pedicle_too_thin_on_one_side_is_refused_and_the_other_planned(tmp_path, capsys):
    """A 3.5 mm left pedicle takes no catalogue screw with the 1.0 mm margin: that side is
    refused in the plan (``refused`` and the notes, naming the best screw it found and why);
    the 6 mm right pedicle is planned and written (exit 0)."""
    mesh, out = _one_thin_side(tmp_path / "T11.stl", 3.5, 6.0), tmp_path / "plan.json"
    assert main(["plan", "--mesh", str(mesh), "--auto", "--name", "T11", "--out", str(out)]) == 0
    plan = json.loads(out.read_text())
    assert [t["name"] for t in plan["trajectories"]] == ["T11 right"]
    right = plan["trajectories"][0]
    assert right["info"]["margins"]["grade"] == "A"
    assert right["info"]["margins"]["margin_mm"] >= 1.0 - 1e-6
    assert list(plan["refused"]) == ["T11 left"]
    why = plan["refused"]["T11 left"]
    assert "the best" in why and " x " in why and "mm" in why, why  # names the best screw
    assert any(n.startswith("T11 left refused") for n in plan["notes"])
    assert "note: T11 left refused" in capsys.readouterr().out


def test_a_vertebra_too_thin_on_both_sides_writes_nothing(tmp_path, capsys):
    mesh, out = _one_thin_side(tmp_path / "T8.stl", 3.5, 3.5), tmp_path / "plan.json"
    assert main(["plan", "--mesh", str(mesh), "--auto", "--name", "T8", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "T8 left" in err and "T8 right" in err
    assert not out.exists()


def _label(name: str, top: float, height: float = 28.0) -> LevelLabel:
    """A level's label as measure_levels reports it: a column of voxels from ``top`` down."""
    z = np.linspace(top - height, top, 60)
    points = np.column_stack([np.zeros_like(z), np.full_like(z, 10.0), z])
    c = points.mean(axis=0)
    return LevelLabel(name, TS.get(name, 0), 60000, 48000.0, c, points, ((60000, c),))


def test_a_lumbar_level_directly_above_the_sacrum_must_be_l5():
    """Counted up from the sacrum: the vertebra one disc above S1 is L5 (or L6); a map that
    calls it L4 numbers every level above one too high and is refused (one line, naming the
    map, the level and the sacrum). L5 there is planned; a real gap (a vertebra missing from
    the map between L4 and S1) is not this error."""
    spacing = 34.0

    def spine(names, sacrum_top):
        levels = [_label(n, -spacing * k) for k, n in enumerate(names)]
        return [*levels, _label("S1", sacrum_top, 45.0)]

    shifted = spine(["L1", "L2", "L3", "L4"], -spacing * 3 - 28.0 - 8.0)
    with pytest.raises(InputError, match="directly above the sacrum") as err:
        review_levels(shifted, "seg.nii.gz")
    assert err.value.source == "seg.nii.gz" and "L4 lies one disc above S1" in str(err.value)
    right = spine(["L2", "L3", "L4", "L5"], -spacing * 3 - 28.0 - 8.0)
    assert review_levels(right, "seg.nii.gz").planned[:4] == ["L2", "L3", "L4", "L5"]
    gap = spine(["L1", "L2", "L3", "L4"], -spacing * 4 - 28.0 - 8.0)  # L5 not labelled
    assert "L5" in " ".join(review_levels(gap, "seg.nii.gz").notes)


def _sacrum_below(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A block where the sacrum's top lies: 3 mm below the vertebra's lowest point, under its
    body (the L5's inferior facets reach down beside the sacrum's superior ones; a stand-in:
    only its label and place are read)."""
    lo, hi = mesh.bounds
    block = trimesh.creation.box((45.0, 35.0, 40.0))
    centre = [0.5 * (lo[0] + hi[0]), lo[1] + 20.0, lo[2] - 3.0 - 20.0]
    block.apply_translation(centre)
    return block


def test_the_command_refuses_a_map_whose_l5_is_labelled_l4(tmp_path, capsys):
    """The shared L3, L4 and L5 labelled L2, L3 and L4 above a sacrum: one line, exit 2,
    nothing written (with the true labels the map is planned: test_spine_labels)."""
    meshes = [(human(real), TS[named]) for real, named in (("L3", "L2"), ("L4", "L3"))]
    l5 = human("L5")
    meshes += [(l5, TS["L4"]), (_sacrum_below(l5), TS["S1"])]
    seg, out = tmp_path / "seg.nii.gz", tmp_path / "plan.json"
    write_label_map(meshes, seg, voxel=1.0)
    args = ["plan", "--seg", str(seg), "--label-scheme", "totalsegmentator", "--levels"]
    assert main([*args, "L2-L4", "--auto", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(seg) in err, err
    assert "L4 lies one disc above S1" in err and not out.exists()


def test_a_small_human_body_is_not_a_pigs(tmp_path):
    """The porcine level minimum applies to a body taller than deep: the shared human L2-L5
    (height / depth 0.73-0.76) are human, so is a copy of L3 scaled to a child's 60 %
    (a body 23 mm deep: small, but a human's proportions); that copy stretched 1.6x in
    height (taller than deep, as a pig's) is classed porcine."""
    for level in ("L2", "L3", "L4", "L5"):
        assert not porcine_body(find_frame(human(level))), level
    mesh = human("L3")
    small = mesh.copy()
    small.apply_scale(0.6)
    small.export(tmp_path / "small.stl")
    assert not porcine_body(find_frame(load_mesh(tmp_path / "small.stl")))
    tall = small.copy()
    centre = small.bounds.mean(axis=0)
    T = np.diag([1.0, 1.0, 1.6, 1.0])
    T[:3, 3] = centre - T[:3, :3] @ centre
    tall.apply_transform(T)
    tall.export(tmp_path / "tall.stl")
    assert porcine_body(find_frame(load_mesh(tmp_path / "tall.stl")))
