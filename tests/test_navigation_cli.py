"""``spine-nav register`` and ``spine-nav guide`` on files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.errors import InputError
from guide_helpers import guide_inputs, planned_scene
from navigation.formats.points import read_points, write_points
from navigation.formats.tracked import write_tracked
from robot.transforms import invert_transform, pose_to_matrix, transform_points
from workflow.cli import main


def localised(fixed: dict, T_ref_ct: np.ndarray, sigma: float, rng) -> dict:
    """The fiducials as a tracked pointer finds them in ref: mapped, with noise (mm)."""
    return {
        n: transform_points(T_ref_ct, p[None])[0] + rng.normal(0, sigma, 3)
        for n, p in fixed.items()
    }


def test_register_command_with_plan_targets(phantom_dir, tmp_path, capsys):
    out, truth = phantom_dir
    assert (
        main(
            [
                "plan",
                "--mesh",
                str(out / "L3_outer.stl"),
                "--auto",
                "--out",
                str(tmp_path / "plan.json"),
            ]
        )
        == 0
    )
    fixed = read_points(out / "fiducials_ct.csv")
    T_ref_ct = invert_transform(np.array(truth["ref"]["T_ct_ref"]))
    moving = localised(fixed, T_ref_ct, 0.15, np.random.default_rng(1))
    write_points(tmp_path / "ref.csv", moving)
    capsys.readouterr()
    code = main(
        [
            "register",
            "--fixed",
            str(out / "fiducials_ct.csv"),
            "--moving",
            str(tmp_path / "ref.csv"),
            "--targets",
            str(tmp_path / "plan.json"),
            "--fle-mm",
            "0.25",
            "--out",
            str(tmp_path / "reg.json"),
        ]
    )
    text = capsys.readouterr().out
    assert code == 0 and "FRE" in text and "predicted TRE at L3 left entry" in text
    reg = json.loads((tmp_path / "reg.json").read_text())
    assert reg["format"] == "registration/1"
    assert set(reg) >= {"T_moving_fixed", "fre_mm", "fiducials", "targets"}
    assert len(reg["targets"]) == 4 and all(t["predicted_tre_mm"] < 0.5 for t in reg["targets"])
    T = np.array(reg["T_moving_fixed"])
    assert np.linalg.norm(T[:3, 3] - T_ref_ct[:3, 3]) < 1.0
    # Unmatched names: one line, non-zero, nothing written.
    write_points(tmp_path / "short.csv", dict(list(moving.items())[:-1]))
    code = main(
        [
            "register",
            "--fixed",
            str(out / "fiducials_ct.csv"),
            "--moving",
            str(tmp_path / "short.csv"),
            "--out",
            str(tmp_path / "reg2.json"),
        ]
    )
    assert code == 2 and "unmatched" in capsys.readouterr().err
    assert not (tmp_path / "reg2.json").exists()


def test_guide_command_commands_measures_and_corrects(phantom_dir, robot, tmp_path, capsys):
    out, _ = phantom_dir
    T_ref_ct = pose_to_matrix(np.array([0, -30, -120, 0.05, -0.1, 0.2]))
    scene = planned_scene(out, robot, tmp_path, T_ref_ct)
    rng = np.random.default_rng(0)
    base = guide_inputs(scene, robot, tmp_path, rng)
    (tmp_path / "reg.json").write_text(
        json.dumps({"format": "registration/1", "T_moving_fixed": T_ref_ct.tolist()})
    )
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "cmd.json")]) == 0
    cmd = json.loads((tmp_path / "cmd.json").read_text())
    assert len(cmd["legs_mm"]) == 6 and cmd["min_margin"] > 0
    after = scene.tracked(np.array(cmd["legs_mm"]), rng)
    write_tracked(tmp_path / "after.json", after.T_tracker_ref, after.T_tracker_robot_marker)
    assert (
        main([*base, "--after", str(tmp_path / "after.json"), "--out", str(tmp_path / "cmd2.json")])
        == 0
    )
    cmd2 = json.loads((tmp_path / "cmd2.json").read_text())
    # What the controller reads: the file through its reader, the legs as numbers.
    from workflow.formats import read_robot_command

    read = read_robot_command(tmp_path / "cmd2.json")
    np.testing.assert_array_equal(read["legs_mm"], cmd2["legs_mm"])
    assert read["correction_legs_mm"].shape == (6,)
    broken = dict(cmd2, legs_mm=cmd2["legs_mm"][:5])
    (tmp_path / "broken.json").write_text(json.dumps(broken))
    with pytest.raises(InputError, match="legs_mm: expected an array of shape \\[6\\]"):
        read_robot_command(tmp_path / "broken.json")
    a = cmd2["alignment_after_move"]
    assert 0.0 < a["entry_error_mm"] < 3.0 and a["angle_error_deg"] < 2.0  # nominal model
    assert len(cmd2["correction_legs_mm"]) == 6
    assert "after the move: entry error" in capsys.readouterr().out
    # A tracked pose that is not rigid is refused with the field named.
    bad = json.loads((tmp_path / "now.json").read_text())
    bad["T_tracker_ref"][0][0] = 2.0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    base[base.index(str(tmp_path / "now.json"))] = str(tmp_path / "bad.json")
    assert main([*base, "--out", str(tmp_path / "cmd3.json")]) == 2
    assert "T_tracker_ref: expected a rigid transform" in capsys.readouterr().err
    # Metres: the pose is rigid, but no marker sits 1.3 mm from the tracker.
    bad = json.loads((tmp_path / "now.json").read_text())
    T = np.array(bad["T_tracker_robot_marker"])
    T[:3, 3] /= 1000.0
    bad["T_tracker_robot_marker"] = T.tolist()
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert main([*base, "--out", str(tmp_path / "cmd3.json")]) == 2
    err = capsys.readouterr().err
    assert "T_tracker_robot_marker: expected a marker 20-10000 mm from the tracker" in err
    assert "(metres?)" in err and not (tmp_path / "cmd3.json").exists()


def test_point_files_with_bad_cells_or_duplicates(tmp_path):
    import pytest

    from common.errors import InputError

    (tmp_path / "a.csv").write_text("name,x_mm,y_mm,z_mm\nF1,1,2,3\nF2,abc,2,3\n")
    with pytest.raises(InputError, match=r"a.csv:3: x_mm: expected a number, got 'abc'"):
        read_points(tmp_path / "a.csv")
    (tmp_path / "b.csv").write_text("name,x_mm,y_mm,z_mm\nF1,1,2,3\nF1,4,5,6\n")
    with pytest.raises(InputError, match="unique point names"):
        read_points(tmp_path / "b.csv")
    (tmp_path / "c.csv").write_text("label,x,y,z\n")
    with pytest.raises(InputError, match="no column 'name'"):
        read_points(tmp_path / "c.csv")
    (tmp_path / "d.csv").write_text("name,x_mm,y_mm,z_mm\nF1,1,2,3\n ,4,5,6\n")
    with pytest.raises(InputError, match=r"d.csv:3: name: expected a point name"):
        read_points(tmp_path / "d.csv")


def test_register_with_surface_refinement(phantom_dir, tmp_path, capsys):
    import trimesh

    out, truth = phantom_dir
    fixed = read_points(out / "fiducials_ct.csv")
    T_ref_ct = invert_transform(np.array(truth["ref"]["T_ct_ref"]))
    rng = np.random.default_rng(2)
    moving = localised(fixed, T_ref_ct, 0.3, rng)
    write_points(tmp_path / "ref.csv", moving)
    mesh = trimesh.load(out / "L3_outer.stl")
    surface = mesh.sample(300, seed=3)
    surface = surface[surface[:, 1] > np.percentile(surface[:, 1], 50)]
    write_points(
        tmp_path / "surface.csv",
        {
            f"S{k}": p
            for k, p in enumerate(
                transform_points(T_ref_ct, surface) + rng.normal(0, 0.1, surface.shape)
            )
        },
    )
    capsys.readouterr()
    code = main(
        [
            "register",
            "--fixed",
            str(out / "fiducials_ct.csv"),
            "--moving",
            str(tmp_path / "ref.csv"),
            "--surface",
            str(tmp_path / "surface.csv"),
            "--mesh",
            str(out / "L3_outer.stl"),
            "--check-point",
            sorted(fixed)[0],
            "--out",
            str(tmp_path / "reg.json"),
        ]
    )
    assert code == 0 and "surface refinement" in capsys.readouterr().out
    reg = json.loads((tmp_path / "reg.json").read_text())
    ref = reg["surface_refinement"]
    assert ref["applied"] and ref["icp_rmse_mm"] < 0.5
    # The check point's error is the one under the transform the file holds (the refined one).
    (cp,) = reg["check_points"]
    T = np.array(reg["T_moving_fixed"])
    mapped = transform_points(T, np.array(cp["ct_mm"])[None])[0]
    assert cp["registration_error_mm"] == pytest.approx(
        np.linalg.norm(mapped - np.array(cp["ref_mm"])), abs=1e-9
    )
    centre = mesh.centroid[None]
    err = np.linalg.norm(
        transform_points(np.array(reg["T_moving_fixed"]), centre)
        - transform_points(T_ref_ct, centre)
    )
    assert err < 0.2  # mm at the vertebra, after refinement
    assert (
        main(
            [
                "register",
                "--fixed",
                str(out / "fiducials_ct.csv"),
                "--moving",
                str(tmp_path / "ref.csv"),
                "--surface",
                str(tmp_path / "surface.csv"),
                "--out",
                str(tmp_path / "x.json"),
            ]
        )
        == 2
    )
