"""Read and write ``stewart-robot/1`` JSON (DESIGN section 6).

Required keys are those of DESIGN section 6; the product adds optional ones, with the defaults
of :class:`robot.model.Limits` and :class:`robot.model.GuideTube` when absent::

    "limits": {"orientation_deg": 20, "base_cone_deg": 40, "platform_cone_deg": 40,
               "condition_number_max": 25},
    "guide_tube": {"tip_mm": [0, 0, 80], "axis": [0, 0, 1], "diameter_mm": 6.5,
                   "x_axis": [1, 0, 0]},   # x_axis optional: the guide frame's roll
    "actuator_scale": [0, 0, 0, 0, 0, 0],   # per-leg scale error (extended model)
    "calibration": {...}   # provenance written by `spine-nav calibrate`, kept as is

Readers ignore keys they do not know. Every error names the file, the field and the expected
shape.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.errors import InputError
from common.files import numbers, read_json, write_json
from robot.errors import ForwardKinematicsError
from robot.formats import STEWART_ROBOT
from robot.model import GuideTube, KinematicParameters, Limits, StewartRobot
from robot.tolerances import TOL

FORMAT = STEWART_ROBOT
DEFAULT_GUIDE_TIP_MM = (0.0, 0.0, 80.0)
METADATA_KEYS = ("calibration", "uncertainty", "marker_array")


def _get(data: dict, key: str, source: str, prefix: str = "") -> Any:
    if not isinstance(data, dict) or key not in data:
        raise InputError(source, f"{prefix}{key}", "a value (the key is missing)")
    return data[key]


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
    if data.get("format") != FORMAT:
        raise InputError(source, "format", repr(FORMAT), _short(data.get("format")))
    name = data.get("name", "")
    if not isinstance(name, str):
        raise InputError(source, "name", "a string", _short(name))
    base = numbers(_get(data, "base_joints_mm", source), (6, 3), source, "base_joints_mm")
    platform = numbers(
        _get(data, "platform_joints_mm", source), (6, 3), source, "platform_joints_mm"
    )
    l0 = numbers(_get(data, "leg_length_at_zero_mm", source), (6,), source, "leg_length_at_zero_mm")
    if np.any(l0 <= 0):
        raise InputError(source, "leg_length_at_zero_mm", "positive lengths", str(l0.tolist()))
    stroke = numbers(_get(data, "stroke_mm", source), (2,), source, "stroke_mm")
    if not stroke[0] < 0.0 < stroke[1]:
        raise InputError(source, "stroke_mm", "[min, max] with min < 0 < max", str(stroke))
    fixture = _get(data, "fixture", source)
    mount = _get(fixture, "platform_in_fixture", source, "fixture.")
    prefix = "fixture.platform_in_fixture."
    euler_deg = numbers(
        _get(mount, "euler_zyx_deg", source, prefix), (3,), source, prefix + "euler_zyx_deg"
    )
    offset = numbers(_get(mount, "offset_mm", source, prefix), (3,), source, prefix + "offset_mm")
    raw_balls = _get(fixture, "balls_mm", source, "fixture.")
    count = len(raw_balls) if isinstance(raw_balls, list) and len(raw_balls) >= 3 else 3
    balls = numbers(raw_balls, (count, 3), source, "fixture.balls_mm")
    _check_balls(balls, source)
    limits = _limits(data.get("limits", {}), stroke, source)
    guide = _guide(data.get("guide_tube", {}), source)
    scale = numbers(data.get("actuator_scale", [0.0] * 6), (6,), source, "actuator_scale")
    if np.any(np.abs(scale) >= 0.5):
        raise InputError(
            source, "actuator_scale", "6 scale errors with |s| < 0.5", str(scale.tolist())
        )
    params = KinematicParameters(base, platform, l0, np.deg2rad(euler_deg), offset)
    robot = StewartRobot(
        name=name,
        params=params,
        fixture_balls=balls,
        limits=limits,
        guide=guide,
        actuator_scale=scale,
        metadata={k: data[k] for k in METADATA_KEYS if k in data},
    )
    _check_geometry(robot, source)
    return robot


MIN_BALL_SPACING_MM = (
    TOL.ball_spacing_mm
)  # closer balls give a fixture frame the tracker's noise tilts


def _check_balls(balls: np.ndarray, source: str) -> None:
    pairs = [(i, j) for i in range(len(balls)) for j in range(i + 1, len(balls))]
    d = [np.linalg.norm(balls[i] - balls[j]) for i, j in pairs]
    spread = np.linalg.svd(balls - balls.mean(axis=0), compute_uv=False)
    if min(d) < MIN_BALL_SPACING_MM:
        raise InputError(
            source,
            "fixture.balls_mm",
            f"ball centres at least {MIN_BALL_SPACING_MM:.0f} mm apart",
            f"distances {np.round(d, 3).tolist()} mm",
        )
    if spread[1] < 0.1 * spread[0]:  # nearly on one line: the roll about it is not defined
        raise InputError(
            source,
            "fixture.balls_mm",
            "three distinct, non-collinear ball centres",
            f"distances {np.round(d, 3).tolist()} mm",
        )


def _limits(block: Any, stroke: np.ndarray, source: str) -> Limits:
    if not isinstance(block, dict):
        raise InputError(source, "limits", "an object", _short(block))
    defaults = Limits(stroke_mm=stroke)
    values = {}
    for key, attr, default in (
        ("orientation_deg", "orientation_max", np.rad2deg(defaults.orientation_max)),
        ("base_cone_deg", "base_cone", np.rad2deg(defaults.base_cone)),
        ("platform_cone_deg", "platform_cone", np.rad2deg(defaults.platform_cone)),
    ):
        deg = float(numbers(block.get(key, default), (), source, f"limits.{key}"))
        if not 0.0 < deg < 90.0:
            raise InputError(source, f"limits.{key}", "an angle in (0, 90) deg", str(deg))
        values[attr] = float(np.deg2rad(deg))
    cond = float(
        numbers(
            block.get("condition_number_max", defaults.condition_max),
            (),
            source,
            "limits.condition_number_max",
        )
    )
    if not cond > 1.0:
        raise InputError(source, "limits.condition_number_max", "a number > 1", str(cond))
    return Limits(stroke_mm=stroke, condition_max=cond, **values)


def _guide(block: Any, source: str) -> GuideTube:
    if not isinstance(block, dict):
        raise InputError(source, "guide_tube", "an object", _short(block))
    tip = numbers(block.get("tip_mm", DEFAULT_GUIDE_TIP_MM), (3,), source, "guide_tube.tip_mm")
    axis = numbers(block.get("axis", (0.0, 0.0, 1.0)), (3,), source, "guide_tube.axis")
    if np.linalg.norm(axis) < 1e-9:
        raise InputError(source, "guide_tube.axis", "a non-zero direction", str(axis.tolist()))
    diameter = float(numbers(block.get("diameter_mm", 6.5), (), source, "guide_tube.diameter_mm"))
    if diameter <= 0:
        raise InputError(source, "guide_tube.diameter_mm", "a positive diameter", str(diameter))
    x_axis = None
    if "x_axis" in block:
        x_axis = numbers(block["x_axis"], (3,), source, "guide_tube.x_axis")
        if np.linalg.norm(np.cross(x_axis, axis)) < 1e-6 * np.linalg.norm(axis):
            raise InputError(
                source,
                "guide_tube.x_axis",
                "a direction not along the tube axis",
                str(x_axis.tolist()),
            )
    return GuideTube(tip_platform=tip, axis_platform=axis, diameter_mm=diameter, x_platform=x_axis)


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
        "format": FORMAT,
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
    data.update(robot.metadata)
    return data


def load_robot(path: str | Path) -> StewartRobot:
    """Load a ``stewart-robot/1`` file (nominal or calibrated).

    Raises
    ------
    InputError
        Unreadable file, malformed JSON, unknown format, or a malformed field.
    """
    data = read_json(path, (FORMAT,))
    return robot_from_dict(data, str(path))


def save_robot(robot: StewartRobot, path: str | Path) -> Path:
    """Write a ``stewart-robot/1`` file atomically."""
    return write_json(path, robot_to_dict(robot))
