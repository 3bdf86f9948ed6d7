"""``tracked-poses/1``: the tracker's poses of the reference and robot arrays, now
(``{"T_tracker_ref": 4x4, "T_tracker_robot_marker": 4x4}``, rows).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.files import read_json, write_json
from navigation.formats import TRACKED_POSES
from navigation.formats.fields import check_tracked, recorded_checks, rigid_matrix
from navigation.interlocks import RecordedCheck


def read_tracked_file(
    path: str | Path,
) -> tuple[np.ndarray, np.ndarray, list[RecordedCheck]]:
    """``(T_tracker_ref, T_tracker_robot_marker)`` and the checks a tracked file records (the
    one reader: the tracking now and after the move alike)."""
    data = read_json(path, (TRACKED_POSES,))
    poses = []
    for key in ("T_tracker_ref", "T_tracker_robot_marker"):
        poses.append(rigid_matrix(data, key, str(path)))
        check_tracked(poses[-1], str(path), key)
    return poses[0], poses[1], recorded_checks(data, str(path))


def write_tracked(
    path: str | Path, T_tracker_ref: np.ndarray, T_tracker_robot_marker: np.ndarray
) -> Path:
    """Write a ``tracked-poses/1`` file atomically."""
    return write_json(
        path,
        {
            "format": TRACKED_POSES,
            "T_tracker_ref": T_tracker_ref.tolist(),
            "T_tracker_robot_marker": T_tracker_robot_marker.tolist(),
        },
    )
