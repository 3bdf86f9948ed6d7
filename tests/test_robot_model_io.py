"""The 48-parameter model and the stewart-robot/1 file: round trips and every bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.errors import InputError
from common.files import write_json
from robot.formats import load_robot, robot_to_dict, save_robot
from robot.model import GuideTube, KinematicParameters, Limits, parameter_names


def test_vector_round_trip_and_order(robot):
    v = robot.params.to_vector()
    assert v.shape == (48,)
    back = KinematicParameters.from_vector(v)
    np.testing.assert_array_equal(back.to_vector(), v)
    names = parameter_names()
    assert len(names) == 48 and len(set(names)) == 48
    # docs/design.md section 4: 7(i-1)+0..2 = b_i, +3..5 = p_i, +6 = l0_i; 42..44 euler;
    # 45..47 offset.
    i = 4
    np.testing.assert_array_equal(v[7 * (i - 1) : 7 * (i - 1) + 3], robot.params.base_joints[3])
    np.testing.assert_array_equal(
        v[7 * (i - 1) + 3 : 7 * (i - 1) + 6], robot.params.platform_joints[3]
    )
    assert v[7 * (i - 1) + 6] == robot.params.leg_length_at_zero[3]
    assert names[7 * (i - 1) + 6] == "l0_4_mm"
    np.testing.assert_array_equal(v[45:48], robot.params.fixture_offset)
    assert names[42] == "fixture_alpha_rad" and names[47] == "fixture_n3_mm"


def test_parameters_are_immutable(robot):
    with pytest.raises(ValueError):
        robot.params.base_joints[0, 0] = 1.0


def test_json_round_trip(tmp_path, perturbed_robot):
    path = save_robot(perturbed_robot, tmp_path / "r.json")
    back = load_robot(path)
    np.testing.assert_allclose(
        back.params.to_vector(), perturbed_robot.params.to_vector(), rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(back.limits.stroke_mm, perturbed_robot.limits.stroke_mm)
    assert back.limits.orientation_max == pytest.approx(perturbed_robot.limits.orientation_max)
    np.testing.assert_array_equal(back.guide.tip_platform, perturbed_robot.guide.tip_platform)
    np.testing.assert_array_equal(back.fixture_balls, perturbed_robot.fixture_balls)


def minimal_dict(robot) -> dict:
    data = robot_to_dict(robot)
    return {
        k: data[k]
        for k in (
            "format",
            "name",
            "base_joints_mm",
            "platform_joints_mm",
            "leg_length_at_zero_mm",
            "stroke_mm",
            "fixture",
        )
    }


def test_minimal_file_uses_documented_defaults_and_ignores_unknown_keys(tmp_path, robot):
    data = minimal_dict(robot)
    data["something_new"] = {"x": 1}
    path = tmp_path / "min.json"
    path.write_text(json.dumps(data))
    back = load_robot(path)
    assert np.rad2deg(back.limits.orientation_max) == pytest.approx(20.0)
    assert np.rad2deg(back.limits.base_cone) == pytest.approx(40.0)
    np.testing.assert_array_equal(back.guide.tip_platform, [0.0, 0.0, 80.0])


def test_calibration_block_is_kept(tmp_path, robot):
    data = robot_to_dict(robot) | {"calibration": {"method": "lm", "rank": 36}}
    path = write_json(tmp_path / "c.json", data)
    back = load_robot(path)
    assert back.metadata["calibration"]["rank"] == 36
    assert robot_to_dict(back)["calibration"]["method"] == "lm"


def _write(tmp_path: Path, data, name="bad.json") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.update(format="stewart-robot/9"), "format"),
        (lambda d: d.pop("base_joints_mm"), "base_joints_mm"),
        (lambda d: d.update(base_joints_mm=d["base_joints_mm"][:5]), "base_joints_mm"),
        (lambda d: d.update(platform_joints_mm=[[0, 0]] * 6), "platform_joints_mm"),
        (lambda d: d.update(leg_length_at_zero_mm=["a"] * 6), "leg_length_at_zero_mm"),
        (lambda d: d.update(leg_length_at_zero_mm=[-1] * 6), "leg_length_at_zero_mm"),
        (lambda d: d.update(stroke_mm=[10, 20]), "stroke_mm"),
        (lambda d: d["fixture"].pop("balls_mm"), "fixture.balls_mm"),
        (
            lambda d: d["fixture"].update(balls_mm=[[0, 0, 0], [1, 0, 0], [2, 0, 0]]),
            "fixture.balls_mm",
        ),
        (
            lambda d: d["fixture"]["platform_in_fixture"].update(euler_zyx_deg=[0, 0]),
            "fixture.platform_in_fixture.euler_zyx_deg",
        ),
        (lambda d: d.update(limits={"orientation_deg": 120}), "limits.orientation_deg"),
        (lambda d: d.update(guide_tube={"axis": [0, 0, 0]}), "guide_tube.axis"),
        (lambda d: d.update(guide_tube={"diameter_mm": -6.5}), "guide_tube.diameter_mm"),
        (lambda d: d.update(guide_tube={"x_axis": [0, 0, 2]}), "guide_tube.x_axis"),
        (lambda d: d.update(guide_tube=[0, 0, 1]), "guide_tube"),
        (lambda d: d.update(actuator_scale=[0.6] * 6), "actuator_scale"),
        (lambda d: d.update(actuator_scale=[0.0] * 5), "actuator_scale"),
        (lambda d: d.update(limits={"condition_number_max": 0.5}), "limits.condition_number_max"),
        (lambda d: d.update(limits={"base_cone_deg": "wide"}), "limits.base_cone_deg"),
        (lambda d: d.update(limits={"platform_cone_deg": -5}), "limits.platform_cone_deg"),
        (lambda d: d.update(limits="20 deg"), "limits"),
        (lambda d: d.update(stroke_mm="-40..40"), "stroke_mm"),
        (lambda d: d["fixture"]["platform_in_fixture"].pop("offset_mm"), "offset_mm"),
        (
            lambda d: d["fixture"].update(balls_mm=[[0, 0, 0], [5, 0, 0], [0, 80, 0]]),
            "fixture.balls_mm",
        ),
        (lambda d: d["fixture"].update(balls_mm="three balls"), "fixture.balls_mm"),
    ],
)
def test_bad_fields_name_file_and_field(tmp_path, robot, mutate, field):
    data = robot_to_dict(robot)
    mutate(data)
    path = _write(tmp_path, data)
    with pytest.raises(InputError) as err:
        load_robot(path)
    message = str(err.value)
    assert str(path) in message and field in message and "expected" in message
    assert "\n" not in message


def test_nan_is_refused(tmp_path, robot):
    text = json.dumps(robot_to_dict(robot)).replace(str(robot.params.base_joints[0, 0]), "NaN", 1)
    with pytest.raises(InputError, match="base_joints_mm"):
        load_robot(_write(tmp_path, text))


def test_malformed_json_and_wrong_top_level(tmp_path):
    with pytest.raises(InputError, match="valid JSON"):
        load_robot(_write(tmp_path, "{not json"))
    with pytest.raises(InputError, match="JSON object"):
        load_robot(_write(tmp_path, "[1, 2]"))
    with pytest.raises(InputError, match="readable file"):
        load_robot(tmp_path / "missing.json")


def test_singular_geometry_is_refused(tmp_path, robot):
    data = robot_to_dict(robot)
    # All six platform joints at one point: the platform can spin about it freely.
    data["platform_joints_mm"] = [[0.0, 0.0, 0.0]] * 6
    with pytest.raises(InputError, match=r"platform_joints_mm: .*\(singular\)"):
        load_robot(_write(tmp_path, data))


def test_lengths_no_pose_can_reach_are_refused(tmp_path, robot):
    data = robot_to_dict(robot)
    data["leg_length_at_zero_mm"] = [10.0] * 6  # far shorter than the joint spacing
    with pytest.raises(InputError, match="home pose"):
        load_robot(_write(tmp_path, data))


def test_save_into_missing_folder_leaves_nothing(tmp_path, robot):
    with pytest.raises(InputError, match="existing folder"):
        save_robot(robot, tmp_path / "nope" / "r.json")
    assert not (tmp_path / "nope").exists()


def test_interrupted_write_leaves_no_file(tmp_path):
    from common.files import atomic_write

    def boom(f):
        f.write("partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(tmp_path / "x.json", boom)
    assert list(tmp_path.iterdir()) == []


def test_collinear_platform_joints_are_refused(tmp_path, robot):
    data = robot_to_dict(robot)
    data["platform_joints_mm"] = [[x, 0.0, 0.0] for x in (-50, -30, -10, 10, 30, 50)]
    with pytest.raises(InputError, match=r": geometry: expected"):
        load_robot(_write(tmp_path, data))


@pytest.mark.parametrize(
    ("build", "mutate", "file_field"),
    [
        (
            lambda: Limits(stroke_mm=[10.0, 20.0]),
            lambda d: d.update(stroke_mm=[10, 20]),
            "stroke_mm",
        ),
        (
            lambda: Limits(stroke_mm=[-40.0, 40.0], orientation_max=np.deg2rad(120.0)),
            lambda d: d["limits"].update(orientation_deg=120),
            "limits.orientation_deg",
        ),
        (
            lambda: GuideTube([0, 0, 80], [0, 0, 1], diameter_mm=0.0),
            lambda d: d["guide_tube"].update(diameter_mm=0),
            "guide_tube.diameter_mm",
        ),
    ],
)
def test_the_model_and_the_file_state_one_check(tmp_path, robot, build, mutate, file_field):
    """The value's meaning is checked once (the model); the file restates it in its terms."""
    with pytest.raises(InputError) as model_error:
        build()
    data = robot_to_dict(robot)
    mutate(data)
    path = _write(tmp_path, data)
    with pytest.raises(InputError) as file_error:
        load_robot(path)
    assert model_error.value.source == "robot model"
    assert file_error.value.source == str(path) and file_error.value.field == file_field
    assert file_error.value.expected == model_error.value.expected
    assert file_error.value.got == model_error.value.got


def test_a_file_saved_with_a_byte_order_mark_reads_and_a_binary_one_is_named(tmp_path, robot):
    path = tmp_path / "notepad.json"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(robot_to_dict(robot)).encode())
    np.testing.assert_array_equal(load_robot(path).params.to_vector(), robot.params.to_vector())
    binary = tmp_path / "robot.json"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(InputError, match=r"robot.json: file: expected a text file"):
        load_robot(binary)


@pytest.mark.parametrize(
    ("old", "new", "hint"),
    [
        ("base_joints_mm", "base_joints", "only 'base_joints' (the name must give the unit, mm)"),
        ("stroke_mm", "Stroke_mm", "only 'Stroke_mm' (names are lower case)"),
        ("leg_length_at_zero_mm", "leg_length_at_zero_m", "'leg_length_at_zero_m' (another unit?"),
    ],
)
def test_a_key_in_other_letters_or_without_its_unit_is_named(tmp_path, robot, old, new, hint):
    data = robot_to_dict(robot)
    data[new] = data.pop(old)
    with pytest.raises(InputError, match=f"{old}: expected a value") as err:
        load_robot(_write(tmp_path, data))
    assert hint in str(err.value)
