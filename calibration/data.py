"""The calibration data: commanded poses and laser-tracker shots averaged per ball.

The files they are read from (``poses.csv``, ``measurements.csv``) are in
:mod:`calibration.formats`; here are the tables and the shots' checks before averaging.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibration.tolerances import TOL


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


SHOT_OUTLIER_SIGMAS = (
    TOL.shot_outlier_sigmas
)  # a shot this many repeatability sigmas (3D) from its ball's median


def ball_table(shots: dict[tuple[int, int], list[list[float]]], source: str) -> BallTable:
    """Shots averaged per (pose, ball), checked before they are averaged.

    Parameters
    ----------
    shots : dict of (pose_id, ball) to list of [x, y, z]
        Every shot of each ball at each pose, laser frame, mm (ball numbered from 1).
    source : str
        Where the shots came from (the file), kept in the table.
    """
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
    return BallTable(pose_ids, balls, count, spread, source, dropped, disagree)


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
