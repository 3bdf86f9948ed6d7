"""Signed distance primitives and smooth Boolean operations (negative inside, mm).

Hand-written because no maintained Python library offers vectorised SDF primitives with
smooth unions over numpy grids (the ``sdf`` package is unmaintained and meshes itself); these
are the standard formulas (Inigo Quilez, "distance functions"), evaluated on (N, 3) point
arrays in float32 for speed.
"""

from __future__ import annotations

import numpy as np


def smooth_union(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum with blend radius ``k`` mm (``k = 0``: sharp union)."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def smooth_subtract(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """``a`` minus ``b`` with blend radius ``k`` mm."""
    return -smooth_union(-a, b, k)


def local(points: np.ndarray, origin: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Points (N, 3) in a primitive's frame: ``R`` columns are its axes in the parent frame."""
    return (points - np.asarray(origin, dtype=points.dtype)) @ np.asarray(R, dtype=points.dtype)


def box(p: np.ndarray, half: np.ndarray, radius: float = 0.0) -> np.ndarray:
    """Rounded box centred at the origin, half-extents ``half`` (mm), edge radius ``radius``."""
    q = np.abs(p) - (np.asarray(half, dtype=p.dtype) - radius)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(np.max(q, axis=1), 0.0)
    return outside + inside - radius


def _ellipse_distance(k0: np.ndarray, k1: np.ndarray, r_min: float) -> np.ndarray:
    """Distance estimate from the scaled radii: first order outside, ``(k0 - 1) r_min`` inside.

    The first-order estimate ``k0 (k0 - 1) / k1`` is good outside and near the surface but
    falls to 0 at the centre; inside, the scaled radius times the smallest semi-axis is used
    (exact on circles and spheres).
    """
    outside = k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)
    return np.where(k0 >= 1.0, outside, np.minimum(outside, (k0 - 1.0) * r_min))


def ellipsoid(p: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Ellipsoid centred at the origin (distance estimate, exact on spheres)."""
    r = np.asarray(radii, dtype=p.dtype)
    k0 = np.linalg.norm(p / r, axis=1)
    k1 = np.linalg.norm(p / (r * r), axis=1)
    return _ellipse_distance(k0, k1, float(r.min()))


def elliptic_cylinder(
    p: np.ndarray, rx: float, ry: float, half_length: float, radius: float = 0.0
) -> np.ndarray:
    """Cylinder along z, elliptic section (semi-axes rx, ry), capped at ``|z| <= half_length``."""
    k0 = np.sqrt((p[:, 0] / rx) ** 2 + (p[:, 1] / ry) ** 2)
    k1 = np.sqrt((p[:, 0] / rx**2) ** 2 + (p[:, 1] / ry**2) ** 2)
    d_section = _ellipse_distance(k0, k1, min(rx, ry))
    d_z = np.abs(p[:, 2]) - half_length
    q = np.stack([d_section + radius, d_z + radius], axis=1)
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(np.max(q, axis=1), 0.0) - radius
