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
