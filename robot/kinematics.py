"""Stewart kinematics: closed-form IK, analytic Jacobian, batched Newton-Raphson FK.

Leg i joins base joint ``b_i`` to platform joint ``p_i``; for ``T_base_platform = (R, t)`` its
length is ``l_i = |R p_i + t - b_i|`` and the actuator displacement ``q_i = l_i - l0_i``
(DESIGN section 4). Poses the user sees are relative to home, ``T_home_platform``, where home is
the platform pose at ``q = 0``; ``T_base_platform = T_base_home @ T_home_platform``.

FK is Newton-Raphson on the six leg equations with the analytic Jacobian (rows
``[u_i, (R p_i) x u_i]`` against the platform twist ``[v, omega]`` in the base frame), in the
compiled kernel of :mod:`robot.newton_kernel`. It is written here, not with
``scipy.optimize.root``, because it runs over thousands of leg vectors in one call (scipy's
root solves one system per Python call, ~100x slower; see ``benchmarks/``).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from robot.errors import ForwardKinematicsError
from robot.model import KinematicParameters, StewartRobot
from robot.transforms import invert_transform, make_transform, matrix_to_pose

FK_TOLERANCE_MM = 1e-10
FK_MAX_ITERATIONS = 30
# A Newton result further than this from home is another assembly mode, not our robot's pose.
ASSEMBLY_MODE_MAX_ANGLE = np.deg2rad(75.0)


def as_transforms(T: np.ndarray) -> tuple[np.ndarray, bool]:
    """Return transforms as a (N, 4, 4) batch and whether the input was a single (4, 4)."""
    T = np.asarray(T, dtype=float)
    if T.shape == (4, 4):
        return T[None], True
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"transforms: expected shape (4, 4) or (N, 4, 4), got {T.shape}")
    return T, False


def leg_vectors(params: KinematicParameters, T_base_platform: np.ndarray) -> np.ndarray:
    """Leg vectors ``R p_i + t - b_i`` from base to platform joint, base frame, mm.

    Parameters
    ----------
    params : KinematicParameters
    T_base_platform : (N, 4, 4) ndarray

    Returns
    -------
    (N, 6, 3) ndarray
    """
    R = T_base_platform[:, :3, :3]
    t = T_base_platform[:, :3, 3]
    return np.einsum("nij,kj->nki", R, params.platform_joints) + t[:, None, :] - params.base_joints


def leg_lengths(params: KinematicParameters, T_base_platform: np.ndarray) -> np.ndarray:
    """Leg lengths ``l_i``, mm, (N, 6), for platform poses in the base frame (N, 4, 4)."""
    return np.linalg.norm(leg_vectors(params, T_base_platform), axis=2)


def ik_jacobian(params: KinematicParameters, T_base_platform: np.ndarray) -> np.ndarray:
    """Analytic Jacobian of the leg lengths against the platform twist, (N, 6, 6).

    ``dl = J @ [v; omega]`` with ``v`` the velocity of the platform origin (mm) and ``omega``
    the angular velocity (rad), both in the base frame: row i is ``[u_i, (R p_i) x u_i]``,
    ``u_i`` the unit leg vector.
    """
    R = T_base_platform[:, :3, :3]
    Rp = np.einsum("nij,kj->nki", R, params.platform_joints)
    legs = Rp + T_base_platform[:, None, :3, 3] - params.base_joints
    u = legs / np.linalg.norm(legs, axis=2, keepdims=True)
    return np.concatenate([u, np.cross(Rp, u)], axis=2)


@dataclass(frozen=True)
class NewtonResult:
    """Raw result of the batched Newton solve, base frame."""

    T_base_platform: np.ndarray  # (N, 4, 4)
    converged: np.ndarray  # (N,) bool
    iterations: np.ndarray  # (N,) int, Newton updates made
    residual_mm: np.ndarray  # (N,) max |l_i(T) - l_i|, mm


def solve_leg_equations(
    params: KinematicParameters,
    lengths: np.ndarray,
    T_seed_base: np.ndarray,
    tol: float = FK_TOLERANCE_MM,
    max_iter: int = FK_MAX_ITERATIONS,
) -> NewtonResult:
    """Newton-Raphson on ``|R p_i + t - b_i| = l_i`` for a batch of leg-length vectors.

    Parameters
    ----------
    params : KinematicParameters
    lengths : (N, 6) ndarray
        Target leg lengths, mm.
    T_seed_base : (N, 4, 4) ndarray
        Initial platform poses in the base frame.
    tol : float
        Convergence bound on the largest leg-length residual, mm.
    max_iter : int
        Largest number of Newton updates.

    Returns
    -------
    NewtonResult
        Poses that did not converge carry the last iterate and ``converged == False``.
    """
    lengths = np.ascontiguousarray(lengths, dtype=float)
    n = lengths.shape[0]
    R = np.ascontiguousarray(T_seed_base[:, :3, :3], dtype=float)
    t = np.ascontiguousarray(T_seed_base[:, :3, 3], dtype=float)
    converged = np.zeros(n, dtype=np.bool_)
    iterations = np.zeros(n, dtype=np.int64)
    residual = np.full(n, np.inf)
    # Imported on first use (numba costs ~0.15 s): commands that never solve FK skip it.
    from robot.newton_kernel import newton_legs

    newton_legs(
        params.base_joints,
        params.platform_joints,
        lengths,
        R,
        t,
        float(tol),
        int(max_iter),
        converged,
        iterations,
        residual,
    )
    return NewtonResult(make_transform(R, t), converged, iterations, residual)


def _design_seed(params: KinematicParameters) -> np.ndarray:
    """A geometric first guess of home: no rotation, centroids aligned, height from l0."""
    offset = params.base_joints.mean(axis=0) - params.platform_joints.mean(axis=0)
    radial = params.platform_joints + offset - params.base_joints
    horizontal = np.sum(radial[:, :2] ** 2, axis=1)
    height = np.sqrt(np.maximum(params.leg_length_at_zero**2 - horizontal, 1.0)).mean()
    t = offset + np.array([0.0, 0.0, height - radial[:, 2].mean()])
    return make_transform(np.eye(3), t)[None]


@lru_cache(maxsize=256)
def _home_cached(key: bytes) -> np.ndarray:
    params = KinematicParameters.from_vector(np.frombuffer(key, dtype=float))
    result = solve_leg_equations(params, params.leg_length_at_zero[None], _design_seed(params))
    if not result.converged[0]:
        raise ForwardKinematicsError(
            "home pose: forward kinematics at zero displacement did not converge "
            f"(residual {result.residual_mm[0]:.3g} mm); the geometry is singular or inconsistent"
        )
    T = result.T_base_platform[0]
    T.setflags(write=False)
    return T


# Per-object cache in front of the value cache: hashing the 48 parameters costs more than the
# single-pose FK budget allows.
_HOME_BY_OBJECT: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _home_pair(params: KinematicParameters) -> tuple[np.ndarray, np.ndarray]:
    pair = _HOME_BY_OBJECT.get(params)
    if pair is None:
        T = _home_cached(params.key())
        T_inv = invert_transform(T)
        T_inv.setflags(write=False)
        pair = _HOME_BY_OBJECT[params] = (T, T_inv)
    return pair


def home_pose(params: KinematicParameters) -> np.ndarray:
    """``T_base_home``: the platform pose at zero displacement, (4, 4), cached per parameters."""
    return _home_pair(params)[0]


def inverse_kinematics(robot: StewartRobot, T_home_platform: np.ndarray) -> np.ndarray:
    """Closed-form IK: actuator displacements for poses relative to home.

    Parameters
    ----------
    robot : StewartRobot
    T_home_platform : (4, 4) or (N, 4, 4) ndarray
        Platform poses relative to home (translation mm).

    Returns
    -------
    (6,) or (N, 6) ndarray
        Displacements ``q_i = l_i - l0_i``, mm.
    """
    T, single = as_transforms(T_home_platform)
    T_base_platform = home_pose(robot.params) @ T
    q = robot.displacements_for(leg_lengths(robot.params, T_base_platform))
    return q[0] if single else q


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


def forward_kinematics_from(
    robot: StewartRobot,
    q: np.ndarray,
    T_seed_home: np.ndarray,
    tol: float = FK_TOLERANCE_MM,
    max_iter: int = FK_MAX_ITERATIONS,
) -> FKResult:
    """FK from explicit seeds (home, a previous pose, or the learned guess).

    Parameters
    ----------
    robot : StewartRobot
    q : (N, 6) ndarray
        Actuator displacements, mm.
    T_seed_home : (N, 4, 4) ndarray
        Seed poses relative to home.
    tol, max_iter
        See :func:`solve_leg_equations`.

    Returns
    -------
    FKResult
        A pose that is not a solution, or a solution in another assembly mode (more than
        75 deg from home, or the platform through the base), is marked not converged.
    """
    params = robot.params
    lengths = robot.leg_lengths_for(q)
    T_base_home = home_pose(params)
    result = solve_leg_equations(params, lengths, T_base_home @ T_seed_home, tol, max_iter)
    T_home_platform = _home_pair(params)[1] @ result.T_base_platform
    converged = result.converged & _same_assembly_mode(T_home_platform, result.T_base_platform)
    converged &= lengths.min(axis=1) > 0.0
    return FKResult(T_home_platform, converged, result.iterations, result.residual_mm)


def _same_assembly_mode(T_home_platform: np.ndarray, T_base_platform: np.ndarray) -> np.ndarray:
    """True where the pose is in the robot's working assembly mode.

    That is: within 75 deg of home, and the platform on the positive-z side of the base (base z
    points from the base toward the platform, DESIGN section 3).
    """
    R = T_home_platform
    cos_angle = (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0) / 2.0
    return (cos_angle > np.cos(ASSEMBLY_MODE_MAX_ANGLE)) & (T_base_platform[:, 2, 3] > 0.0)
