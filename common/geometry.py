"""Small geometry every room uses."""

from __future__ import annotations

import numpy as np


def perpendicular_basis(
    axis: np.ndarray, ref: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Unit ``u`` and ``v`` completing ``axis`` (normalised, ``a``) to a right-handed
    orthonormal basis ``(u, v, a)``: ``u = ref x a`` (normalised) and ``v = a x u``, which is
    ``ref`` made perpendicular to the axis. ``ref`` defaults to the first coordinate axis, or
    the second when the axis is within 26 deg of it.
    """
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    if ref is None:
        ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(ref, a)
    u = u / np.linalg.norm(u)
    return u, np.cross(a, u)


def closest_pair(points: np.ndarray) -> tuple[int, int, float]:
    """The two closest of ``points`` (N >= 2, 3): their indices (i < j) and distance."""
    p = np.asarray(points, float)
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.diag(np.full(len(p), np.inf))
    i, j = np.unravel_index(np.argmin(d), d.shape)
    return int(min(i, j)), int(max(i, j)), float(d[i, j])


def line_likeness(points: np.ndarray) -> float:
    """How far ``points`` (N, 3) spread off their best-fit line: the ratio of their second to
    their first principal spread (0: on a line; small: a frame about the line is noise)."""
    p = np.asarray(points, float)
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def kabsch(
    points_from: np.ndarray, points_to: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The least-squares rigid motion ``to ~ R @ from + t``, proper rotations only (Arun, Huang
    & Blostein 1987; Umeyama 1991): the one rigid fit of the product, vectorised over the
    leading axes of either point set.

    Hand-written because the formula is a few lines and the library versions either allow
    reflections (scipy's ``orthogonal_procrustes``) or fit one set at a time without the
    translation (``Rotation.align_vectors``); the determinant guard makes it safe.

    Parameters
    ----------
    points_from, points_to : (..., N, 3) ndarray
        Paired points, N >= 3 (any unit; mm here).

    Returns
    -------
    R : (..., 3, 3) ndarray
    t : (..., 3) ndarray
    singular_values : (..., 3) ndarray
        Of the cross-covariance, largest first (for the reflection test of a caller).
    sign : (...,) ndarray
        -1 where the unconstrained optimum was a reflection (the set's mirror image fits
        better), else +1.
    """
    a = np.asarray(points_from, dtype=float)
    b = np.asarray(points_to, dtype=float)
    ca, cb = a.mean(axis=-2), b.mean(axis=-2)
    H = np.swapaxes(a - ca[..., None, :], -1, -2) @ (b - cb[..., None, :])
    U, S, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, -1, -2), np.swapaxes(U, -1, -2)
    sign = np.sign(np.linalg.det(V @ Ut))
    sign = np.where(sign == 0.0, 1.0, sign)
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = sign
    R = V @ D @ Ut
    t = cb - np.einsum("...ij,...j->...i", R, ca)
    return R, t, S, sign
