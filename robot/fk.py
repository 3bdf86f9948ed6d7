"""Forward kinematics with the three seeds of the paper and the product: learned, home, previous."""

from __future__ import annotations

import numpy as np

from robot.errors import InputError
from robot.kinematics import FKResult, as_transforms, forward_kinematics_from
from robot.learned_seed import seed_network
from robot.model import StewartRobot

SEEDS = ("learned", "home")


def forward_kinematics(
    robot: StewartRobot,
    q: np.ndarray,
    seed: str | np.ndarray = "learned",
    fallback: bool = True,
) -> FKResult:
    """Platform poses relative to home from actuator displacements.

    Parameters
    ----------
    robot : StewartRobot
    q : (6,) or (N, 6) ndarray
        Actuator displacements, mm.
    seed : {"learned", "home"} or (4, 4) / (N, 4, 4) ndarray
        Newton's starting point: the learned guess (paper sec. III-A), home, or previous poses
        relative to home (e.g. the last commanded pose of a trajectory).
    fallback : bool
        Retry items that fail from their seed once from home (and from the learned guess when
        the seed was home), so a poor seed never turns a reachable pose into a failure.

    Returns
    -------
    FKResult
        Always a batch (N leading); check ``converged`` or call ``raise_if_failed``.

    Raises
    ------
    InputError
        If ``q`` is not (6,) or (N, 6) of finite numbers.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != 6:
        raise InputError("legs", "q_mm", "6 displacements per pose", f"shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InputError("legs", "q_mm", "finite numbers", "NaN or inf")
    n = len(q)
    if isinstance(seed, str):
        if seed not in SEEDS:
            raise InputError("seed", "seed", f"one of {SEEDS} or poses", repr(seed))
        T_seed = seed_network(robot).predict(q) if seed == "learned" else _identity(n)
    else:
        T_seed, _ = as_transforms(seed)
        T_seed = np.broadcast_to(T_seed, (n, 4, 4))
    result = forward_kinematics_from(robot, q, T_seed)
    failed = np.flatnonzero(~result.converged)
    if fallback and failed.size:
        retry_seed = (
            _identity(failed.size)
            if not isinstance(seed, str) or seed != "home"
            else seed_network(robot).predict(q[failed])
        )
        retry = forward_kinematics_from(robot, q[failed], retry_seed)
        T = result.T_home_platform.copy()
        converged, iterations = result.converged.copy(), result.iterations.copy()
        residual = result.residual_mm.copy()
        T[failed] = retry.T_home_platform
        converged[failed] = retry.converged
        iterations[failed] += retry.iterations
        residual[failed] = retry.residual_mm
        result = FKResult(T, converged, iterations, residual)
    return result


def _identity(n: int) -> np.ndarray:
    """n identity transforms, (n, 4, 4)."""
    T = np.zeros((n, 4, 4))
    T[:, [0, 1, 2, 3], [0, 1, 2, 3]] = 1.0
    return T
