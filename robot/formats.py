"""The robot room's file formats (see :mod:`common.formats`): ``stewart-robot/1`` JSON.

Required keys are those of docs/design.md section 6; the product adds optional ones, with the
defaults of :class:`robot.model.Limits` and :class:`robot.model.GuideTube` when absent::

    "limits": {"orientation_deg": 20, "base_cone_deg": 40, "platform_cone_deg": 40,
               "condition_number_max": 25},
    "guide_tube": {"tip_mm": [0, 0, 80], "axis": [0, 0, 1], "diameter_mm": 6.5,
                   "x_axis": [1, 0, 0]},   # x_axis optional: the guide frame's roll
    "actuator_scale": [0, 0, 0, 0, 0, 0],   # per-leg scale error (extended model)
    "marker_array": {"in_fixture": {"euler_zyx_deg": [a, b, g], "offset_mm": [x, y, z]}},
                          # the tracked array on the tool interface (design): the tube's roll
    "calibration": {...}   # provenance written by `spine-nav calibrate`, kept as is

Readers ignore keys they do not know. Every error names the file, the field and the expected
shape. The values' meaning (stroke about zero, limit angles, actuator scales, fixture balls) is
checked once, by the model's dataclasses (:mod:`robot.model`); the reader restates their
errors in the file's terms (:func:`common.errors.reported_as`) and adds what only a whole
robot can show: a home pose, away from singularity.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.errors import InputError, reported_as
from common.files import numbers, read_json, required, write_json
from common.formats import Format
from robot.errors import ForwardKinematicsError
from robot.model import GuideTube, KinematicParameters, Limits, MarkerArray, StewartRobot

STEWART_ROBOT = "stewart-robot/1"
METADATA_KEYS = ("calibration", "uncertainty")

FORMATS = [
    Format(
        STEWART_ROBOT,
        "json",
        "robot.formats:load_robot",
        "robot.formats:save_robot",
        "a robot: joints, leg lengths, stroke, fixture, limits, guide tube; a calibration block",
        names=("robot.json", "calibrated_robot.json", "*robot*.json"),
    ),
]

# The model's field names (robot.model) -> the file's.
FILE_FIELDS = {
    "base_joints": "base_joints_mm",
    "platform_joints": "platform_joints_mm",
    "leg_length_at_zero": "leg_length_at_zero_mm",
    "fixture_offset": "fixture.platform_in_fixture.offset_mm",
    "balls_mm": "fixture.balls_mm",
    "orientation_max": "limits.orientation_deg",
    "base_cone": "limits.base_cone_deg",
    "platform_cone": "limits.platform_cone_deg",
    "condition_max": "limits.condition_number_max",
    "tip_mm": "guide_tube.tip_mm",
    "axis": "guide_tube.axis",
    "x_axis": "guide_tube.x_axis",
    "diameter_mm": "guide_tube.diameter_mm",
    "euler_zyx": "marker_array.in_fixture.euler_zyx_deg",
    "offset_mm": "marker_array.in_fixture.offset_mm",
}
GUIDE_KEYS = (
    ("tip_mm", "tip_platform"),
    ("axis", "axis_platform"),
    ("diameter_mm", "diameter_mm"),
    ("x_axis", "x_platform"),
)
LIMIT_ANGLES = (
    ("orientation_deg", "orientation_max"),
    ("base_cone_deg", "base_cone"),
    ("platform_cone_deg", "platform_cone"),
)


def _block(data: dict, key: str, source: str) -> dict:
    block = data.get(key, {})
    if not isinstance(block, dict):
        raise InputError(source, key, "an object", _short(block))
    return block


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def robot_from_dict(data: dict[str, Any], source: str = "robot") -> StewartRobot:
    """Build a robot from the parsed JSON object of a ``stewart-robot/1`` file.

    Raises
    ------
    InputError
        A missing or malformed field, or a geometry with no home pose (singular).
    """
    if data.get("format") != STEWART_ROBOT:
        raise InputError(source, "format", repr(STEWART_ROBOT), _short(data.get("format")))
    name = data.get("name", "")
    if not isinstance(name, str):
        raise InputError(source, "name", "a string", _short(name))
    fixture = required(data, "fixture", source)
    mount = required(fixture, "platform_in_fixture", source, "fixture.")
    prefix = "fixture.platform_in_fixture."
    # Degrees become radians at the boundary: these fields are read as numbers here.
    euler_deg = numbers(
        required(mount, "euler_zyx_deg", source, prefix), (3,), source, prefix + "euler_zyx_deg"
    )
    limits, guide = _block(data, "limits", source), _block(data, "guide_tube", source)
    angles = {
        attr: float(np.deg2rad(numbers(limits[key], (), source, f"limits.{key}")))
        for key, attr in LIMIT_ANGLES
        if key in limits
    }
    marker = _marker_array(data, source)
    with reported_as(source, FILE_FIELDS):
        stroke = required(data, "stroke_mm", source)
        params = KinematicParameters(
            required(data, "base_joints_mm", source),
            required(data, "platform_joints_mm", source),
            required(data, "leg_length_at_zero_mm", source),
            np.deg2rad(euler_deg),
            required(mount, "offset_mm", source, prefix),
        )
        defaults = Limits(stroke_mm=stroke)
        robot = StewartRobot(
            name=name,
            params=params,
            fixture_balls=required(fixture, "balls_mm", source, "fixture."),
            limits=Limits(
                stroke_mm=stroke,
                orientation_max=angles.get(
                    "orientation_max", _round_trip(defaults.orientation_max)
                ),
                base_cone=angles.get("base_cone", _round_trip(defaults.base_cone)),
                platform_cone=angles.get("platform_cone", _round_trip(defaults.platform_cone)),
                condition_max=limits.get("condition_number_max", defaults.condition_max),
            ),
            guide=GuideTube(  # the model's defaults for what the file leaves out
                **{attr: guide[key] for key, attr in GUIDE_KEYS if key in guide}
            ),
            actuator_scale=data.get("actuator_scale", [0.0] * 6),
            metadata={k: data[k] for k in METADATA_KEYS if k in data},
            marker=marker,
        )
    _check_geometry(robot, source)
    return robot


def _marker_array(data: dict[str, Any], source: str) -> MarkerArray | None:
    """The optional ``marker_array`` block (degrees at the file, radians in the model)."""
    if "marker_array" not in data:
        return None
    block = _block(data, "marker_array", source)
    mount = required(block, "in_fixture", source, "marker_array.")
    if not isinstance(mount, dict):
        raise InputError(source, "marker_array.in_fixture", "an object", _short(mount))
    prefix = "marker_array.in_fixture."
    euler_deg = numbers(
        required(mount, "euler_zyx_deg", source, prefix), (3,), source, prefix + "euler_zyx_deg"
    )
    offset = numbers(
        required(mount, "offset_mm", source, prefix), (3,), source, prefix + "offset_mm"
    )
    return MarkerArray(np.deg2rad(euler_deg), offset)


def _round_trip(angle: float) -> float:
    """A default angle as a file without the key reads it (through degrees)."""
    return float(np.deg2rad(np.rad2deg(angle)))


def _check_geometry(robot: StewartRobot, source: str) -> None:
    """Refuse a geometry with no home pose or a singular one at home."""
    from robot.kinematics import home_pose
    from robot.limits import limit_state

    for field, joints in (
        ("platform_joints_mm", robot.params.platform_joints),
        ("base_joints_mm", robot.params.base_joints),
    ):
        spread = np.linalg.norm(joints - joints.mean(axis=0), axis=1).max()
        if spread < 1.0:
            raise InputError(
                source,
                field,
                "six joints spread around their frame",
                f"all within {spread:.3g} mm of one point (singular)",
            )
    try:
        home_pose(robot.params)
    except ForwardKinematicsError as exc:
        raise InputError(
            source,
            "geometry",
            "a robot with a home pose at zero displacement",
            str(exc).split(": ", 1)[-1],
        ) from None
    condition = limit_state(robot, np.eye(4)[None]).condition[0]
    if not condition < 1e6:
        raise InputError(
            source,
            "geometry",
            "a non-singular robot at home",
            f"IK Jacobian condition number {condition:.3g}",
        )


def robot_to_dict(robot: StewartRobot) -> dict[str, Any]:
    """The JSON object of a ``stewart-robot/1`` file for a robot (degrees at the boundary)."""
    p, lim, guide = robot.params, robot.limits, robot.guide
    data: dict[str, Any] = {
        "format": STEWART_ROBOT,
        "name": robot.name,
        "base_joints_mm": p.base_joints.tolist(),
        "platform_joints_mm": p.platform_joints.tolist(),
        "leg_length_at_zero_mm": p.leg_length_at_zero.tolist(),
        "stroke_mm": lim.stroke_mm.tolist(),
        "fixture": {
            "platform_in_fixture": {
                "euler_zyx_deg": np.rad2deg(p.fixture_euler_zyx).tolist(),
                "offset_mm": p.fixture_offset.tolist(),
            },
            "balls_mm": robot.fixture_balls.tolist(),
        },
        "limits": {
            "orientation_deg": float(np.rad2deg(lim.orientation_max)),
            "base_cone_deg": float(np.rad2deg(lim.base_cone)),
            "platform_cone_deg": float(np.rad2deg(lim.platform_cone)),
            "condition_number_max": float(lim.condition_max),
        },
        "guide_tube": {
            "tip_mm": guide.tip_platform.tolist(),
            "axis": guide.axis_platform.tolist(),
            "diameter_mm": float(guide.diameter_mm),
        },
    }
    if guide.x_platform is not None:
        data["guide_tube"]["x_axis"] = guide.x_platform.tolist()
    if np.any(robot.actuator_scale != 0.0):
        data["actuator_scale"] = robot.actuator_scale.tolist()
    if robot.marker is not None:
        data["marker_array"] = {
            "in_fixture": {
                "euler_zyx_deg": np.rad2deg(robot.marker.euler_zyx).tolist(),
                "offset_mm": robot.marker.offset.tolist(),
            }
        }
    data.update(robot.metadata)
    return data


def load_robot(path: str | Path) -> StewartRobot:
    """Load a ``stewart-robot/1`` file (nominal or calibrated).

    Raises
    ------
    InputError
        Unreadable file, malformed JSON, unknown format, or a malformed field.
    """
    data = read_json(path, (STEWART_ROBOT,))
    return robot_from_dict(data, str(path))


def save_robot(robot: StewartRobot, path: str | Path) -> Path:
    """Write a ``stewart-robot/1`` file atomically."""
    return write_json(path, robot_to_dict(robot))
