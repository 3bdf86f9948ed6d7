"""Cortical margin, breach depth and the Gertzbein-Robbins grade of a screw path.

The screw is a cylinder of its diameter from the entry along the trajectory for its length.
Its surface is sampled densely (every 0.5 mm along the axis, 32 points around) and the signed
distance of every sample to the cortical (outer) surface is computed with open3d's
RaycastingScene (negative inside; trimesh's equivalent is about 400x slower). The margin is the
smallest distance from the screw surface to the cortex while inside; the breach depth is how far
the screw surface reaches beyond the cortex. Grade (Gertzbein & Robbins 1990, DESIGN section
8): A no breach, B < 2 mm, C < 4 mm, D < 6 mm, E >= 6 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from navigation.mesh_io import signed_distance

AXIAL_STEP_MM = 0.5
AROUND = 32
GRADE_BOUNDS_MM = ((0.0, "A"), (2.0, "B"), (4.0, "C"), (6.0, "D"))


def grade(breach_mm: float) -> str:
    """Gertzbein-Robbins grade of a breach depth (mm; <= 0 means no breach)."""
    if breach_mm <= 0.0:
        return "A"
    for bound, name in GRADE_BOUNDS_MM[1:]:
        if breach_mm < bound:
            return name
    return "E"


def cylinder_surface(
    entry: np.ndarray, direction: np.ndarray, length: float, radius: float
) -> np.ndarray:
    """Sample points (M, 3) on a cylinder's side and its tip disc, mm."""
    d = direction / np.linalg.norm(direction)
    ref = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(d, ref)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    t = np.linspace(0.0, length, max(int(np.ceil(length / AXIAL_STEP_MM)) + 1, 2))
    a = np.linspace(0.0, 2 * np.pi, AROUND, endpoint=False)
    ring = radius * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)  # (A, 3)
    side = entry + t[:, None, None] * d + ring[None]
    tip_disc = entry + length * d + np.concatenate([ring * s for s in (0.0, 0.5)])
    return np.concatenate([side.reshape(-1, 3), tip_disc])


@dataclass(frozen=True)
class ScrewMargins:
    """Margins of one screw path (mm).

    Attributes
    ----------
    margin_mm : float
        Smallest distance from the screw surface to the cortex (0 if it breaches).
    breach_mm : float
        Deepest reach of the screw surface beyond the cortex (0 if none).
    grade : str
        Gertzbein-Robbins grade.
    breach_fraction : float
        Fraction of the sampled screw surface outside the bone.
    worst_point_ct : (3,) ndarray
        Where the margin is smallest (or the breach deepest).
    cancellous_margin_mm : float or None
        Smallest distance from the screw surface to the cancellous boundary (inner surface),
        negative where the screw enters the cortex; None without an inner surface.
    """

    margin_mm: float
    breach_mm: float
    grade: str
    breach_fraction: float
    worst_point_ct: np.ndarray
    cancellous_margin_mm: float | None = None

    def to_dict(self) -> dict:
        return {
            "margin_mm": self.margin_mm,
            "breach_mm": self.breach_mm,
            "grade": self.grade,
            "breach_fraction": self.breach_fraction,
            "worst_point_mm": self.worst_point_ct.tolist(),
            "cancellous_margin_mm": self.cancellous_margin_mm,
        }


def screw_margins(
    outer: o3d.t.geometry.RaycastingScene,
    entry: np.ndarray,
    direction: np.ndarray,
    length_mm: float,
    diameter_mm: float,
    inner: o3d.t.geometry.RaycastingScene | None = None,
) -> ScrewMargins:
    """Margins, breach and grade of a screw from ``entry`` along ``direction`` (ct, mm)."""
    pts = cylinder_surface(
        np.asarray(entry, float), np.asarray(direction, float), length_mm, 0.5 * diameter_mm
    )
    # The entry ring sits on the cortex by definition; judge the screw from 1 mm inside.
    along = (pts - entry) @ (direction / np.linalg.norm(direction))
    pts = pts[along >= 1.0]
    sd = signed_distance(outer, pts)
    k = int(np.argmax(sd))
    worst = float(sd[k])
    cancellous = None
    if inner is not None:
        cancellous = float(-np.max(signed_distance(inner, pts)))
    return ScrewMargins(
        margin_mm=max(-worst, 0.0),
        breach_mm=max(worst, 0.0),
        grade=grade(worst),
        breach_fraction=float(np.mean(sd > 0.0)),
        worst_point_ct=pts[k],
        cancellous_margin_mm=cancellous,
    )
