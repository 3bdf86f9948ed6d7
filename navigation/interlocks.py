"""Guidance interlocks: the checks that stand between the inputs and a robot command.

Each is a pure function of arrays and plain values, with its threshold from
:data:`navigation.tolerances.TOL` (or the caller's stricter one), and either returns what it
checked (for the command's record) or raises :class:`common.errors.SafetyCheckError` (exit 3:
the motion is refused) naming what failed. An option that asks for a check which cannot be
applied is an :class:`common.errors.InputError` (exit 2), never silently skipped.

- :func:`check_calibrated`: the robot file is a calibrated one (``spine-nav calibrate`` wrote
  its ``calibration`` block); the nominal model only for bench work, by explicit consent;
- :func:`check_plan`: every trajectory of the plan is grade A with the required margin (a plan
  its own planner graded E, written with ``--allow-breach``, is never commanded);
- :func:`check_recorded`: no input records a failed check (the registration, the tracking now
  and after the move, the tube and the pointer calibrations);
- :func:`check_reference`: the bone-fixed check points, re-measured now, lie where they were
  at registration (the reference array has not moved);
- :func:`check_tube`: a quick re-check of the tube agrees with its calibration;
- :func:`check_tube_design`: the tube calibration lies where the robot's design puts the tube
  (the wrong tool file, or an array moved on the tool interface, is refused);
- :func:`tube_roll`: where the tube's roll about its axis comes from (a round tube shows none).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from common.errors import InputError, SafetyCheckError
from navigation.screws import Trajectory
from navigation.tolerances import TOL

MARGIN_SLACK_MM = 1e-6  # a margin written to the file and read back compares equal


@dataclass(frozen=True)
class RecordedCheck:
    """A check an input file records: ``{"name": str, "passed": bool}`` and the file."""

    name: str
    passed: bool
    source: str


def check_calibrated(calibration: object, allow_uncalibrated: bool, source: str) -> dict:
    """Refuse a robot model without a calibration unless the caller allows it (bench work).

    Parameters
    ----------
    calibration : object
        The robot file's ``calibration`` block (None when absent): written by
        ``spine-nav calibrate``; a nominal model is millimetres off the robot as built.
    allow_uncalibrated : bool
        The command's ``--allow-uncalibrated``.
    source : str
        The robot file, for the message.

    Raises
    ------
    SafetyCheckError
        No calibration block and not allowed.
    """
    if isinstance(calibration, dict) and calibration:
        return {"name": "robot calibrated", "passed": True}
    if not allow_uncalibrated:
        raise SafetyCheckError(
            f"{source} is not a calibrated robot (no calibration block: run spine-nav "
            "calibrate; for bench work with the nominal model, --allow-uncalibrated)"
        )
    return {"name": "robot calibrated", "checked": False, "reason": "--allow-uncalibrated"}


def check_plan(trajectories: Sequence[Trajectory], required_margin_mm: float) -> dict:
    """Refuse a plan unless every trajectory is grade A with at least the required margin.

    Parameters
    ----------
    trajectories : sequence of Trajectory
        The plan, with what planning measured in ``info["margins"]`` (``grade``, ``margin_mm``).
    required_margin_mm : float
        The margin every screw must keep to the cortex past its full entry, mm; at least the
        one the plan was made with (``info["margin_required_mm"]``).

    Raises
    ------
    SafetyCheckError
        A trajectory without a recorded grade, graded other than A, or closer to the cortex.
    """
    for t in trajectories:
        margins = t.info.get("margins")
        if not isinstance(margins, dict) or "grade" not in margins or "margin_mm" not in margins:
            raise SafetyCheckError(
                f"plan trajectory {t.name!r} records no grade and margin: plan it with "
                "spine-nav plan"
            )
        grade, margin = margins["grade"], margins["margin_mm"]
        required = max(required_margin_mm, _number(t.info.get("margin_required_mm"), 0.0))
        if grade != "A":
            raise SafetyCheckError(
                f"plan trajectory {t.name!r} is grade {grade} (the screw leaves the bone): "
                "only grade A trajectories are commanded"
            )
        if not isinstance(margin, int | float) or margin < required - MARGIN_SLACK_MM:
            raise SafetyCheckError(
                f"plan trajectory {t.name!r} keeps {_mm(margin)} to the cortex, less than the "
                f"required {required:.2f} mm: re-plan it"
            )
    return {"name": "plan grade A with the required margin", "passed": True}


def _number(value: object, default: float) -> float:
    is_number = isinstance(value, int | float) and not isinstance(value, bool)
    return float(value) if is_number else default


def _mm(value: object) -> str:
    return f"{value:.2f} mm" if isinstance(value, int | float) else repr(value)


def check_recorded(checks: Iterable[RecordedCheck]) -> dict:
    """Refuse when any input records a failed check, naming every one.

    Raises
    ------
    SafetyCheckError
    """
    failed = [f"{c.source}: {c.name}" for c in checks if not c.passed]
    if failed:
        raise SafetyCheckError(f"an upstream check failed ({'; '.join(failed)}): redo that step")
    return {"name": "every input's recorded checks", "passed": True}


def check_reference(
    check_points_ref: Mapping[str, np.ndarray],
    measured_ref: Mapping[str, np.ndarray] | None,
    limit_mm: float = TOL.max_reference_shift_mm,
    measured_source: str = "--check-measured",
) -> dict:
    """Reference-array surveillance: the bone-fixed check points (ref frame, mm) recorded at
    registration against the same points re-measured now.

    Returns
    -------
    dict
        ``{"checked": False}`` when the registration has no check points and none were
        measured; else the shift of each point, the limit and ``passed``.

    Raises
    ------
    InputError
        Measured points given but the registration has none (the check cannot be applied),
        or a check point missing from the measurement.
    SafetyCheckError
        Check points recorded but not re-measured, or one moved beyond ``limit_mm``.
    """
    _positive(limit_mm, "max_reference_shift_mm")
    if not check_points_ref:
        if measured_ref is not None:
            raise InputError(
                measured_source,
                "options",
                "a registration with check points (register --check-point) to compare with",
                "a registration without any",
            )
        return {"checked": False}
    if measured_ref is None:
        raise SafetyCheckError(
            f"the registration has check point(s) {', '.join(check_points_ref)}: re-measure "
            "them (--check-measured) before guiding"
        )
    missing = [n for n in check_points_ref if n not in measured_ref]
    if missing:
        raise InputError(measured_source, "name", f"the check point(s) {missing}", "absent")
    shifts = {
        n: float(np.linalg.norm(np.asarray(measured_ref[n]) - np.asarray(p)))
        for n, p in check_points_ref.items()
    }
    worst = max(shifts, key=shifts.__getitem__)
    if not shifts[worst] <= limit_mm:
        raise SafetyCheckError(
            f"the reference array moved {shifts[worst]:.2f} mm since registration (check point "
            f"{worst}, limit {limit_mm:g} mm): re-register"
        )
    return {"checked": True, "shift_mm": shifts, "limit_mm": limit_mm, "passed": True}


def check_tube(error_mm: float, limit_mm: float = TOL.max_tool_error_mm) -> dict:
    """The tube calibration against a quick re-check (the pointer slid down the tube now):
    ``error_mm`` from :func:`navigation.registration.tool_calibration.tube_check_error`.

    Raises
    ------
    SafetyCheckError
        The re-check disagrees by more than ``limit_mm`` (or is not a number).
    """
    _positive(limit_mm, "max_tool_error_mm")
    if not error_mm <= limit_mm:  # NaN fails too
        raise SafetyCheckError(
            f"the tube calibration is off by {error_mm:.2f} mm against the pointer (limit "
            f"{limit_mm:g} mm): calibrate the tube again"
        )
    return {"checked": True, "error_mm": float(error_mm), "limit_mm": limit_mm, "passed": True}


def check_tube_design(
    T_marker_guide: np.ndarray,
    T_marker_guide_design: np.ndarray,
    max_mm: float = TOL.tube_design_mm,
    max_deg: float = TOL.tube_design_deg,
) -> dict:
    """The calibrated tube (tip and axis in the robot marker frame, (4, 4)) against where the
    robot's design (its guide tube and marker-array mounting) puts it.

    Raises
    ------
    SafetyCheckError
        The tip or the axis further from the design than an assembly can be: another tool's
        calibration, or the array moved on the tool interface (its roll would then be wrong).
    """
    tip_mm = float(np.linalg.norm(T_marker_guide[:3, 3] - T_marker_guide_design[:3, 3]))
    cos = float(np.clip(T_marker_guide[:3, 2] @ T_marker_guide_design[:3, 2], -1.0, 1.0))
    angle_deg = float(np.degrees(np.arccos(cos)))
    if not (tip_mm <= max_mm and angle_deg <= max_deg):
        raise SafetyCheckError(
            f"the tube calibration is {tip_mm:.1f} mm and {angle_deg:.1f} deg from where the "
            f"robot's design puts the tube (limits {max_mm:g} mm, {max_deg:g} deg): another "
            "tool's calibration, or the marker array moved (check marker_array in the robot file)"
        )
    return {"tip_from_design_mm": tip_mm, "axis_from_design_deg": angle_deg, "passed": True}


def tube_roll(robot_states_marker: bool, tool_roll_from_design: bool, tool_source: str) -> str:
    """Where the guide tube's roll about its axis comes from, or a refusal.

    A round tube shows no roll when a pointer is slid down it, yet guidance maps the tracker's
    view of the robot marker array into the robot's frame through the tube frame, so the
    roll is needed. The robot's marker-array mounting (``marker_array`` in its file: the
    tool interface's design) gives it, and then the tool file's roll is ignored (tool files
    that differ only by a roll command the same legs). Without it, only a tool calibration
    whose roll came from a design (``calibrate-tool --design``) can be used.

    Returns
    -------
    str
        ``"robot"`` or ``"tool design"``.

    Raises
    ------
    SafetyCheckError
        Neither states the roll.
    """
    if robot_states_marker:
        return "robot"
    if tool_roll_from_design:
        return "tool design"
    raise SafetyCheckError(
        f"the guide tube's roll about its axis is unknown: the robot file states no marker_array "
        f"and {tool_source} was calibrated without --design (a round tube shows no roll)"
    )


def _positive(limit: float, name: str) -> None:
    if not (np.isfinite(limit) and limit > 0):
        raise InputError(name, "value", "a finite limit > 0", str(limit))
