"""Forward kinematics: the one FK module (entry point :func:`forward_kinematics`, result
:class:`FKResult`); the Newton solve and the home pose it is relative to are
:mod:`robot.home`'s.

FK is Newton-Raphson on the six leg equations ``|R p_i + t - b_i| = l_i`` with the analytic
Jacobian (rows ``[u_i, (R p_i) x u_i]`` against the platform twist ``[v, omega]`` in the base
frame), in the compiled kernel of :mod:`robot.newton_kernel`, seeded by the learned guess
(paper sec. III-A), home, or previous poses. It is written here, not with
``scipy.optimize.root``, because it runs over thousands of leg vectors in one call (scipy's
root solves one system per Python call, ~100x slower; see ``benchmarks/``).

The robot room's imports run one way: ``transforms``, ``model`` <- ``home`` <- ``kinematics``
<- ``limits`` <- ``workspace`` <- ``learned_seed`` <- ``fk`` (``tests/test_layering.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import InputError
from robot.errors import ForwardKinematicsError
from robot.home import (
    ASSEMBLY_MODE_MAX_ANGLE,
    FK_MAX_ITERATIONS,
    FK_TOLERANCE_MM,
    home_pair,
    home_pose,
    newton,
)
from robot.learned_seed import seed_network
from robot.model import StewartRobot
from robot.transforms import as_transforms, matrix_to_pose

SEEDS = ("learned", "home")


@dataclass(frozen=True)
class FKResult:
    """Forward kinematics of a batch of displacement vectors.

    Attributes
    ----------
    T_home_platform : (N, 4, 4) ndarray
        Platform poses relative to home.
    converged : (N,) ndarray of bool
        Newton converged to ``tol`` in our assembly mode.
    iterations : (N,) ndarray of int
        Newton updates made.
    residual_mm : (N,) ndarray
        Largest leg-length residual at the returned pose, mm.
    """

    T_home_platform: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    residual_mm: np.ndarray

    @property
    def pose(self) -> np.ndarray:
        """Pose vectors relative to home, (N, 6): mm and rad (ZYX)."""
        return matrix_to_pose(self.T_home_platform)

    def raise_if_failed(self, what: str = "forward kinematics") -> None:
        """Raise :class:`ForwardKinematicsError` naming the first failed item, if any."""
        failed = np.flatnonzero(~self.converged)
        if failed.size:
            k = failed[0]
            raise ForwardKinematicsError(
                f"{what}: {failed.size} of {self.converged.size} leg vectors have no pose "
                f"(first: item {k}, residual {self.residual_mm[k]:.3g} mm after "
                f"{self.iterations[k]} iterations)"
            )


def forward_kinematics(
    robot: StewartRobot,
    q: np.ndarray,
    seed: str | np.ndarray = "learned",
    fallback: bool = True,
    tol: float = FK_TOLERANCE_MM,
    max_iter: int = FK_MAX_ITERATIONS,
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
        ``False``: exactly one Newton solve from the given seeds.
    tol : float
        Convergence bound on the largest leg-length residual, mm.
    max_iter : int
        Largest number of Newton updates.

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
    result = _solve_from(robot, q, T_seed, tol, max_iter)
    failed = np.flatnonzero(~result.converged)
    if fallback and failed.size:
        retry_seed = (
            _identity(failed.size)
            if not isinstance(seed, str) or seed != "home"
            else seed_network(robot).predict(q[failed])
        )
        retry = _solve_from(robot, q[failed], retry_seed, tol, max_iter)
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


def _solve_from(
    robot: StewartRobot, q: np.ndarray, T_seed_home: np.ndarray, tol: float, max_iter: int
) -> FKResult:
    """FK from explicit seeds (relative to home), (N, 6) ``q``: a pose that is not a solution,
    or a solution in another assembly mode (more than 75 deg from home, or the platform
    through the base), is marked not converged."""
    params = robot.params
    lengths = robot.leg_lengths_for(q)
    T_base_home = home_pose(params)
    T_base, ok, iterations, residual = newton(
        params, lengths, T_base_home @ T_seed_home, tol, max_iter
    )
    T_home_platform = home_pair(params)[1] @ T_base
    converged = ok & _same_assembly_mode(T_home_platform, T_base) & (lengths.min(axis=1) > 0.0)
    return FKResult(T_home_platform, converged, iterations, residual)


def _same_assembly_mode(T_home_platform: np.ndarray, T_base_platform: np.ndarray) -> np.ndarray:
    """True where the pose is in the robot's working assembly mode.

    That is: within 75 deg of home, and the platform on the positive-z side of the base (base z
    points from the base toward the platform, docs/design.md section 3).
    """
    R = T_home_platform
    cos_angle = (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0) / 2.0
    return (cos_angle > np.cos(ASSEMBLY_MODE_MAX_ANGLE)) & (T_base_platform[:, 2, 3] > 0.0)
