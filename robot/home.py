"""The home pose, the platform pose at zero displacement (``T_base_home``), and the Newton
solve of the leg equations it comes from (shared with :mod:`robot.fk`).

Home is an FK solve of ``|R p_i + t - b_i| = l0_i`` from a geometric guess (no rotation, the
joint centroids aligned, the height from the legs' lengths at zero), cached per parameters.
The solve is Newton-Raphson with the analytic Jacobian in the compiled kernel of
:mod:`robot.newton_kernel`; see :mod:`robot.fk` for why it is not ``scipy.optimize.root``.
"""

from __future__ import annotations

import weakref
from functools import lru_cache

import numpy as np

from robot.errors import ForwardKinematicsError
from robot.model import KinematicParameters
from robot.tolerances import TOL
from robot.transforms import invert_transform, make_transform

FK_TOLERANCE_MM = TOL.fk_mm
FK_MAX_ITERATIONS = TOL.fk_iterations
# A Newton result further than this from home is another assembly mode, not our robot's pose.
ASSEMBLY_MODE_MAX_ANGLE = np.deg2rad(TOL.assembly_mode_deg)


def newton(
    params: KinematicParameters,
    lengths: np.ndarray,
    T_seed_base: np.ndarray,
    tol: float = FK_TOLERANCE_MM,
    max_iter: int = FK_MAX_ITERATIONS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Newton-Raphson on ``|R p_i + t - b_i| = l_i`` for a batch of leg-length vectors.

    Parameters
    ----------
    params : KinematicParameters
    lengths : (N, 6) ndarray
        Target leg lengths, mm.
    T_seed_base : (N, 4, 4) ndarray
        Initial platform poses in the base frame.
    tol, max_iter
        As in :func:`forward_kinematics`.

    Returns
    -------
    T_base_platform, converged, iterations, residual_mm
        (N, 4, 4), (N,) bool, (N,) int (Newton updates made), (N,) max leg residual (mm);
        poses that did not converge carry the last iterate.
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
    return make_transform(R, t), converged, iterations, residual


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
    T_all, converged, _, residual = newton(
        params, params.leg_length_at_zero[None], _design_seed(params)
    )
    if not converged[0]:
        raise ForwardKinematicsError(
            "home pose: forward kinematics at zero displacement did not converge "
            f"(residual {residual[0]:.3g} mm); the geometry is singular or inconsistent"
        )
    T = T_all[0]
    T.setflags(write=False)
    return T


# Per-object cache in front of the value cache: hashing the 48 parameters costs more than the
# single-pose FK budget allows.
_HOME_BY_OBJECT: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def home_pair(params: KinematicParameters) -> tuple[np.ndarray, np.ndarray]:
    """``(T_base_home, T_home_base)``, read-only, cached per parameters object."""
    pair = _HOME_BY_OBJECT.get(params)
    if pair is None:
        T = _home_cached(params.key())
        T_inv = invert_transform(T)
        T_inv.setflags(write=False)
        pair = _HOME_BY_OBJECT[params] = (T, T_inv)
    return pair


def home_pose(params: KinematicParameters) -> np.ndarray:
    """``T_base_home``: the platform pose at zero displacement, (4, 4), cached per parameters."""
    return home_pair(params)[0]
