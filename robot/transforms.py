"""Homogeneous transforms and the paper's ZYX Euler pose vectors.

A pose vector is ``[x_mm, y_mm, z_mm, alpha, beta, gamma]`` with
``R = Rz(alpha) @ Ry(beta) @ Rx(gamma)`` (paper eq. 11; scipy's intrinsic ``"ZYX"``), angles in
radians. Every function accepts one item or a batch: leading dimensions broadcast.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

EULER_SEQUENCE = "ZYX"


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations and translations into homogeneous transforms.

    Parameters
    ----------
    R : (..., 3, 3) ndarray
        Rotation matrices.
    t : (..., 3) ndarray
        Translations, mm.

    Returns
    -------
    (..., 4, 4) ndarray
    """
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = R.shape[:-2]
    if shape != t.shape[:-1]:
        shape = np.broadcast_shapes(shape, t.shape[:-1])
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Invert rigid transforms: ``inv(T_a_b) = T_b_a``, shape (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T_a_b`` to points in frame b: (N, 3) -> (N, 3) in frame a."""
    T = np.asarray(T, dtype=float)
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]


def _euler_into(euler_zyx: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Write ZYX rotation matrices (paper eq. 11) into ``out[..., :3, :3]``."""
    ca, cb, cg = np.cos(euler_zyx).T
    sa, sb, sg = np.sin(euler_zyx).T
    out[..., 0, 0] = ca * cb
    out[..., 0, 1] = ca * sb * sg - cg * sa
    out[..., 0, 2] = sa * sg + ca * cg * sb
    out[..., 1, 0] = cb * sa
    out[..., 1, 1] = ca * cg + sa * sb * sg
    out[..., 1, 2] = cg * sa * sb - ca * sg
    out[..., 2, 0] = -sb
    out[..., 2, 1] = cb * sg
    out[..., 2, 2] = cb * cg
    return out


def euler_to_matrix(euler_zyx: np.ndarray) -> np.ndarray:
    """Rotation matrices from ZYX Euler angles, (..., 3) rad -> (..., 3, 3) (paper eq. 11).

    Written out from the paper's eq. 11 rather than through scipy's ``Rotation.from_euler``,
    which costs ~20 us per call and sits on the single-pose FK path (the learned seed); the
    test suite checks it against scipy.
    """
    euler_zyx = np.asarray(euler_zyx, dtype=float)
    return _euler_into(euler_zyx, np.empty((*euler_zyx.shape[:-1], 3, 3)))


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (alpha, beta, gamma), rad, of rotation matrices (..., 3, 3).

    Unique for ``|beta| < 90 deg``, which the +/-20 deg workspace guarantees (paper sec. II).
    """
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    euler = Rotation.from_matrix(flat).as_euler(EULER_SEQUENCE)
    return euler.reshape(*R.shape[:-2], 3)


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """Pose vectors ``[x, y, z, alpha, beta, gamma]`` (mm, rad) to transforms (..., 4, 4)."""
    pose = np.asarray(pose, dtype=float)
    T = np.zeros((*pose.shape[:-1], 4, 4))
    _euler_into(pose[..., 3:], T)
    T[..., :3, 3] = pose[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """Transforms (..., 4, 4) to pose vectors ``[x, y, z, alpha, beta, gamma]`` (mm, rad)."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], matrix_to_euler(T[..., :3, :3])], axis=-1)


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors (axis * angle, rad), (N, 3) -> (N, 3, 3)."""
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=float).reshape(-1, 3)).as_matrix()


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices (..., 3, 3), rad, robust near 0 and pi."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).magnitude().reshape(R.shape[:-2])


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (mm) and rotation (rad) distance between transforms (..., 4, 4)."""
    T_a = np.asarray(T_a, dtype=float)
    T_b = np.asarray(T_b, dtype=float)
    dt = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    dR = np.swapaxes(T_a[..., :3, :3], -1, -2) @ T_b[..., :3, :3]
    return dt, rotation_angle(dR)


def as_transforms(T: np.ndarray) -> tuple[np.ndarray, bool]:
    """Return transforms as a (N, 4, 4) batch and whether the input was a single (4, 4)."""
    T = np.asarray(T, dtype=float)
    if T.shape == (4, 4):
        return T[None], True
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"transforms: expected shape (4, 4) or (N, 4, 4), got {T.shape}")
    return T, False
