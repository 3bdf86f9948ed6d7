"""Planning and grading on real vertebrae: the vertebra's own frame, 3D pedicle corridors,
grading past the full-entry station, the catalogue as data, label maps and orientation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from anatomy_helpers import HUMAN_LEVELS, human, human_path, write_label_map
from benchmarks.bench_planning import moved_copy
from common.errors import InputError
from navigation.formats.catalogue import load_catalogue
from navigation.formats.mesh import load_mesh
from navigation.planning.autoplan import PlanSettings, plan_vertebra, plan_vertebra_full
from navigation.planning.labelmap import LABEL_SCHEMES, label_surface, resolve_label
from navigation.planning.margins import BreachContext, screw_margins
from navigation.planning.raycast import raycasting_scene
from navigation.planning.vertebra_frame import OrientationError
from navigation.screws import Catalogue
from workflow.cli import main


@pytest.fixture(scope="module")
def human_plans():
    return {lvl: plan_vertebra_full(human(lvl), lvl) for lvl in HUMAN_LEVELS}


def test_human_vertebrae_get_grade_a_screws_that_converge(human_plans):
    catalogue = load_catalogue()
    for plan in human_plans.values():
        assert [t.info["side"] for t in plan.trajectories] == ["left", "right"]
        for t in plan.trajectories:
            m = t.info["margins"]
            assert m["grade"] == "A", (t.name, m)
            assert m["margin_mm"] >= 1.0 - 1e-6  # the default required margin, mm
            assert not t.info["warnings"]
            assert t.screw.diameter_mm in catalogue.diameters_mm
            assert t.screw.length_mm in catalogue.lengths_mm
            # Human lumbar screws: 4.5-8.5 mm x 40-55 mm (docs/design.md section 8, anatomy README).
            assert 4.5 <= t.screw.diameter_mm <= 8.5 and 40.0 <= t.screw.length_mm <= 55.0
            assert 0.0 < t.info["medial_angle_deg"] < 35.0, t.name  # converging, not lateral
            assert abs(t.info["sagittal_angle_deg"]) <= 4.0  # along the superior endplate
            # Length about 80 % of the path to the anterior cortex, never through it.
            path = t.info["path_to_anterior_cortex_mm"]
            assert t.screw.length_mm <= 0.8 * path + 1e-6
            assert t.screw.length_mm > 0.8 * path - 5.0 - 1e-6
    # Published lumbar morphometry: the medial angle grows from L2 to L5.
    mean = {
        k: np.mean([t.info["medial_angle_deg"] for t in p.trajectories])
        for k, p in human_plans.items()
    }
    # Diameter first: L5's 8.5 mm screws (the catalogue's largest) are centred among the
    # lines that take them, 10-13 deg here (the published 30 deg, 15-40, is a cadaver mean's
    # pedicle axis): still more convergent than L2, and the plan's notes say it is outside the
    # published range (issue 36).
    assert mean["L5"] > mean["L2"] + 1.0
    for t in human_plans["L5"].trajectories:
        if t.info["medial_angle_deg"] < 15.0:
            assert any("outside the published range" in n for n in t.info["notes"]), t.name


def test_frame_of_a_lordotic_vertebra_follows_its_endplate(human_plans):
    # L5 sits tilted ~22 deg in the mean standing spine; L2 nearly level.
    tilt = {k: np.degrees(np.arccos(p.frame.axes_ct()[2][2])) for k, p in human_plans.items()}
    assert tilt["L2"] < 5.0 and 15.0 < tilt["L5"] < 30.0
    for p in human_plans.values():
        x, y, z = p.frame.axes_ct()
        np.testing.assert_allclose(np.cross(y, z), x, atol=1e-9)  # right-handed
        assert y[1] > 0.8 and x[0] > 0.9  # posterior is +y, left is +x in LPS
        assert p.frame.symmetry_rms_mm < 0.5


@pytest.mark.parametrize(
    ("level", "axis", "deg"), [("L2", "x", 20.0), ("L4", "z", 30.0), ("L5", "y", 30.0)]
)
def test_a_moved_human_vertebra_gets_the_same_screws(human_plans, level, axis, deg):
    """The frame is the bone's to 0.003 deg (tests/test_vertebra_frame.py) and the distance
    grid keeps to its lattice, so a moved copy gets the same plan: the same screws, entries
    and axes. With the frame fitted in the canal axis's frame (0.1-0.6 deg off between
    copies) 15 of 90 screws changed size, one by two steps (L2 right 7.0 -> 6.5 x 40)."""
    moved, T = moved_copy(human(level), axis, deg)
    base = human_plans[level].trajectories
    for a, b in zip(base, plan_vertebra(moved, level), strict=True):
        assert a.screw == b.screw, (a.name, a.screw, b.screw)
        assert np.linalg.norm(T[:3, :3] @ a.entry_ct + T[:3, 3] - b.entry_ct) < 0.1  # mm
        cos = np.clip((T[:3, :3] @ a.direction) @ b.direction, -1.0, 1.0)
        assert np.degrees(np.arccos(cos)) < 0.1


@pytest.fixture(scope="module")
def phantom_l4(phantom_dir):
    """The phantom's L4 and its plan, planned once for the moves below."""
    mesh = load_mesh(phantom_dir[0] / "L4_outer.stl")
    return mesh, plan_vertebra(mesh, "L4")


@pytest.mark.parametrize(("axis", "deg"), [("x", 30.0), ("y", 20.0), ("z", 30.0)])
def test_a_moved_copy_gets_the_same_screws(phantom_l4, axis, deg):
    mesh, base = phantom_l4
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    T[:3, 3] = [500.0, 250.0, -400.0]
    moved = mesh.copy()
    moved.apply_transform(T)
    for a, b in zip(base, plan_vertebra(moved, "L4"), strict=True):
        entry = T[:3, :3] @ a.entry_ct + T[:3, 3]
        assert np.linalg.norm(entry - b.entry_ct) < 2.0  # mm
        angle = np.degrees(np.arccos(np.clip((T[:3, :3] @ a.direction) @ b.direction, -1, 1)))
        assert angle < 3.0
        assert a.screw == b.screw


def test_orientation_contradicting_lps_is_refused(tmp_path, capsys):
    ras = human("L3")
    ras.apply_transform(np.diag([-1.0, -1.0, 1.0, 1.0]))  # RAS: a proper rotation
    ras.export(tmp_path / "ras.stl")
    out = tmp_path / "plan.json"
    assert main(["plan", "--mesh", str(tmp_path / "ras.stl"), "--auto", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "orientation" in err and "--frame ras" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    # Read as RAS, it is planned, and written in LPS: the same screws as the LPS mesh.
    assert (
        main(
            [
                "plan",
                "--mesh",
                str(tmp_path / "ras.stl"),
                "--frame",
                "ras",
                "--auto",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    lps_plan = {t.info["side"]: t for t in plan_vertebra(human("L3"), "L3")}
    for item in json.loads(out.read_text())["trajectories"]:
        ref = lps_plan[item["info"]["side"]]
        assert np.linalg.norm(np.array(item["entry_mm"]) - ref.entry_ct) < 0.5
    # Upside down (turned 180 deg about y): the pedicles sit in the body's caudal half.
    flipped = human("L3")
    flipped.apply_transform(np.diag([-1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(OrientationError, match="caudal half"):
        plan_vertebra(flipped, "L3")


def test_mirrored_metres_and_open_meshes_are_refused(tmp_path, capsys):
    mirrored = human("L2")
    mirrored.vertices[:, 0] *= -1.0  # one axis negated, faces not rewound: inside out
    mirrored.export(tmp_path / "mirrored.stl")
    metres = human("L2")
    metres.apply_scale(0.001)
    metres.export(tmp_path / "metres.stl")
    holed = human("L2")
    holed.update_faces(np.arange(len(holed.faces)) > 10)
    holed.export(tmp_path / "open.stl")
    for name, words in (("mirrored", "inside out"), ("metres", "metres"), ("open", "watertight")):
        out = tmp_path / f"{name}.json"
        assert (
            main(["plan", "--mesh", str(tmp_path / f"{name}.stl"), "--auto", "--out", str(out)])
            == 2
        )
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1
        assert not out.exists()


def test_two_vertebrae_in_one_mesh_are_refused_and_noise_islands_left_out(tmp_path, capsys):
    """A mesh of L3 and L4 (a segmentation exported whole) is refused, not planned on one of
    them; a speck of segmentation noise beside L3 is left out and the plan is L3's own."""
    two = trimesh.util.concatenate([human("L3"), human("L4")])
    two.export(tmp_path / "L3L4.stl")
    speck = trimesh.creation.icosphere(subdivisions=2, radius=2.0)
    speck.apply_translation(human("L3").centroid + [0.0, 0.0, 40.0])
    trimesh.util.concatenate([human("L3"), speck]).export(tmp_path / "L3_speck.stl")
    out = tmp_path / "two.json"
    assert main(["plan", "--mesh", str(tmp_path / "L3L4.stl"), "--auto", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bodies: expected one vertebra" in err and "2 separate bodies" in err
    assert not out.exists()
    plans = {}
    for name, path in (("clean", human_path("L3")), ("speck", tmp_path / "L3_speck.stl")):
        out = tmp_path / f"{name}.json"
        assert main(["plan", "--mesh", str(path), "--auto", "--out", str(out)]) == 0
        plans[name] = json.loads(out.read_text())["trajectories"]
    assert "note: 1 island under 5%" in capsys.readouterr().out
    for a, b in zip(plans["clean"], plans["speck"], strict=True):
        assert a["entry_mm"] == b["entry_mm"] and a["target_mm"] == b["target_mm"]
        assert a["screw"] == b["screw"]


def test_entry_zone_is_not_a_breach_and_breaches_are_located():
    # Bone: a cylinder r 15 mm along y from -30 to 30; the screw enters the end cap at 60 deg.
    bone = trimesh.creation.cylinder(radius=15.0, height=60.0, sections=128)
    bone.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    scene = raycasting_scene(bone)
    d = np.array([np.sin(np.radians(60.0)), -np.cos(np.radians(60.0)), 0.0])
    entry = np.array([0.0, 30.0, 0.0])
    m = screw_margins(scene, entry, d, 12.0, 4.0)
    # The rim is outside for the first 2 tan(60) = 3.5 mm: the entry, not a breach.
    assert m.grade == "A" and m.breach_mm == 0.0
    assert m.full_entry_mm == pytest.approx(2.0 * np.tan(np.radians(60.0)), abs=0.6)
    # Longer, it leaves through the side wall: lateral (away from the midline x = 0).
    context = BreachContext(np.eye(3), np.zeros(3), body_back_y_mm=0.0)
    long = screw_margins(scene, entry, d, 20.0, 4.0, context=context)
    assert long.grade in "BC" and long.direction == "lateral" and long.segment == "pedicle"
    # The tip rim's outer point: 20 sin 60 along x plus 2 cos 60 across the screw, mm.
    expected = 20 * np.sin(np.radians(60.0)) + 2.0 * np.cos(np.radians(60.0)) - 15.0
    assert long.breach_mm == pytest.approx(expected, abs=0.1)
    # Straight down the axis, too long: through the far cap, at the tip (anterior, body).
    tip = screw_margins(scene, entry, np.array([0.0, -1.0, 0.0]), 62.0, 4.0, context=context)
    assert tip.direction == "anterior" and tip.segment == "body"
    assert tip.breach_mm == pytest.approx(2.0, abs=0.3) and tip.grade == "C"


def test_catalogue_is_data_and_can_be_replaced(phantom_dir, tmp_path, capsys):
    shipped = load_catalogue()
    assert shipped.diameters_mm[0] == 3.5 and shipped.diameters_mm[-1] == 8.5
    assert shipped.lengths_mm[0] == 20.0 and shipped.lengths_mm[-1] == 60.0
    out, _ = phantom_dir
    only = tmp_path / "cat.json"
    only.write_text(
        json.dumps({"format": "screw-catalogue/1", "diameters_mm": [4.0], "lengths_mm": [25]})
    )
    plan = tmp_path / "p.json"
    args = ["plan", "--mesh", str(out / "L3_outer.stl"), "--auto", "--out", str(plan)]
    assert main([*args, "--catalogue", str(only)]) == 0
    for t in json.loads(plan.read_text())["trajectories"]:
        assert t["screw"] == {"diameter_mm": 4.0, "length_mm": 25.0}
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps({"format": "screw-catalogue/1", "diameters_mm": [6, 5], "lengths_mm": [30]})
    )
    plan.unlink()
    assert main([*args, "--catalogue", str(bad)]) == 2
    assert "diameters_mm" in capsys.readouterr().err and not plan.exists()
    settings = PlanSettings(catalogue=Catalogue((5.0,), (30.0,)))
    assert {
        t.screw.name for t in plan_vertebra(load_mesh(out / "L3_outer.stl"), "L3", None, settings)
    } == {"5.0 x 30 mm"}


def test_no_safe_corridor_is_refused_naming_the_best_screw(phantom_dir, tmp_path, capsys):
    out, _ = phantom_dir
    plan = tmp_path / "p.json"
    args = [
        "plan",
        "--mesh",
        str(out / "L2_outer.stl"),
        "--auto",
        "--margin-mm",
        "3",
        "--out",
        str(plan),
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "no safe corridor" in err and "3.5 x" in err and "grade" in err  # the smallest
    assert not plan.exists()


@pytest.mark.parametrize("style", ["ras", "lps"])
def test_label_maps_plan_like_the_mesh(phantom_dir, tmp_path, capsys, style):
    out, _ = phantom_dir
    mesh = load_mesh(out / "L3_outer.stl")
    seg, ct = tmp_path / "seg.nii.gz", tmp_path / "ct.nii.gz"
    write_label_map([(mesh, 22)], seg, voxel=0.7, style=style, ct_path=ct)
    surface = label_surface(seg, "L3")  # VerSe: L3 is 22
    assert surface.label == 22 and surface.name == "L3"
    np.testing.assert_allclose(surface.mesh.bounds, mesh.bounds, atol=1.0)  # mm, LPS
    plan = tmp_path / "p.json"
    assert (
        main(
            [
                "plan",
                "--seg",
                str(seg),
                "--label",
                "22",
                "--ct",
                str(ct),
                "--auto",
                "--out",
                str(plan),
            ]
        )
        == 0
    )
    ref = {t.info["side"]: t for t in plan_vertebra(mesh, "L3")}
    for item in json.loads(plan.read_text())["trajectories"]:
        r = ref[item["info"]["side"]]
        assert np.linalg.norm(np.array(item["entry_mm"]) - r.entry_ct) < 1.5
        d = np.array(item["target_mm"]) - np.array(item["entry_mm"])
        assert np.degrees(np.arccos(d @ r.direction / np.linalg.norm(d))) < 4.0
        assert item["info"]["wall_hu_mean"] > 300.0  # the screw's wall is in bone (700 HU)


def test_a_ct_that_is_not_the_label_maps_is_refused(phantom_dir, tmp_path, capsys):
    """Issue 19: a CT that does not cover the label map (or shows air where the plan puts
    bone) was reported as -1000 HU wall values with exit 0."""
    import nibabel as nib

    out, _ = phantom_dir
    mesh = load_mesh(out / "L3_outer.stl")
    seg, ct = tmp_path / "seg.nii.gz", tmp_path / "ct.nii.gz"
    A = write_label_map([(mesh, 22)], seg, voxel=1.0, ct_path=ct)
    hu = np.asanyarray(nib.load(str(ct)).dataobj)
    plan = tmp_path / "p.json"
    base = ["plan", "--seg", str(seg), "--label", "L3", "--auto", "--out", str(plan)]
    cases = {
        "air.nii.gz": (np.full_like(hu, -1000.0), A, "air or soft tissue"),
        "half.nii.gz": (hu[: hu.shape[0] // 2], A, "outside the CT"),
    }
    for name, (values, affine, words) in cases.items():
        nib.save(nib.Nifti1Image(values, affine), str(tmp_path / name))
        capsys.readouterr()
        assert main([*base, "--ct", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0] and not plan.exists()
    assert main([*base, "--ct", str(ct)]) == 0  # the matching CT


def test_label_map_bad_inputs(phantom_dir, tmp_path, capsys):
    out, _ = phantom_dir
    mesh = load_mesh(out / "L3_outer.stl")
    seg = tmp_path / "seg.nii.gz"
    write_label_map([(mesh, 22)], seg, voxel=1.0)
    plan = tmp_path / "p.json"
    base = ["plan", "--seg", str(seg), "--auto", "--out", str(plan)]
    cases = [
        (["--label", "L4"], "no voxels"),  # VerSe L4 = 23: not in this map
        (["--label", "99"], "no voxels"),
        (["--label", "L3", "--label-scheme", "totalsegmentator"], "29 (L3)"),
        (["--label", "lumbar"], "level name"),
    ]
    for extra, words in cases:
        assert main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1 and not plan.exists()
    no_affine = tmp_path / "raw.nii.gz"
    write_label_map([(mesh, 22)], no_affine, voxel=1.0, with_affine=False)
    assert (
        main(["plan", "--seg", str(no_affine), "--label", "22", "--auto", "--out", str(plan)]) == 2
    )
    assert "affine" in capsys.readouterr().err and not plan.exists()
    assert resolve_label("L1", "totalsegmentator") == (31, "L1")
    assert LABEL_SCHEMES["verse"]["L5"] == 24 and LABEL_SCHEMES["verse"]["T12"] == 19
    with pytest.raises(InputError, match="affine"):
        label_surface(no_affine, "22")


def test_section_figures_are_written(tmp_path):
    plan, figs = tmp_path / "p.json", tmp_path / "figs"
    assert (
        main(
            [
                "plan",
                "--mesh",
                str(human_path("L4")),
                "--auto",
                "--out",
                str(plan),
                "--figures",
                str(figs),
            ]
        )
        == 0
    )
    names = sorted(p.name for p in figs.iterdir() if p.name != ".spine-nav-output.json")
    assert (figs / ".spine-nav-output.json").is_file()  # the marker: plan wrote this folder
    assert names == [
        f"human_mean_L4_{s}_{v}.png" for s in ("left", "right") for v in ("axial", "sagittal")
    ]
    for p in figs.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def test_section_pictures_are_in_radiological_orientation():
    """Axial: the patient's left on the image's right, anterior up; sagittal: anterior on the
    image's left, superior up; both in the section's plane, for a vertebra turned in the CT."""
    from scipy.spatial.transform import Rotation

    from navigation.planning.plan_figures import _display_axes, section_planes
    from navigation.screws import Screw, Trajectory

    axes_ct = Rotation.from_euler("xyz", [12.0, -8.0, 25.0], degrees=True).as_matrix().T
    left, posterior, superior = axes_ct
    direction = -posterior + 0.25 * -left  # a left screw converging, anterior
    entry = np.array([20.0, 40.0, 5.0])
    tip = entry + 45.0 * direction / np.linalg.norm(direction)
    t = Trajectory("L4 left", entry, tip, Screw(6.5, 45.0))
    for view, (along, across) in section_planes(t, axes_ct).items():
        normal = np.cross(along, across)
        h, v, text = _display_axes(view, normal, axes_ct)
        assert abs(h @ normal) < 1e-9 and abs(v @ normal) < 1e-9 and abs(h @ v) < 1e-9
        if view == "axial":
            assert h @ left > 0.9 and v @ posterior < -0.9 and "left on the right" in text
        else:
            assert h @ posterior > 0.9 and v @ superior > 0.9 and "anterior on the left" in text
