"""Navigation file formats: named points CSV, tracked poses and tool calibration JSON.

- points: ``name,x_mm,y_mm,z_mm`` (fiducials in ct or in ref, targets);
- ``tracked-poses/1``: ``{"T_tracker_ref": 4x4, "T_tracker_robot_marker": 4x4}`` rows;
- ``tool-calibration/1``: ``{"T_robot_marker_guide": 4x4}``, the guide tube in the robot
  marker array's frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robot.errors import InputError
from robot.files import parse_number, read_csv, read_json, write_json

TRACKED_FORMAT = "tracked-poses/1"
TOOL_FORMAT = "tool-calibration/1"


def read_points(path: str | Path) -> dict[str, np.ndarray]:
    """Named points from ``name,x_mm,y_mm,z_mm``.

    Raises
    ------
    InputError
        Missing columns, a non-number (line and column named), a duplicate name.
    """
    need = ("name", "x_mm", "y_mm", "z_mm")
    header, rows = read_csv(path, need)
    col = {c: header.index(c) for c in need}
    out: dict[str, np.ndarray] = {}
    for n, row in enumerate(rows, start=2):
        if len(row) < len(header):
            raise InputError(f"{path}:{n}", "row", f"{len(header)} values", str(len(row)))
        name = row[col["name"]].strip()
        if name in out:
            raise InputError(f"{path}:{n}", "name", "unique point names", repr(name))
        out[name] = np.array([parse_number(row[col[c]], path, n, c) for c in need[1:]])
    return out


def write_points(path: str | Path, points: dict[str, np.ndarray]) -> Path:
    from robot.files import write_text

    rows = ["name,x_mm,y_mm,z_mm"] + [
        f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for n, p in points.items()
    ]
    return write_text(path, "\n".join(rows) + "\n")


def _matrix(data: dict, key: str, source: str) -> np.ndarray:
    try:
        T = np.array(data[key], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputError(source, key, "a 4x4 matrix (rows)", "missing or malformed") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(source, key, "a 4x4 matrix of finite numbers", f"shape {T.shape}")
    R = T[:3, :3]
    if not (
        np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        and np.linalg.det(R) > 0
        and np.allclose(T[3], [0, 0, 0, 1])
    ):
        raise InputError(
            source, key, "a rigid transform (orthonormal rotation, det +1)", "not rigid"
        )
    return T


def read_tracked(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(T_tracker_ref, T_tracker_robot_marker)`` from a ``tracked-poses/1`` file."""
    data = read_json(path, (TRACKED_FORMAT,))
    return (
        _matrix(data, "T_tracker_ref", str(path)),
        _matrix(data, "T_tracker_robot_marker", str(path)),
    )


def write_tracked(
    path: str | Path, T_tracker_ref: np.ndarray, T_tracker_robot_marker: np.ndarray
) -> Path:
    return write_json(
        path,
        {
            "format": TRACKED_FORMAT,
            "T_tracker_ref": T_tracker_ref.tolist(),
            "T_tracker_robot_marker": T_tracker_robot_marker.tolist(),
        },
    )


def read_tool(path: str | Path) -> np.ndarray:
    """``T_robot_marker_guide`` from a ``tool-calibration/1`` file."""
    return _matrix(read_json(path, (TOOL_FORMAT,)), "T_robot_marker_guide", str(path))


def write_tool(path: str | Path, T_robot_marker_guide: np.ndarray) -> Path:
    return write_json(
        path, {"format": TOOL_FORMAT, "T_robot_marker_guide": T_robot_marker_guide.tolist()}
    )


def read_registration(path: str | Path) -> np.ndarray:
    """``T_ref_ct`` (the ``T_moving_fixed`` of a ``registration/1`` file with fixed = ct)."""
    return _matrix(read_json(path, ("registration/1",)), "T_moving_fixed", str(path))
