"""``tool-calibration/1``: a guide tube (``"tool": "guide-tube"``, ``T_robot_marker_guide``
4x4: the tube in the robot marker array's frame, origin at its tip, z along it; optional
``axis``, a unit vector equal to its z; ``roll``: ``"design"`` when its x axis came from a
design (CAD) transform, ``"arbitrary"`` when a round tube left it unknown, absent: unknown) or
a pointer (``"tool": "pointer"``, ``tip_mm`` in its marker frame, ``pivot_mm`` in the tracker
frame, ``rms_mm``). Files without ``"tool"`` are guide tubes. Both may record ``checks``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import numbers, read_json, required, write_json
from navigation.formats import TOOL_CALIBRATION
from navigation.formats.fields import recorded_checks, rigid_matrix
from navigation.interlocks import RecordedCheck

ROLLS = ("design", "arbitrary")


def read_tool_file(path: str | Path) -> tuple[np.ndarray, list[RecordedCheck], bool]:
    """``T_robot_marker_guide``, the recorded checks, and whether the tube's roll about its
    axis came from a design (``"roll": "design"``) of a guide-tube ``tool-calibration/1``.

    Raises
    ------
    InputError
        Not a guide tube, a malformed transform, an ``axis`` that is not a unit vector or not
        the transform's z, a ``roll`` other than design or arbitrary.
    """
    data = read_json(path, (TOOL_CALIBRATION,))
    kind = data.get("tool", "guide-tube")
    if kind != "guide-tube":
        raise InputError(str(path), "tool", "a guide-tube calibration", repr(kind))
    T = rigid_matrix(data, "T_robot_marker_guide", str(path))
    if "axis" in data:
        axis = numbers(data["axis"], (3,), str(path), "axis")
        if abs(np.linalg.norm(axis) - 1.0) > 1e-6:
            raise InputError(
                str(path), "axis", "a unit vector (3 numbers)", repr(data["axis"])[:40]
            )
        if np.linalg.norm(axis - T[:3, 2]) > 1e-6:
            raise InputError(
                str(path), "axis", "the z axis of T_robot_marker_guide", str(axis.tolist())
            )
    roll = data.get("roll", "arbitrary")
    if roll not in ROLLS:
        raise InputError(str(path), "roll", " or ".join(map(repr, ROLLS)), repr(roll)[:40])
    return T, recorded_checks(data, str(path)), roll == "design"


def read_tool(path: str | Path) -> np.ndarray:
    """``T_robot_marker_guide`` from a guide-tube ``tool-calibration/1`` file."""
    return read_tool_file(path)[0]


def write_tool(
    path: str | Path,
    T_robot_marker_guide: np.ndarray,
    extra: dict | None = None,
    roll: str = "design",
) -> Path:
    """A guide-tube ``tool-calibration/1`` file (``roll``: where its x axis came from, one of
    :data:`ROLLS`; ``extra``: provenance, rms, checks)."""
    if roll not in ROLLS:
        raise InputError(str(path), "roll", " or ".join(map(repr, ROLLS)), repr(roll))
    return write_json(
        path,
        {
            "format": TOOL_CALIBRATION,
            "tool": "guide-tube",
            "T_robot_marker_guide": T_robot_marker_guide.tolist(),
            "tip_mm": T_robot_marker_guide[:3, 3].tolist(),
            "axis": T_robot_marker_guide[:3, 2].tolist(),
            "roll": roll,
            **(extra or {}),
        },
    )


def write_pointer(path: str | Path, data: dict) -> Path:
    """A pointer ``tool-calibration/1`` file (``tip_mm``, ``pivot_mm``, ``rms_mm``, ...)."""
    return write_json(path, {"format": TOOL_CALIBRATION, "tool": "pointer", **data})


def read_pointer_file(path: str | Path) -> tuple[np.ndarray, list[RecordedCheck]]:
    """A pointer's ``tip_mm`` (marker frame) and the checks its ``tool-calibration/1`` file
    records."""
    data = read_json(path, (TOOL_CALIBRATION,))
    if data.get("tool") != "pointer":
        raise InputError(str(path), "tool", "a pointer calibration", repr(data.get("tool")))
    tip = numbers(required(data, "tip_mm", str(path)), (3,), str(path), "tip_mm")
    return tip, recorded_checks(data, str(path))


def read_tool_calibration(path: str | Path) -> np.ndarray:
    """Either kind of ``tool-calibration/1``, checked by its own reader: a guide tube's
    ``T_robot_marker_guide`` (4, 4) or a pointer's ``tip_mm`` (3,)."""
    data = read_json(path, (TOOL_CALIBRATION,))
    if data.get("tool") == "pointer":
        return read_pointer_file(path)[0]
    return read_tool_file(path)[0]
