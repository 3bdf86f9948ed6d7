"""NDI tracked-pose CSV: ``frame,q0,qx,qy,qz,tx_mm,ty_mm,tz_mm`` (scalar-first quaternion,
``T_tracker_marker``), optional ``tool`` column naming the tracked tool of each row.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from common.errors import InputError
from common.files import parse_number, read_csv, write_text
from navigation.formats import NDI_COLUMNS
from navigation.formats.fields import check_tracked

QUATERNION_TOLERANCE = 1e-3


def read_ndi_poses(path: str | Path) -> tuple[list[str], list[str], np.ndarray]:
    """Tracked poses ``T_tracker_marker`` from an NDI-style CSV.

    Returns the frame labels, the tool of each row (``""`` without a ``tool`` column) and the
    poses (N, 4, 4).

    Raises
    ------
    InputError
        Missing columns, a non-number or NaN (line and column named), a quaternion that is not
        a unit one (NDI writes unit quaternions; another order or units give other norms), a
        marker where no tracker sees one (metres?).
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
        check_tracked(T, f"{path}:{n}", "tx_mm,ty_mm,tz_mm")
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
    q = Rotation.from_matrix(T_tracker_marker[:, :3, :3]).as_quat(scalar_first=True)
    head = "frame," + ("tool," if tools else "") + ",".join(NDI_COLUMNS[1:])
    lines = [head]
    for k, (qq, T) in enumerate(zip(q, T_tracker_marker, strict=True)):
        tool = f"{tools[k]}," if tools else ""
        frame = frames[k] if frames else k + 1
        values = ",".join(f"{x:.8f}" for x in qq) + "," + ",".join(f"{x:.6f}" for x in T[:3, 3])
        lines.append(f"{frame},{tool}{values}")
    return write_text(path, "\n".join(lines) + "\n")
