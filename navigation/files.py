"""Navigation file formats: named points CSV, tracked poses and tool calibration JSON.

- points: ``name,x_mm,y_mm,z_mm`` (fiducials in ct or in ref, targets);
- ``tracked-poses/1``: ``{"T_tracker_ref": 4x4, "T_tracker_robot_marker": 4x4}`` rows;
- ``tool-calibration/1``: a guide tube (``"tool": "guide-tube"``, ``T_robot_marker_guide``
  4x4: the tube in the robot marker array's frame, origin at its tip, z along it; optional
  ``axis``, a unit vector equal to its z) or a pointer (``"tool": "pointer"``, ``tip_mm`` in
  its marker frame, ``pivot_mm`` in the tracker frame, ``rms_mm``). Files without ``"tool"``
  are guide tubes.
- NDI tracked-pose CSV: ``frame,q0,qx,qy,qz,tx_mm,ty_mm,tz_mm`` (scalar-first quaternion,
  ``T_tracker_marker``), optional ``tool`` column naming the tracked tool of each row.
- Every JSON file here may carry ``"checks": [{"name", "passed", ...}]``; guidance refuses
  to use a file with a failed check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from common.errors import InputError
from common.files import parse_number, read_csv, read_json, write_json
from navigation.formats import REGISTRATION, TOOL_CALIBRATION, TRACKED_POSES

TRACKED_FORMAT = TRACKED_POSES
TOOL_FORMAT = TOOL_CALIBRATION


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
    from common.files import write_text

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
    return read_tracked_file(path)[:2]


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


NDI_COLUMNS = ("frame", "q0", "qx", "qy", "qz", "tx_mm", "ty_mm", "tz_mm")
QUATERNION_TOLERANCE = 1e-3


def read_ndi_poses(path: str | Path) -> tuple[list[str], list[str], np.ndarray]:
    """Tracked poses ``T_tracker_marker`` from an NDI-style CSV.

    Returns the frame labels, the tool of each row (``""`` without a ``tool`` column) and the
    poses (N, 4, 4).

    Raises
    ------
    InputError
        Missing columns, a non-number or NaN (line and column named), a quaternion that is not
        a unit one (NDI writes unit quaternions; another order or units give other norms).
    """
    header, rows = read_csv(path, NDI_COLUMNS)
    col = {c: header.index(c) for c in header}
    frames, tools, poses = [], [], []
    for n, row in enumerate(rows, start=2):
        if len(row) < len(header):
            raise InputError(f"{path}:{n}", "row", f"{len(header)} values", str(len(row)))
        v = {c: parse_number(row[col[c]], path, n, c) for c in NDI_COLUMNS[1:]}
        q = np.array([v["q0"], v["qx"], v["qy"], v["qz"]])
        if abs(np.linalg.norm(q) - 1.0) > QUATERNION_TOLERANCE:
            raise InputError(
                f"{path}:{n}",
                "q0,qx,qy,qz",
                "a unit quaternion (scalar first, NDI order)",
                f"norm {np.linalg.norm(q):.4f}",
            )
        R = Rotation.from_quat(q / np.linalg.norm(q), scalar_first=True).as_matrix()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [v["tx_mm"], v["ty_mm"], v["tz_mm"]]
        frames.append(row[col["frame"]].strip())
        tools.append(row[col["tool"]].strip() if "tool" in col else "")
        poses.append(T)
    return frames, tools, np.array(poses).reshape(-1, 4, 4)


def write_ndi_poses(
    path: str | Path,
    T_tracker_marker: np.ndarray,
    tools: list[str] | None = None,
    frames: list[int] | None = None,
) -> Path:
    """Write poses (N, 4, 4) as an NDI-style CSV (frames numbered from 1 unless given)."""
    from common.files import write_text

    q = Rotation.from_matrix(T_tracker_marker[:, :3, :3]).as_quat(scalar_first=True)
    head = "frame," + ("tool," if tools else "") + ",".join(NDI_COLUMNS[1:])
    lines = [head]
    for k, (qq, T) in enumerate(zip(q, T_tracker_marker, strict=True)):
        tool = f"{tools[k]}," if tools else ""
        frame = frames[k] if frames else k + 1
        values = ",".join(f"{x:.8f}" for x in qq) + "," + ",".join(f"{x:.6f}" for x in T[:3, 3])
        lines.append(f"{frame},{tool}{values}")
    return write_text(path, "\n".join(lines) + "\n")


def failed_checks(data: dict, source: str) -> list[str]:
    """Names of the checks a file records as failed (``"checks": [{"name", "passed"}]``)."""
    checks = data.get("checks", [])
    if not isinstance(checks, list):
        raise InputError(source, "checks", "a list of {name, passed}", type(checks).__name__)
    return [f"{source}: {c.get('name', '?')}" for c in checks if not c.get("passed", False)]


def read_tool_file(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """``T_robot_marker_guide`` and the failed checks of a guide-tube ``tool-calibration/1``.

    Raises
    ------
    InputError
        Not a guide tube, a malformed transform, an ``axis`` that is not a unit vector or not
        the transform's z.
    """
    data = read_json(path, (TOOL_FORMAT,))
    kind = data.get("tool", "guide-tube")
    if kind != "guide-tube":
        raise InputError(str(path), "tool", "a guide-tube calibration", repr(kind))
    T = _matrix(data, "T_robot_marker_guide", str(path))
    if "axis" in data:
        try:
            axis = np.array(data["axis"], dtype=float)
        except (TypeError, ValueError):
            axis = np.zeros(0)
        if axis.shape != (3,) or abs(np.linalg.norm(axis) - 1.0) > 1e-6:
            raise InputError(
                str(path), "axis", "a unit vector (3 numbers)", repr(data["axis"])[:40]
            )
        if np.linalg.norm(axis - T[:3, 2]) > 1e-6:
            raise InputError(
                str(path), "axis", "the z axis of T_robot_marker_guide", str(axis.tolist())
            )
    return T, failed_checks(data, str(path))


def read_tool(path: str | Path) -> np.ndarray:
    """``T_robot_marker_guide`` from a guide-tube ``tool-calibration/1`` file."""
    return read_tool_file(path)[0]


def write_tool(
    path: str | Path, T_robot_marker_guide: np.ndarray, extra: dict | None = None
) -> Path:
    """A guide-tube ``tool-calibration/1`` file (``extra``: provenance, rms, checks)."""
    return write_json(
        path,
        {
            "format": TOOL_FORMAT,
            "tool": "guide-tube",
            "T_robot_marker_guide": T_robot_marker_guide.tolist(),
            "tip_mm": T_robot_marker_guide[:3, 3].tolist(),
            "axis": T_robot_marker_guide[:3, 2].tolist(),
            **(extra or {}),
        },
    )


def write_pointer(path: str | Path, data: dict) -> Path:
    """A pointer ``tool-calibration/1`` file (``tip_mm``, ``pivot_mm``, ``rms_mm``, ...)."""
    return write_json(path, {"format": TOOL_FORMAT, "tool": "pointer", **data})


def read_pointer(path: str | Path) -> np.ndarray:
    """A pointer's ``tip_mm`` (marker frame) from its ``tool-calibration/1`` file."""
    data = read_json(path, (TOOL_FORMAT,))
    if data.get("tool") != "pointer":
        raise InputError(str(path), "tool", "a pointer calibration", repr(data.get("tool")))
    try:
        tip = np.array(data["tip_mm"], dtype=float)
    except (KeyError, TypeError, ValueError):
        tip = np.zeros(0)
    if tip.shape != (3,) or not np.all(np.isfinite(tip)):
        raise InputError(
            str(path), "tip_mm", "3 finite numbers (mm)", repr(data.get("tip_mm"))[:40]
        )
    return tip


def read_registration(path: str | Path) -> np.ndarray:
    """``T_ref_ct`` (the ``T_moving_fixed`` of a ``registration/1`` file with fixed = ct)."""
    return read_registration_file(path)[0]


def read_registration_file(
    path: str | Path,
) -> tuple[np.ndarray, dict[str, np.ndarray], list[str]]:
    """``T_ref_ct``, the bone-fixed check points' positions in ref at registration
    (``check_points``: ``[{"name", "ref_mm"}]``), and the failed checks."""
    data = read_json(path, (REGISTRATION,))
    T = _matrix(data, "T_moving_fixed", str(path))
    points = {}
    for k, cp in enumerate(data.get("check_points", [])):
        try:
            p = np.array(cp["ref_mm"], dtype=float)
            name = str(cp["name"])
        except (KeyError, TypeError, ValueError):
            p, name = np.zeros(0), ""
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not name:
            raise InputError(
                str(path), f"check_points[{k}]", "{name, ref_mm: 3 numbers}", "malformed"
            )
        points[name] = p
    return T, points, failed_checks(data, str(path))


def read_tracked_file(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(T_tracker_ref, T_tracker_robot_marker)`` and the failed checks of a tracked file."""
    data = read_json(path, (TRACKED_FORMAT,))
    return (
        _matrix(data, "T_tracker_ref", str(path)),
        _matrix(data, "T_tracker_robot_marker", str(path)),
        failed_checks(data, str(path)),
    )
