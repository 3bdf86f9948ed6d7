"""The calibration room's file formats (see :mod:`common.formats`): the CSV files of
docs/design.md section 6.

``poses.csv``: ``pose_id,x_mm,y_mm,z_mm,alpha_deg,beta_deg,gamma_deg`` (+ optional
``q1_mm..q6_mm``), the commanded ``T_home_platform``; pose_id 0 is home.
``measurements.csv``: ``pose_id,ball,x_mm,y_mm,z_mm`` in the laser frame, ball 1..3; several
rows for one (pose_id, ball) are repeated shots and are averaged.

Every error names the file, the line and the column, and what was expected.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np

from calibration.data import BallTable, PoseTable, ball_table
from common.errors import InputError
from common.files import atomic_write, parse_number, read_csv
from common.formats import Format

POSE_COLUMNS = ("pose_id", "x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")
Q_COLUMNS = tuple(f"q{i}_mm" for i in range(1, 7))
MEASUREMENT_COLUMNS = ("pose_id", "ball", "x_mm", "y_mm", "z_mm")

FORMATS = [
    Format(
        "poses.csv: pose_id,x_mm,y_mm,z_mm,alpha_deg,beta_deg,gamma_deg[,q1_mm..q6_mm]",
        "csv",
        "calibration.formats:read_poses",
        "calibration.formats:write_poses",
        "the commanded poses of a laser-tracker session (pose 0: home)",
        columns=POSE_COLUMNS,
        names=("poses.csv", "validation_poses.csv"),
    ),
    Format(
        "measurements.csv: pose_id,ball,x_mm,y_mm,z_mm",
        "csv",
        "calibration.formats:read_measurements",
        "calibration.formats:write_measurements",
        "the fixture balls measured by the laser tracker, repeated shots as rows",
        columns=MEASUREMENT_COLUMNS,
        names=("measurements.csv", "validation_measurements.csv"),
    ),
]


def _integer(text: str, path: str | Path, line: int, column: str) -> int:
    value = parse_number(text, path, line, column)
    if value != int(value):
        raise InputError(f"{path}:{line}", column, "an integer", repr(text))
    return int(value)


def read_poses(path: str | Path) -> PoseTable:
    """Read ``poses.csv``.

    Raises
    ------
    InputError
        Missing columns, text or NaN in a number column, duplicate pose ids, no home pose.
    """
    header, rows = read_csv(path, POSE_COLUMNS)
    has_q = all(c in header for c in Q_COLUMNS)
    col = {c: header.index(c) for c in header}
    ids, poses, qs = [], [], []
    seen: dict[int, int] = {}
    for n, row in enumerate(rows, start=2):
        if len(row) < len(header):
            raise InputError(f"{path}:{n}", "row", f"{len(header)} values", f"{len(row)}")
        pid = _integer(row[col["pose_id"]], path, n, "pose_id")
        if pid in seen:
            raise InputError(
                f"{path}:{n}",
                "pose_id",
                "unique pose ids",
                f"{pid} again (first on line {seen[pid]})",
            )
        seen[pid] = n
        values = [parse_number(row[col[c]], path, n, c) for c in POSE_COLUMNS[1:]]
        ids.append(pid)
        poses.append(values)
        if has_q:
            qs.append([parse_number(row[col[c]], path, n, c) for c in Q_COLUMNS])
    if 0 not in seen:
        raise InputError(str(path), "pose_id", "a home pose with pose_id 0", "none")
    pose = np.array(poses, dtype=float)
    pose[:, 3:] = np.deg2rad(pose[:, 3:])
    order = np.argsort(ids)
    return PoseTable(
        pose_id=np.array(ids)[order],
        pose=pose[order],
        q_mm=np.array(qs)[order] if has_q else None,
        source=str(path),
    )


def read_measurements(path: str | Path) -> BallTable:
    """Read ``measurements.csv``, averaging repeated shots of the same (pose_id, ball).

    Raises
    ------
    InputError
        Missing columns, text or NaN in a number column, a ball outside 1..3, no rows.
    """
    header, rows = read_csv(path, MEASUREMENT_COLUMNS)
    col = {c: header.index(c) for c in header}
    shots: dict[tuple[int, int], list[list[float]]] = {}
    seen: dict[tuple[int, int, float, float, float], int] = {}
    repeated: list[str] = []
    for n, row in enumerate(rows, start=2):
        if len(row) < len(header):
            raise InputError(f"{path}:{n}", "row", f"{len(header)} values", f"{len(row)}")
        pid = _integer(row[col["pose_id"]], path, n, "pose_id")
        ball = _integer(row[col["ball"]], path, n, "ball")
        if ball < 1:
            raise InputError(f"{path}:{n}", "ball", "a ball number 1, 2, 3, ...", str(ball))
        xyz = [parse_number(row[col[c]], path, n, c) for c in ("x_mm", "y_mm", "z_mm")]
        # Two real shots never agree to the last digit: a row pasted twice would count as
        # two shots and make the tracker look more repeatable than it is.
        key = (pid, ball, *xyz)
        if key in seen:
            repeated.append(
                f"pose_id {pid} ball {ball}: line {n} repeats line {seen[key]} exactly (a row "
                "pasted twice?): counted once"
            )
            continue
        seen[key] = n
        shots.setdefault((pid, ball), []).append(xyz)
    if not shots:
        raise InputError(str(path), "rows", "at least one measurement", "none")
    table = ball_table(shots, str(path))
    return dataclasses.replace(table, dropped=_summarised(repeated) + table.dropped)


def _summarised(notes: list[str], shown: int = 3) -> list[str]:
    """The first few notes, and how many more there were (a whole file pasted twice is one
    mistake, not hundreds of warnings)."""
    if len(notes) <= shown:
        return notes
    return [*notes[:shown], f"... and {len(notes) - shown} more repeated rows, counted once"]


def write_poses(
    path: str | Path, pose_id: np.ndarray, pose: np.ndarray, q_mm: np.ndarray | None = None
) -> Path:
    """Write ``poses.csv`` (degrees at the boundary) atomically."""
    header = list(POSE_COLUMNS) + (list(Q_COLUMNS) if q_mm is not None else [])

    def write(f) -> None:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for k, pid in enumerate(pose_id):
            values = [*pose[k, :3], *np.rad2deg(pose[k, 3:])]
            if q_mm is not None:
                values += list(q_mm[k])
            w.writerow([int(pid), *(f"{v:.9f}" for v in values)])

    return atomic_write(path, write)


def write_measurements(path: str | Path, rows: np.ndarray, decimals: int = 6) -> Path:
    """Write ``measurements.csv`` from rows ``(pose_id, ball, x_mm, y_mm, z_mm)`` atomically.

    ``decimals`` of a millimetre: 6 (1 nm) is far below any tracker's noise.
    """

    def write(f) -> None:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(MEASUREMENT_COLUMNS)
        for pid, ball, x, y, z in rows:
            w.writerow([int(pid), int(ball), *(f"{v:.{decimals}f}" for v in (x, y, z))])

    return atomic_write(path, write)
