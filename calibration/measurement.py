"""The measurement scheme (paper eqs. 2-10): three balls -> fixture frame -> platform motion.

Frame A is the frame the fixture's ``balls_mm`` are written in (a CMM report's frame, or the
paper's ball-ordered one: origin at ball 1, x toward ball 2, z along
``(ball2 - ball1) x (ball3 - ball1)``, y = z x x, :func:`fixture_frame`, which is one special
case). Each measured pose is fitted to ``balls_mm``: the best-fit rigid transform of the balls
(:func:`fit_fixture_pose`) is ``T_laser_fixture`` at home (A) and at each pose (A'). Building
the frame from the ball order instead would silently put any other frame into the fixture
transform, and the tube in the wrong place. The fixture's motion is ``M_k = inv(T_laser_fixture_0) @
T_laser_fixture_k`` and the platform's, through the design fixture transform ``N``
(``T_fixture_platform``), ``Y_k = inv(N) @ M_k @ N`` (paper eq. 5 for the rotation, eq. 10 for the
translation). The tracker's placement cancels: only relative motion is measured.

Every pose's three ball distances are checked against the fixture's ``balls_mm``: a mis-seated
or swapped ball is excluded with its reason. Measured poses are data: a pose outside a limit is
kept, with a warning.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from calibration.data import BallTable, PoseTable
from calibration.tolerances import TOL
from common.errors import InputError
from common.geometry import kabsch
from robot.limits import limit_state
from robot.model import StewartRobot
from robot.transforms import invert_transform, make_transform, pose_to_matrix

SEAT_TOLERANCE_MM = TOL.seat_mm


def fixture_frame(balls: np.ndarray) -> np.ndarray:
    """``T_laser_fixture`` from three ball centres (..., 3, 3) in the laser frame, (..., 4, 4)."""
    b1, b2, b3 = balls[..., 0, :], balls[..., 1, :], balls[..., 2, :]
    x = b2 - b1
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    z = np.cross(b2 - b1, b3 - b1)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=-1), b1)


def fit_fixture_pose(design_balls: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """``T_laser_fixture`` (..., 4, 4): the rigid transform that best maps the fixture's balls
    as designed (B, 3, in frame A) onto the measured ones (..., B, 3, laser frame).

    Least squares, proper rotations only, vectorised over the poses: the product's one rigid
    fit, :func:`common.geometry.kabsch`.
    """
    b = np.asarray(measured, float)
    a = np.broadcast_to(np.asarray(design_balls, float), b.shape)
    R, t, _, _ = kabsch(a, b)
    return make_transform(R, t)


def ball_distances(balls: np.ndarray) -> np.ndarray:
    """Distances of every pair of balls ``|b1b2|, |b1b3|, ..., |b2b3|, ...`` (..., B(B-1)/2),
    mm."""
    n = balls.shape[-2]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    return np.stack(
        [np.linalg.norm(balls[..., i, :] - balls[..., j, :], axis=-1) for i, j in pairs], axis=-1
    )


@dataclass(frozen=True)
class Exclusion:
    """A pose left out of the identification, with the reason."""

    pose_id: int
    reason: str


@dataclass(frozen=True)
class MeasuredMotions:
    """Measured relative motions of the included poses (home excluded from the arrays).

    Attributes
    ----------
    pose_id : (K,) ndarray of int
    pose_index : (K,) ndarray of int
        Rows of the pose table.
    M : (K, 4, 4) ndarray
        Fixture-frame motions from home.
    Y : (K, 4, 4) ndarray
        Platform motions through the design fixture transform (paper eq. 5, 10).
    excluded : list of Exclusion
    warnings : list of str
    ball_sigma_mm : float
        Estimated per-coordinate noise of one averaged ball position, mm.
    """

    pose_id: np.ndarray
    pose_index: np.ndarray
    M: np.ndarray
    Y: np.ndarray
    excluded: list[Exclusion] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    ball_sigma_mm: float = float("nan")


def _trim(shots: BallTable, n_balls: int) -> BallTable:
    """The table with exactly the fixture's number of balls (missing ones NaN, no shots)."""
    import dataclasses

    m, b = shots.balls.shape[:2]
    if b == n_balls:
        return shots
    balls = np.full((m, n_balls, 3), np.nan)
    count = np.zeros((m, n_balls), dtype=int)
    spread = np.full((m, n_balls), np.nan)
    keep = min(b, n_balls)
    balls[:, :keep], count[:, :keep] = shots.balls[:, :keep], shots.shots[:, :keep]
    spread[:, :keep] = shots.spread_mm[:, :keep]
    return dataclasses.replace(shots, balls=balls, shots=count, spread_mm=spread)


def _swap_hint(balls: np.ndarray, design: np.ndarray, tol: float) -> str:
    n = len(balls)
    for perm in itertools.permutations(range(n)) if n <= 5 else ():
        if perm == tuple(range(n)):
            continue
        if np.abs(ball_distances(balls[list(perm)]) - design).max() <= tol:
            moved = [k + 1 for k in range(n) if perm[k] != k]
            return f"; balls {' and '.join(map(str, moved))} look swapped"
    return ""


def measured_motions(
    robot: StewartRobot,
    poses: PoseTable,
    shots: BallTable,
    seat_tolerance_mm: float = SEAT_TOLERANCE_MM,
) -> MeasuredMotions:
    """Turn ball shots into measured platform motions, flagging bad poses.

    Raises
    ------
    InputError
        Home not measured (or not usable), or ball distances in the wrong unit.
    """
    design = ball_distances(robot.fixture_balls)
    n_balls = len(robot.fixture_balls)
    shots = _checked_units(shots, n_balls, design)
    usable, excluded = _usable_poses(poses, shots, n_balls, design, seat_tolerance_mm)
    measured_ids = {int(p) for p in shots.pose_id}
    unknown = sorted(measured_ids - {int(p) for p in poses.pose_id})
    warnings = [f"measurements of pose_id {p} have no commanded pose; ignored" for p in unknown]
    warnings += list(shots.dropped)
    if 0 not in usable:
        reason = next((e.reason for e in excluded if e.pose_id == 0), "not measured")
        raise InputError(shots.source, "pose_id 0", "a usable home measurement", reason)
    balls = robot.fixture_balls
    T_laser_fixture_0 = fit_fixture_pose(balls, shots.balls[usable[0]])
    ids = np.array([p for p in poses.pose_id if int(p) in usable and int(p) != 0], dtype=int)
    T = fit_fixture_pose(balls, shots.balls[[usable[int(p)] for p in ids]])
    M = invert_transform(T_laser_fixture_0) @ T
    N = robot.params.T_fixture_platform()
    Y = invert_transform(N) @ M @ N
    index = np.array([poses.index_of(int(p)) for p in ids], dtype=int)
    state = limit_state(robot, pose_to_matrix(poses.pose[index]))
    for k in np.flatnonzero(~state.ok):
        warnings.append(f"pose_id {ids[k]} is outside the robot's limits; kept (measured data)")
    return MeasuredMotions(
        ids, index, M, Y, excluded, warnings, _ball_sigma(shots, list(usable.values()), design)
    )


def _checked_units(shots: BallTable, n_balls: int, design: np.ndarray) -> BallTable:
    """The shots of the fixture's ``n_balls`` balls, refused when they number more balls or
    their distances are not the design's in mm (metres or micrometres given as mm)."""
    if shots.balls.shape[1] > n_balls and np.isfinite(shots.balls[:, n_balls:]).any():
        raise InputError(
            shots.source,
            "ball",
            f"ball numbers 1 to {n_balls} (the fixture's balls_mm)",
            f"ball {shots.balls.shape[1]}",
        )
    shots = _trim(shots, n_balls)
    complete = ~np.isnan(shots.balls).any(axis=(1, 2))
    if complete.any():
        ratio = np.median(ball_distances(shots.balls[complete]) / design)
        if not 0.9 < ratio < 1.1:
            hint = " (metres given as mm?)" if 5e-4 < ratio < 2e-3 else ""
            hint = " (micrometres given as mm?)" if 500 < ratio < 2000 else hint
            raise InputError(
                shots.source,
                "x_mm,y_mm,z_mm",
                "ball positions in mm matching the fixture's balls_mm",
                f"ball distances {ratio:.4g} times the design{hint}",
            )
    return shots


def _usable_poses(
    poses: PoseTable, shots: BallTable, n_balls: int, design: np.ndarray, seat_tolerance_mm: float
) -> tuple[dict[int, int], list[Exclusion]]:
    """The commanded poses whose shots can be used (pose_id -> shot row) and those excluded,
    each with its reason (not measured, shots that disagree, a ball missing, mis-seated)."""
    excluded: list[Exclusion] = []
    usable: dict[int, int] = {}
    measured_ids = {int(p): k for k, p in enumerate(shots.pose_id)}
    for pid in poses.pose_id:
        pid = int(pid)
        k = measured_ids.get(pid)
        if k is None:
            excluded.append(Exclusion(pid, "not measured"))
            continue
        if pid in shots.disagree:
            excluded.append(Exclusion(pid, shots.disagree[pid]))
            continue
        missing = [b + 1 for b in range(n_balls) if shots.shots[k, b] == 0]
        if missing:
            excluded.append(Exclusion(pid, f"ball {' and '.join(map(str, missing))} missing"))
            continue
        err = np.abs(ball_distances(shots.balls[k]) - design).max()
        if err > seat_tolerance_mm:
            excluded.append(
                Exclusion(
                    pid,
                    f"ball distances differ from the fixture design by {err:.3f} mm "
                    f"(tolerance {seat_tolerance_mm} mm): mis-seated or swapped ball"
                    + _swap_hint(shots.balls[k], design, seat_tolerance_mm),
                )
            )
            continue
        usable[pid] = k
    return usable, excluded


def _ball_sigma(shots: BallTable, rows: list[int], design: np.ndarray) -> float:
    """Per-coordinate noise of an averaged ball position, mm, from the data alone.

    With repeated shots: the pooled shot spread divided by sqrt(shots); otherwise the scatter
    of the ball distances about the design (a distance error carries two balls' noise).
    """
    spread = shots.spread_mm[rows]
    count = shots.shots[rows]
    if np.isfinite(spread).any():
        ok = np.isfinite(spread)
        # spread is the RMS 3D distance of n shots from their mean: n/(n-1) spread^2 / 3 is
        # an unbiased per-coordinate variance of one shot; the average of n shots has 1/n of it.
        per_shot_var = np.mean(spread[ok] ** 2 * count[ok] / (count[ok] - 1) / 3.0)
        return float(np.sqrt(per_shot_var / np.mean(count[ok])))
    d = ball_distances(shots.balls[rows]) - design
    return float(np.std(d) / np.sqrt(2.0))
