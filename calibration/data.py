"""The calibration CSV files (DESIGN section 6): commanded poses and laser-tracker shots.

``poses.csv``: ``pose_id,x_mm,y_mm,z_mm,alpha_deg,beta_deg,gamma_deg`` (+ optional
``q1_mm..q6_mm``), the commanded ``T_home_platform``; pose_id 0 is home.
``measurements.csv``: ``pose_id,ball,x_mm,y_mm,z_mm`` in the laser frame, ball 1..3; several
rows for one (pose_id, ball) are repeated shots and are averaged.

Every error names the file, the line and the column, and what was expected.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.tolerances import TOL
from common.errors import InputError
from common.files import atomic_write, parse_number, read_csv

POSE_COLUMNS = ("pose_id", "x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")
Q_COLUMNS = tuple(f"q{i}_mm" for i in range(1, 7))
MEASUREMENT_COLUMNS = ("pose_id", "ball", "x_mm", "y_mm", "z_mm")


@dataclass(frozen=True)
class PoseTable:
    """Commanded poses.

    Attributes
    ----------
    pose_id : (K,) ndarray of int
    pose : (K, 6) ndarray
        ``T_home_platform`` as ``[x, y, z, alpha, beta, gamma]``, mm and rad.
    q_mm : (K, 6) ndarray or None
        Displacements the controller applied, when the file gives them.
    source : str
    """

    pose_id: np.ndarray
    pose: np.ndarray
    q_mm: np.ndarray | None
    source: str = "poses"

    def index_of(self, pose_id: int) -> int:
        """Row of a pose id."""
        return int(np.flatnonzero(self.pose_id == pose_id)[0])


@dataclass(frozen=True)
class BallTable:
    """Laser-tracker shots averaged per (pose, ball).

    Attributes
    ----------
    pose_id : (M,) ndarray of int
        Measured pose ids, ascending.
    balls : (M, B, 3) ndarray
        Mean ball centres in the laser frame, mm; NaN where a ball was not measured.
    shots : (M, 3) ndarray of int
        Number of shots per ball.
    spread_mm : (M, 3) ndarray
        RMS distance of the kept shots from their mean, mm (NaN with one shot).
    source : str
    dropped : list of str
        Outlying shots left out before averaging, each with its reason.
    disagree : dict of int to str
        Poses whose shots of a ball disagree beyond the tracker's repeatability (shots of
        another pose under this id?): excluded by the measurement scheme, with the reason.
    """

    pose_id: np.ndarray
    balls: np.ndarray
    shots: np.ndarray
    spread_mm: np.ndarray
    source: str = "measurements"
    dropped: list = field(default_factory=list)
    disagree: dict = field(default_factory=dict)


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
    for n, row in enumerate(rows, start=2):
        if len(row) < len(header):
            raise InputError(f"{path}:{n}", "row", f"{len(header)} values", f"{len(row)}")
        pid = _integer(row[col["pose_id"]], path, n, "pose_id")
        ball = _integer(row[col["ball"]], path, n, "ball")
        if ball < 1:
            raise InputError(f"{path}:{n}", "ball", "a ball number 1, 2, 3, ...", str(ball))
        xyz = [parse_number(row[col[c]], path, n, c) for c in ("x_mm", "y_mm", "z_mm")]
        shots.setdefault((pid, ball), []).append(xyz)
    if not shots:
        raise InputError(str(path), "rows", "at least one measurement", "none")
    pose_ids = np.array(sorted({pid for pid, _ in shots}))
    n_balls = max(3, max(ball for _, ball in shots))
    balls = np.full((len(pose_ids), n_balls, 3), np.nan)
    count = np.zeros((len(pose_ids), n_balls), dtype=int)
    spread = np.full((len(pose_ids), n_balls), np.nan)
    row_of = {pid: k for k, pid in enumerate(pose_ids)}
    sigma = repeatability(shots)
    dropped, disagree = [], {}
    for (pid, ball), xyz in sorted(shots.items()):
        pts = np.array(xyz)
        k = row_of[pid]
        if len(pts) >= 3 and np.isfinite(sigma):
            # Shots checked before they are averaged: one far from the others' median is
            # dropped; shots that disagree among themselves exclude the pose.
            d = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
            far = d > SHOT_OUTLIER_SIGMAS * sigma * np.sqrt(3.0)
            if far.sum() == 1:
                dropped.append(
                    f"pose_id {pid} ball {ball}: a shot {d[far][0]:.3f} mm from the others "
                    f"(repeatability {sigma:.4f} mm per axis) dropped"
                )
                pts = pts[~far]
            elif far.sum() > 1:
                disagree[pid] = (
                    f"the shots of ball {ball} disagree (up to {d.max():.3f} mm apart, the "
                    f"tracker repeats to {sigma:.4f} mm per axis): shots of another pose under "
                    "this pose_id?"
                )
        elif len(pts) == 2 and np.isfinite(sigma):
            gap = float(np.linalg.norm(pts[0] - pts[1]))
            if gap > SHOT_OUTLIER_SIGMAS * sigma * np.sqrt(6.0):
                disagree[pid] = (
                    f"the two shots of ball {ball} are {gap:.3f} mm apart (the tracker repeats "
                    f"to {sigma:.4f} mm per axis)"
                )
        balls[k, ball - 1] = pts.mean(axis=0)
        count[k, ball - 1] = len(pts)
        if len(pts) > 1:
            spread[k, ball - 1] = np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1)))
    return BallTable(pose_ids, balls, count, spread, str(path), dropped, disagree)


SHOT_OUTLIER_SIGMAS = (
    TOL.shot_outlier_sigmas
)  # a shot this many repeatability sigmas (3D) from its ball's median


def repeatability(shots: dict[tuple[int, int], list[list[float]]]) -> float:
    """The tracker's per-axis repeatability from the data itself, robustly: the median over
    balls of each ball's unbiased per-axis shot variance, scaled by the median of its
    chi-square distribution (``dof = 3 (n - 1)``), so the outliers it is used to find do not
    inflate it (mm; NaN without repeated shots)."""
    from scipy.stats import chi2

    groups = [np.array(xyz) for xyz in shots.values() if len(xyz) >= 2]
    if not groups:
        return float("nan")
    ratios = []
    for pts in groups:
        dof = 3 * (len(pts) - 1)
        var = np.sum((pts - pts.mean(axis=0)) ** 2) / dof
        ratios.append(var / (chi2.median(dof) / dof))
    return float(np.sqrt(np.median(ratios)))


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
