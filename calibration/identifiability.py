"""Identifiability of the 48 parameters from relative measurements (beyond the paper).

With relative measurements the Jacobian has rank 36, not 48 (docs/design.md section 5):

- moving all six base joints by one rigid motion changes no relative motion (6 directions:
  the base frame's placement is unobservable);
- a rigid change of the platform frame (all platform joints moved rigidly) trades against the
  fixture transform (6 more: only the joints *and* the fixture together are observable).

This module scales the Jacobian so its entries are commensurate (rows: mm and rad x 50 mm;
columns: per-parameter scales of 1 mm, 0.01 rad, 0.001 for actuator scales), reports its rank,
singular values, the observability index O1 (Borm & Menq 1991), the gauge directions named in
words, and the identifiable subspace used to fix the gauge (minimum-norm: parameter updates
orthogonal, in the scaled metric, to the 12 gauge directions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.tolerances import TOL
from robot.model import N_ACTUATOR_SCALES, N_PARAMETERS, parameter_names

ROTATION_LENGTH_MM = 50.0
ANGLE_SCALE_RAD = 0.01
ACTUATOR_SCALE = 1e-3
RANK_TOLERANCE = TOL.rank
EXPECTED_RANK_48 = 36  # relative measurements (docs/design.md section 5)
EXPECTED_RANK_EXTENDED = EXPECTED_RANK_48 + 6  # the actuator scales are all identifiable


def expected_rank(extended: bool) -> int:
    """The identifiable rank of the 48-parameter model, or of the 54 with actuator scales."""
    return EXPECTED_RANK_EXTENDED if extended else EXPECTED_RANK_48


def all_parameter_names(extended: bool) -> list[str]:
    """Names of the 48 (or 54, with ``s1..s6`` actuator scales) parameters."""
    scales = [f"s{i}_scale" for i in range(1, N_ACTUATOR_SCALES + 1)]
    return parameter_names() + (scales if extended else [])


def parameter_scales(extended: bool = False) -> np.ndarray:
    """Typical size of each parameter (mm, rad, or dimensionless), (48,) or (54,)."""
    scales = np.array([ANGLE_SCALE_RAD if n.endswith("_rad") else 1.0 for n in parameter_names()])
    return (
        np.concatenate([scales, np.full(N_ACTUATOR_SCALES, ACTUATOR_SCALE)]) if extended else scales
    )


def row_weights() -> np.ndarray:
    """Row weights of one pose's 6-vector error: translation mm, rotation rad x 50 mm."""
    return np.array([1.0, 1.0, 1.0, ROTATION_LENGTH_MM, ROTATION_LENGTH_MM, ROTATION_LENGTH_MM])


def scaled_jacobian(J: np.ndarray) -> np.ndarray:
    """Stack (K, 6, P) into the commensurate (6K, P) matrix used for identifiability."""
    P = J.shape[2]
    return (J * row_weights()[None, :, None] * parameter_scales(P > N_PARAMETERS)).reshape(-1, P)


@dataclass(frozen=True)
class Identifiability:
    """Rank analysis of the scaled Jacobian.

    Attributes
    ----------
    rank : int
    singular_values : (P,) ndarray
        Of the scaled Jacobian, descending.
    observability_o1 : float
        ``(sigma_1 ... sigma_r)^(1/r) / sqrt(rows)`` over the identifiable singular values.
    condition_number : float
        ``sigma_1 / sigma_r`` over the identifiable singular values.
    identifiable : (P, r) ndarray
        Orthonormal basis (scaled metric) of the identifiable subspace.
    gauge : (P, P - r) ndarray
        Orthonormal basis of the unobservable (gauge) directions; :func:`gauge_report` names
        them.
    """

    rank: int
    singular_values: np.ndarray
    observability_o1: float
    condition_number: float
    identifiable: np.ndarray
    gauge: np.ndarray


def analyse(J: np.ndarray) -> Identifiability:
    """Rank, singular values, O1, condition number and gauge of a Jacobian (K, 6, P)."""
    A = scaled_jacobian(J)
    # Only V is needed; a full U would be (6K x 6K).
    _, s, Vt = np.linalg.svd(A, full_matrices=A.shape[0] < A.shape[1])
    if len(s) < A.shape[1]:
        s = np.concatenate([s, np.zeros(A.shape[1] - len(s))])
    rank = int(np.sum(s > RANK_TOLERANCE * s[0]))
    ident = s[:rank]
    o1 = float(np.exp(np.mean(np.log(ident))) / np.sqrt(A.shape[0]))
    gauge = Vt[rank:].T
    return Identifiability(
        rank=rank,
        singular_values=s,
        observability_o1=o1,
        condition_number=float(ident[0] / ident[-1]),
        identifiable=Vt[:rank].T,
        gauge=gauge,
    )


GAUGE_WORDS = (
    "all base joints translated together along base x",
    "all base joints translated together along base y",
    "all base joints translated together along base z",
    "all base joints rotated together about base x",
    "all base joints rotated together about base y",
    "all base joints rotated together about base z",
    "platform frame shifted along its x, absorbed by the fixture offset",
    "platform frame shifted along its y, absorbed by the fixture offset",
    "platform frame shifted along its z, absorbed by the fixture offset",
    "platform frame rotated about its x, absorbed by the fixture angles",
    "platform frame rotated about its y, absorbed by the fixture angles",
    "platform frame rotated about its z, absorbed by the fixture angles",
)


def gauge_directions(theta: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """The 12 theoretical symmetry directions at ``theta``, scaled metric, unit columns (P, 12).

    Each is the first-order change of the parameter vector under a small rigid motion: of all
    base joints (``b_i -> G b_i``), or of the platform frame (``p_i -> H p_i`` with the fixture
    transform ``F -> F inv(H)``), applied exactly and differenced.
    """
    from robot.model import KinematicParameters
    from robot.transforms import invert_transform, matrix_to_pose, pose_to_matrix

    theta = np.asarray(theta, dtype=float)
    P = theta.size
    params = KinematicParameters.from_vector(theta[:N_PARAMETERS])
    F = params.T_fixture_platform()
    G = np.zeros((P, 12))
    for k in range(12):
        twist = np.zeros(6)
        twist[k % 6] = eps
        motion = pose_to_matrix(twist)
        b, p = params.base_joints, params.platform_joints
        euler, offset = params.fixture_euler_zyx, params.fixture_offset
        if k < 6:
            b = b @ motion[:3, :3].T + motion[:3, 3]
        else:
            p = p @ motion[:3, :3].T + motion[:3, 3]
            moved = matrix_to_pose(F @ invert_transform(motion))
            offset, euler = moved[:3], moved[3:]
        changed = KinematicParameters(b, p, params.leg_length_at_zero, euler, offset)
        G[:N_PARAMETERS, k] = (changed.to_vector() - theta[:N_PARAMETERS]) / eps
    G /= parameter_scales(P > N_PARAMETERS)[:, None]
    return G / np.linalg.norm(G, axis=0)


def gauge_report(ident: Identifiability, theta: np.ndarray) -> list[tuple[str, float]]:
    """Each named symmetry with the fraction of it inside the numerical null space (1 = gauge)."""
    G = gauge_directions(theta)
    return [(GAUGE_WORDS[k], explained_by_gauge(ident.gauge, G[:, k])) for k in range(12)]


def identifiable_fraction(ident: Identifiability, extended: bool) -> dict[str, float]:
    """For each parameter, the fraction of it (scaled metric) inside the identifiable subspace.

    1.0: the parameter alone is identifiable (e.g. the leg offsets ``l0_i``); below 1 only
    combinations with other parameters are (e.g. base joint coordinates, which trade against
    the base frame's placement).
    """
    names = all_parameter_names(extended)
    frac = np.linalg.norm(ident.identifiable, axis=1)
    return dict(zip(names, frac.tolist(), strict=True))


def explained_by_gauge(gauge: np.ndarray, direction: np.ndarray) -> float:
    """Fraction (0..1) of a scaled-metric direction that lies in the gauge subspace."""
    d = direction / np.linalg.norm(direction)
    return float(np.linalg.norm(gauge.T @ d))
