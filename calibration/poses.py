"""Calibration pose sets: the paper's pattern and an observability-optimal selection.

The paper (sec. III-A): 24 translations in a "Union Jack" pattern (8 directions x 3 distances in
the platform plane) and 36 orientations on "Cones" (the platform normal tilted on cones about
home). Every pose is kept inside every limit (a pattern that would leave the workspace is
shrunk until it fits).

The observability-optimal set chooses N poses from a reachable candidate set to maximise the
observability index O1 (the geometric mean of the identifiable singular values): greedy
D-optimal selection in the 36-dimensional identifiable subspace (rank-6 determinant updates),
then Fedorov exchange passes.
"""

from __future__ import annotations

import numpy as np

from calibration.error_model import analytic_jacobian, motion_model
from calibration.identifiability import analyse, parameter_scales, row_weights
from robot.learned_seed import workspace_samples
from robot.limits import limit_state
from robot.model import StewartRobot
from robot.transforms import matrix_to_pose, pose_to_matrix, rotvec_to_matrix

UNION_JACK_DISTANCES_MM = (8.0, 16.0, 24.0)
CONE_TILTS_DEG = (6.0, 12.0, 18.0)
CONE_AZIMUTHS = 12


def _shrink_into_limits(robot: StewartRobot, pose: np.ndarray, margin: float) -> np.ndarray:
    """Scale each pose toward home until it is inside every limit with the margin."""
    out = pose.copy()
    for _ in range(60):
        bad = limit_state(robot, pose_to_matrix(out)).min_margin < margin
        if not bad.any():
            return out
        out[bad] *= 0.95
    return out


def union_jack(
    robot: StewartRobot, distances_mm=UNION_JACK_DISTANCES_MM, margin: float = 0.05
) -> np.ndarray:
    """The paper's 24 translations: 8 directions x 3 distances in the platform plane, (24, 6)."""
    poses = []
    for d in distances_mm:
        for k in range(8):
            a = k * np.pi / 4
            poses.append([d * np.cos(a), d * np.sin(a), 0.0, 0.0, 0.0, 0.0])
    return _shrink_into_limits(robot, np.array(poses), margin)


def cones(
    robot: StewartRobot,
    tilts_deg=CONE_TILTS_DEG,
    azimuths: int = CONE_AZIMUTHS,
    margin: float = 0.05,
) -> np.ndarray:
    """The paper's 36 orientations: the platform normal tilted on cones about home, (36, 6)."""
    poses = []
    for tilt in np.deg2rad(tilts_deg):
        for k in range(azimuths):
            a = 2 * np.pi * k / azimuths
            axis = np.array([-np.sin(a), np.cos(a), 0.0])
            R = rotvec_to_matrix(tilt * axis)[0]
            T = np.eye(4)
            T[:3, :3] = R
            poses.append(matrix_to_pose(T))
    return _shrink_into_limits(robot, np.array(poses), margin)


def paper_poses(robot: StewartRobot) -> np.ndarray:
    """Home followed by the paper's 24 translations and 36 orientations, (61, 6)."""
    return np.vstack([np.zeros(6), union_jack(robot), cones(robot)])


def candidate_poses(robot: StewartRobot, n: int, seed: int, margin: float = 0.05) -> np.ndarray:
    """Reachable candidates: workspace samples with every limit margin above ``margin``."""
    rng = np.random.default_rng(seed)
    pose, _ = workspace_samples(robot, 3 * n, rng)
    ok = limit_state(robot, pose_to_matrix(pose)).min_margin >= margin
    return pose[ok][:n]


def _pose_blocks(robot: StewartRobot, pose: np.ndarray) -> np.ndarray:
    """Per-pose scaled Jacobian blocks projected on the identifiable subspace, (K, 6, r)."""
    J = analytic_jacobian(robot, motion_model(robot, pose))
    ident = analyse(J)
    A = J * row_weights()[None, :, None] * parameter_scales()
    return A @ ident.identifiable


def optimal_poses(
    robot: StewartRobot, n: int, candidates: int = 1500, seed: int = 0, exchange_passes: int = 2
) -> np.ndarray:
    """Choose ``n`` poses maximising O1 from reachable candidates; home first, (n + 1, 6).

    Greedy D-optimal selection (each step adds the candidate with the largest
    ``log det(I + G A^-1 G^T)``), then exchange passes that swap a chosen pose for a candidate
    whenever the determinant grows.
    """
    pool = candidate_poses(robot, candidates, seed)
    G = _pose_blocks(robot, pool)
    r = G.shape[2]
    A = 1e-9 * np.eye(r)
    chosen: list[int] = []
    for _ in range(n):
        gain = _gains(G, np.linalg.inv(A))
        gain[chosen] = -np.inf
        best = int(np.argmax(gain))
        chosen.append(best)
        A += G[best].T @ G[best]
    for _ in range(exchange_passes):
        improved = False
        for slot in range(n):
            out = chosen[slot]
            A_minus = A - G[out].T @ G[out]
            gain = _gains(G, np.linalg.inv(A_minus + 1e-12 * np.eye(r)))
            gain[chosen] = -np.inf
            best = int(np.argmax(gain))
            _, keep = np.linalg.slogdet(np.eye(6) + G[out] @ np.linalg.solve(A_minus, G[out].T))
            if gain[best] > keep + 1e-9:
                chosen[slot] = best
                A = A_minus + G[best].T @ G[best]
                improved = True
        if not improved:
            break
    return np.vstack([np.zeros(6), pool[chosen]])


def _gains(G: np.ndarray, A_inv: np.ndarray) -> np.ndarray:
    """``log det(I_6 + G_c A^-1 G_c^T)`` for every candidate c."""
    S = G @ A_inv @ np.swapaxes(G, 1, 2) + np.eye(6)
    sign, logdet = np.linalg.slogdet(S)
    return np.where(sign > 0, logdet, -np.inf)


def pose_set_quality(robot: StewartRobot, pose: np.ndarray) -> tuple[int, float, float]:
    """Rank, O1 and condition number of a pose set (home row excluded from the Jacobian)."""
    body = pose[~np.all(pose == 0.0, axis=1)]
    ident = analyse(analytic_jacobian(robot, motion_model(robot, body)))
    return ident.rank, ident.observability_o1, ident.condition_number


def validation_poses(robot: StewartRobot, count: int = 60, seed: int = 1000) -> np.ndarray:
    """An independent validation set (home first): two thirds random poses over the reachable
    workspace (every limit, the +/-20 deg orientations included), one third guide-style moves
    (the tube put on random trajectories near its home line, tilted up to 15 deg, as guidance
    commands them)."""
    from robot.errors import UnreachableError
    from robot.guide import solve_guide_pose
    from robot.kinematics import home_pose

    rng = np.random.default_rng(seed)
    n_random = count - count // 3
    random_poses, _ = workspace_samples(robot, n_random, rng)
    T_tube = home_pose(robot.params) @ robot.guide.T_platform_guide()
    guide = []
    while len(guide) < count // 3:
        tilt = np.deg2rad(rng.uniform(0.0, 15.0))
        turn = rng.uniform(0.0, 2.0 * np.pi)
        local = np.array([np.sin(tilt) * np.cos(turn), np.sin(tilt) * np.sin(turn), np.cos(tilt)])
        direction = T_tube[:3, :3] @ local
        entry = T_tube[:3, 3] + 20.0 * T_tube[:3, 2] + rng.uniform(-8.0, 8.0, 3)
        try:
            guide.append(solve_guide_pose(robot, entry, direction, 20.0).pose)
        except UnreachableError:
            continue
    return np.vstack([np.zeros(6), random_poses, np.array(guide)])
