"""Issue 19: interlocks that cannot be talked round (navigation.interlocks and ``guide``).

Each unsafe path that used to exit 0 has a test here: a plan its own planner graded E, an
``--after`` file with a failed check, a check switched off by NaN, ``"passed": "false"``, a
tube calibration whose roll nobody measured, ``--check-measured`` ignored, the same fiducial
file given twice.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.errors import InputError, SafetyCheckError
from guide_helpers import guide_inputs, planned_scene
from navigation.formats.fields import recorded_checks
from navigation.formats.plan import load_plan
from navigation.formats.points import write_points
from navigation.interlocks import (
    RecordedCheck,
    check_calibrated,
    check_plan,
    check_recorded,
    check_reference,
    check_tube,
    check_tube_design,
    tube_roll,
)
from navigation.screws import Screw, Trajectory
from robot.transforms import make_transform, pose_to_matrix
from workflow.cli import main

T_REF_CT = pose_to_matrix(np.array([0, -30, -120, 0.05, -0.1, 0.2]))


def trajectory(grade: str = "A", margin: float = 1.2, required: float | None = None):
    info = {"margins": {"grade": grade, "margin_mm": margin, "breach_mm": 0.0}}
    if required is not None:
        info["margin_required_mm"] = required
    return Trajectory("L3 left", [20, 39, 10], [11, -5, 7], Screw(6.5, 45.0), info)


# ---- the pure functions -------------------------------------------------------------------


def test_check_plan_passes_grade_a_with_the_margin_and_refuses_the_rest():
    assert check_plan([trajectory()], 1.0)["passed"]
    with pytest.raises(SafetyCheckError, match="'L3 left' is grade E"):
        check_plan([trajectory(), trajectory("E", 0.0)], 1.0)
    for grade in ("B", "C", "D", "a", " A", None):  # only A is commanded, whatever the margin
        with pytest.raises(SafetyCheckError, match="only grade A"):
            check_plan([trajectory(), trajectory(grade, 2.0)], 1.0)
    with pytest.raises(SafetyCheckError, match=r"keeps 0.60 mm .* required 1.00 mm"):
        check_plan([trajectory("A", 0.6)], 1.0)
    # The plan's own (stricter) required margin wins over a looser one asked of guide.
    with pytest.raises(SafetyCheckError, match=r"required 1\.50 mm"):
        check_plan([trajectory("A", 1.2, required=1.5)], 1.0)
    bare = Trajectory("L3 left", [20, 39, 10], [11, -5, 7], Screw(6.5, 45.0))
    with pytest.raises(SafetyCheckError, match="records no grade"):
        check_plan([bare], 1.0)
    tampered = trajectory()
    tampered.info["margins"]["margin_mm"] = "1.2"  # a string is no margin
    with pytest.raises(SafetyCheckError, match="required"):
        check_plan([tampered], 1.0)


def test_recorded_checks_are_strict_booleans_and_any_failure_refuses():
    ok = recorded_checks({"checks": [{"name": "fit", "passed": True}]}, "f.json")
    assert ok == [RecordedCheck("fit", True, "f.json")] and check_recorded(ok)["passed"]
    assert recorded_checks({}, "f.json") == []
    for bad, field in (
        ({"checks": [{"name": "fit", "passed": "false"}]}, r"checks\[0\]\.passed"),
        ({"checks": [{"name": "fit", "passed": 0}]}, r"checks\[0\]\.passed"),
        ({"checks": [{"name": "fit"}]}, r"checks\[0\]\.passed"),
        ({"checks": [{"passed": True}]}, r"checks\[0\]\.name"),
        ({"checks": ["fit"]}, r"checks\[0\]"),
        ({"checks": {"name": "fit"}}, "checks"),
    ):
        with pytest.raises(InputError, match=field):
            recorded_checks(bad, "f.json")
    failed = [RecordedCheck("fit", True, "a.json"), RecordedCheck("tube axis fit", False, "b.json")]
    with pytest.raises(SafetyCheckError, match=r"b\.json: tube axis fit"):
        check_recorded(failed)


def test_check_reference_applies_or_says_why_not():
    recorded = {"CP": np.array([1.0, 2.0, 3.0])}
    assert check_reference({}, None) == {"checked": False}
    with pytest.raises(InputError, match="a registration without any"):
        check_reference({}, {"CP": np.zeros(3)})  # asked for, cannot be applied: an error
    with pytest.raises(SafetyCheckError, match="re-measure"):
        check_reference(recorded, None)
    with pytest.raises(InputError, match="CP"):
        check_reference(recorded, {"other": np.zeros(3)})
    moved = {"CP": np.array([1.0, 2.0, 4.5])}
    with pytest.raises(SafetyCheckError, match=r"moved 1.50 mm .* limit 1 mm"):
        check_reference(recorded, moved, 1.0)
    assert check_reference(recorded, moved, 2.0)["passed"]
    assert check_reference(recorded, moved, 1.5)["passed"]  # the limit itself passes (<=)
    # Of several check points, the one that moved most decides (and is named).
    two = {"CP": recorded["CP"], "CP2": np.array([-5.0, 0.0, 8.0])}
    for still, bumped in (("CP", "CP2"), ("CP2", "CP")):
        now = {still: two[still] + [0.0, 0.2, 0.0], bumped: two[bumped] + [0.0, 0.0, 1.5]}
        with pytest.raises(SafetyCheckError, match=rf"moved 1.50 mm .*check point {bumped},"):
            check_reference(two, now, 1.0)
        shifts = check_reference(two, now, 2.0)["shift_mm"]
        assert shifts == {still: pytest.approx(0.2), bumped: pytest.approx(1.5)}
    for limit in (float("nan"), 0.0, -1.0, float("inf")):
        with pytest.raises(InputError, match="limit"):
            check_reference(recorded, moved, limit)


def test_check_tube_refuses_beyond_the_limit_and_not_a_number():
    assert check_tube(0.3, 0.75) == {
        "checked": True, "error_mm": 0.3, "limit_mm": 0.75, "passed": True
    }  # fmt: skip
    assert check_tube(0.75, 0.75)["passed"]  # the limit itself passes
    for error in (0.9, float("nan")):
        with pytest.raises(SafetyCheckError, match="calibrate the tube again"):
            check_tube(error, 0.75)
    with pytest.raises(InputError, match="max_tool_error_mm"):
        check_tube(0.3, float("nan"))


def _about_x(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def test_tube_design_and_roll_sources():
    design = make_transform(np.eye(3), [10.0, 20.0, 30.0])
    near = make_transform(np.eye(3), [11.0, 20.0, 30.0])
    assert check_tube_design(near, design)["tip_from_design_mm"] == pytest.approx(1.0)
    far = make_transform(np.eye(3), [60.0, 20.0, 30.0])
    with pytest.raises(SafetyCheckError, match="another tool's calibration"):
        check_tube_design(far, design)
    # The axis: a tube turned 20 deg about x at the design's tip is refused, 10 deg is not.
    for angle_deg, ok in ((10.0, True), (20.0, False), (170.0, False)):
        turned = make_transform(_about_x(angle_deg), [10.0, 20.0, 30.0])
        if ok:
            got = check_tube_design(turned, design)
            assert got["axis_from_design_deg"] == pytest.approx(angle_deg, abs=1e-9)
            assert got == {"tip_from_design_mm": 0.0, "axis_from_design_deg": got[
                "axis_from_design_deg"], "passed": True}  # fmt: skip
        else:
            with pytest.raises(SafetyCheckError, match=rf"{angle_deg:.1f} deg from where"):
                check_tube_design(turned, design)
    # The limits themselves pass (<=): 15 mm and 15 deg.
    at_limit = make_transform(_about_x(15.0), [25.0, 20.0, 30.0])
    assert check_tube_design(at_limit, design, 15.0, 15.0 + 1e-9)["passed"]
    assert tube_roll(True, False, "tool.json") == "robot"
    assert tube_roll(False, True, "tool.json") == "tool design"
    with pytest.raises(SafetyCheckError, match="roll about its axis is unknown"):
        tube_roll(False, False, "tool.json")


# ---- the guide command ----------------------------------------------------------------------


@pytest.fixture
def guide_case(phantom_dir, robot, tmp_path):
    """A plan, a registration, the tracking now, the tube calibration and the robot."""
    out, _ = phantom_dir
    scene = planned_scene(out, robot, tmp_path, T_REF_CT)
    base = guide_inputs(scene, robot, tmp_path, np.random.default_rng(0))
    (tmp_path / "reg.json").write_text(
        json.dumps({"format": "registration/1", "T_moving_fixed": T_REF_CT.tolist()})
    )
    return scene, base, tmp_path


def _legs(base, folder, name="cmd.json", *extra):
    assert main([*base, *extra, "--out", str(folder / name)]) == 0
    return np.array(json.loads((folder / name).read_text())["legs_mm"])


def _refused(capsys, code, argv, needle):
    capsys.readouterr()
    assert main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0], err


def test_check_calibrated_refuses_a_nominal_robot_unless_allowed():
    assert check_calibrated({"poses": 40}, False, "r.json")["passed"]
    for block in (None, {}, "yes", []):
        with pytest.raises(SafetyCheckError, match=r"r\.json is not a calibrated.*--allow-uncal"):
            check_calibrated(block, False, "r.json")
    assert check_calibrated(None, True, "r.json") == {
        "name": "robot calibrated", "checked": False, "reason": "--allow-uncalibrated"
    }  # fmt: skip


def test_guide_refuses_an_uncalibrated_robot_file_and_writes_nothing(guide_case, capsys):
    _, base, folder = guide_case
    strict = [a for a in base if a != "--allow-uncalibrated"]
    out = folder / "cmd.json"
    _refused(capsys, 3, [*strict, "--out", str(out)], "--allow-uncalibrated")
    assert not out.exists()
    robot_file = strict[strict.index("--robot") + 1]
    data = json.loads(Path(robot_file).read_text())
    data["calibration"] = {"poses": 40, "note": "a calibration block, as calibrate writes it"}
    Path(robot_file).write_text(json.dumps(data))
    assert main([*strict, "--out", str(out)]) == 0
    record = json.loads(out.read_text())["interlocks"][0]
    assert record == {"name": "robot calibrated", "passed": True}


def test_guide_refuses_a_plan_its_planner_graded_e(guide_case, phantom_dir, capsys):
    _, base, folder = guide_case
    mesh = str(phantom_dir[0] / "L4_outer.stl")
    bad = folder / "bad_plan.json"
    manual = ["plan", "--mesh", mesh, "--entry=10,20,30", "--target", "10,-5,30", "--out", str(bad)]
    _refused(capsys, 2, manual, "leaves the bone")
    assert not bad.exists()
    assert main([*manual, "--allow-breach"]) == 0  # written for review, graded E
    assert load_plan(bad)[0].info["margins"]["grade"] != "A"
    argv = list(base)
    argv[argv.index(str(folder / "plan.json"))] = str(bad)
    out = folder / "cmd.json"
    _refused(capsys, 3, [*argv, "--out", str(out)], "is grade")
    assert not out.exists()
    # A plan asked to keep more margin than it does: refused too.
    _refused(capsys, 3, [*base, "--margin-mm", "4.5", "--out", str(out)], "less than the required")


def test_guide_refuses_an_after_file_with_a_failed_check(guide_case, capsys):
    scene, base, folder = guide_case
    legs = _legs(base, folder)
    after = scene.tracked(legs, np.random.default_rng(1))
    data = {
        "format": "tracked-poses/1",
        "T_tracker_ref": after.T_tracker_ref.tolist(),
        "T_tracker_robot_marker": after.T_tracker_robot_marker.tolist(),
        "checks": [{"name": "all markers seen", "passed": False}],
    }
    (folder / "after.json").write_text(json.dumps(data))
    argv = [*base, "--after", str(folder / "after.json"), "--out", str(folder / "c2.json")]
    _refused(capsys, 3, argv, "all markers seen")
    data["checks"][0]["passed"] = "false"  # a string is not a boolean: refused, not passed
    (folder / "after.json").write_text(json.dumps(data))
    _refused(capsys, 2, argv, "checks[0].passed: expected true or false")
    assert not (folder / "c2.json").exists()


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "1e9", "abc"])
def test_a_check_cannot_be_switched_off_by_its_option(guide_case, capsys, value):
    _, base, folder = guide_case
    out = folder / "c.json"
    for option in ("--max-reference-shift-mm", "--max-tool-error-mm", "--margin-mm"):
        _refused(capsys, 2, [*base, f"{option}={value}", "--out", str(out)], option)
    assert not out.exists()


def test_register_refuses_nan_thresholds_and_the_same_file_twice(phantom_dir, tmp_path, capsys):
    fiducials = str(phantom_dir[0] / "fiducials_ct.csv")
    out = tmp_path / "reg.json"
    base = ["register", "--fixed", fiducials, "--out", str(out)]
    _refused(capsys, 2, [*base, "--moving", fiducials], "the same")
    copy = tmp_path / "copy.csv"
    copy.write_text((phantom_dir[0] / "fiducials_ct.csv").read_text())
    _refused(capsys, 2, [*base, "--moving", str(copy)], "the same file given twice")
    for option, value in (("--max-tre-mm", "nan"), ("--fle-mm", "nan"), ("--fle-mm", "0")):
        _refused(capsys, 2, [*base, "--moving", str(copy), f"{option}={value}"], option)
    # A threshold for a check that cannot run (no targets) is an error, not ignored.
    _refused(capsys, 2, [*base, "--moving", str(copy), "--max-tre-mm", "1"], "--targets")
    assert not out.exists()


def test_check_measured_without_check_points_is_an_error(guide_case, capsys):
    _, base, folder = guide_case
    write_points(folder / "cp.csv", {"CP": np.array([1.0, 2.0, 3.0])})
    argv = [*base, "--check-measured", str(folder / "cp.csv"), "--out", str(folder / "c.json")]
    _refused(capsys, 2, argv, "a registration without any")
    argv = [*base, "--max-reference-shift-mm", "0.5", "--out", str(folder / "c.json")]
    _refused(capsys, 2, argv, "only with a registration with check points")
    _refused(capsys, 2, [*base, "--pointer", "p.json", "--out", str(folder / "c.json")], "--tube")


def _rolled(T: np.ndarray, roll_rad: float) -> np.ndarray:
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_transform(T[:3, :3] @ Rz, T[:3, 3])


def test_a_round_tube_commands_the_same_legs_whatever_roll_its_file_carries(guide_case):
    from navigation.formats.tool import write_tool

    scene, base, folder = guide_case
    reference = _legs(base, folder)
    tool = folder / "tool.json"
    for k, roll_deg in enumerate((1.0, 37.0, 90.0, 180.0, -123.0)):
        for kind in ("design", "arbitrary"):
            write_tool(tool, _rolled(scene.T_robot_marker_guide, np.deg2rad(roll_deg)), roll=kind)
            legs = _legs(base, folder, f"c{k}{kind}.json")
            np.testing.assert_allclose(legs, reference, rtol=0.0, atol=1e-6)


def test_an_unknown_roll_is_refused_when_the_robot_states_no_marker_array(guide_case, capsys):
    from navigation.formats.tool import write_tool

    scene, base, folder = guide_case
    robot = json.loads((folder / "robot.json").read_text())
    del robot["marker_array"]
    (folder / "robot.json").write_text(json.dumps(robot))
    write_tool(folder / "tool.json", _rolled(scene.T_robot_marker_guide, 1.0), roll="arbitrary")
    _refused(capsys, 3, [*base, "--out", str(folder / "c.json")], "roll about its axis is unknown")
    # With the roll from a design, the tool's frame is used as it is.
    write_tool(folder / "tool.json", scene.T_robot_marker_guide, roll="design")
    assert main([*base, "--out", str(folder / "c.json")]) == 0


def test_the_wrong_tool_file_is_refused(guide_case, capsys):
    from navigation.formats.tool import write_tool

    scene, base, folder = guide_case
    T = scene.T_robot_marker_guide.copy()
    T[:3, 3] += [0.0, 40.0, 0.0]  # another tube, 40 mm away
    write_tool(folder / "tool.json", T)
    _refused(capsys, 3, [*base, "--out", str(folder / "c.json")], "another tool's calibration")
