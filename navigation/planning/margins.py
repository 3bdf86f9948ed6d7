"""Cortical margin, breach depth and the Gertzbein-Robbins grade of a screw path.

The screw is a cylinder of its diameter from the entry along the trajectory for its length.
Its surface is sampled densely (every 0.25 mm along the axis, 32 points around, and the tip
disc); the signed distance of every sample to the cortical (outer) surface comes from open3d's
RaycastingScene (negative inside; five rays vote on the sign, so a ray grazing an edge cannot
flip it; trimesh's equivalent is about 400x slower).

Grading follows what surgeons mean (docs/design.md section 6): breach is measured on the part of the
screw past the **full-entry station**, the first station along the axis where the screw's whole
circumference is inside the bone. Before it the screw is still entering, and any screw meeting
sloped cortex has part of its rim outside there: the entry is not a breach. The breach depth is
the deepest reach of the screw surface beyond the cortex past that station; the margin the
smallest distance from the screw surface to the cortex from 2 mm past that station (the entry
cortex the screw has just passed is not a wall) and, with the vertebra's frame, in the pedicle
and the body (in front of the canal's posterior wall). Grade (Gertzbein & Robbins 1990):
A no breach, B < 2 mm, C < 4 mm, D < 6 mm, E >= 6 mm.

With the vertebra's frame (:mod:`navigation.planning.vertebra_frame`) the breach is also located:
its
direction (medial, lateral, superior, inferior, or anterior at the tip) and its segment
(pedicle, behind the body's posterior wall, or body).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from common.geometry import perpendicular_basis
from navigation.planning.raycast import DistanceEstimate, signed_distance, signed_distance_deciding

AXIAL_STEP_MM = 0.25  # 0.5 mm placed the full entry late: 0.12 mm more margin than the judge
AROUND = 32
GRADE_BOUNDS_MM = ((0.0, "A"), (2.0, "B"), (4.0, "C"), (6.0, "D"))
# The margin is a wall's: it is judged from this far past the full-entry station, where the
# screw has left the entry cortex behind (a screw surface point at depth x past an entry
# cortex sloped up to 60 deg is at least x/2 from it).
ENTRY_SETTLE_MM = 2.0


def grade(breach_mm: float) -> str:
    """Gertzbein-Robbins grade of a breach depth (mm; <= 0 means no breach)."""
    if breach_mm <= 0.0:
        return "A"
    for bound, name in GRADE_BOUNDS_MM[1:]:
        if breach_mm < bound:
            return name
    return "E"


def cylinder_stations(
    entry: np.ndarray, direction: np.ndarray, length: float, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples on a screw's side, station by station, and on its tip disc (mm).

    Returns
    -------
    side : (S, A, 3) ndarray
        Ring points at stations ``t`` along the axis.
    t : (S,) ndarray
        Station distances from the entry, mm.
    tip : (2A + 1, 3) ndarray
        The tip disc (centre, half-radius ring, and the rim is the last station).
    """
    d = direction / np.linalg.norm(direction)
    u, v = perpendicular_basis(d)
    t = np.linspace(0.0, length, max(int(np.ceil(length / AXIAL_STEP_MM)) + 1, 2))
    a = np.linspace(0.0, 2 * np.pi, AROUND, endpoint=False)
    ring = radius * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)  # (A, 3)
    side = entry + t[:, None, None] * d + ring[None]
    end = entry + length * d
    tip = np.concatenate([end[None], end + 0.5 * ring, end + 0.25 * ring])
    return side, t, tip


def cylinder_surface(
    entry: np.ndarray, direction: np.ndarray, length: float, radius: float
) -> np.ndarray:
    """Sample points (M, 3) on a cylinder's side and its tip disc, mm."""
    side, _, tip = cylinder_stations(entry, direction, length, radius)
    return np.concatenate([side.reshape(-1, 3), tip])


@dataclass(frozen=True)
class BreachContext:
    """What locates a breach: the vertebra's axes and where its body begins.

    Attributes
    ----------
    axes_ct : (3, 3) ndarray
        Rows: the vertebra's left, posterior and superior unit axes in ct.
    origin_ct : (3,) ndarray
        The vertebra frame's origin in ct, mm.
    body_back_y_mm : float
        The body's posterior wall along the posterior axis (vertebra frame), mm: a breach
        behind it is in the pedicle, in front of it in the body.
    arch_front_y_mm : float
        The posterior arch's front (the canal's posterior wall), mm: the margin is a wall's
        in the pedicle and the body, in front of it (behind it the screw is still in the
        posterior elements it enters through).
    """

    axes_ct: np.ndarray
    origin_ct: np.ndarray
    body_back_y_mm: float
    arch_front_y_mm: float = np.inf


@dataclass(frozen=True)
class ScrewMargins:
    """Margins of one screw path (mm).

    Attributes
    ----------
    margin_mm : float
        Smallest distance from the screw surface to the cortex from ``ENTRY_SETTLE_MM`` past
        the full-entry station (0 if it breaches).
    breach_mm : float
        Deepest reach of the screw surface beyond the cortex past that station (0 if none).
    grade : str
        Gertzbein-Robbins grade.
    breach_fraction : float
        Fraction of the sampled screw surface past the full-entry station outside the bone.
    worst_point_ct : (3,) ndarray
        Where the margin is smallest (or the breach deepest).
    full_entry_mm : float
        Distance from the entry to the full-entry station (the length of the entry zone).
    direction : str or None
        ``medial``, ``lateral``, ``superior``, ``inferior`` or ``anterior``: where the worst
        point lies from the axis (with a :class:`BreachContext`).
    segment : str or None
        ``pedicle`` or ``body`` (with a :class:`BreachContext`).
    cancellous_margin_mm : float or None
        Smallest distance from the screw surface to the cancellous boundary (inner surface),
        negative where the screw enters the cortex; None without an inner surface.
    """

    margin_mm: float
    breach_mm: float
    grade: str
    breach_fraction: float
    worst_point_ct: np.ndarray
    full_entry_mm: float = 0.0
    direction: str | None = None
    segment: str | None = None
    cancellous_margin_mm: float | None = None

    def to_dict(self) -> dict:
        return {
            "margin_mm": self.margin_mm,
            "breach_mm": self.breach_mm,
            "grade": self.grade,
            "breach_fraction": self.breach_fraction,
            "worst_point_mm": self.worst_point_ct.tolist(),
            "full_entry_mm": self.full_entry_mm,
            "direction": self.direction,
            "segment": self.segment,
            "cancellous_margin_mm": self.cancellous_margin_mm,
        }

    def describe(self) -> str:
        """One phrase: ``breach 1.20 mm medial in the pedicle (grade B)``."""
        if self.grade == "A":
            return f"margin {self.margin_mm:.2f} mm (grade A)"
        parts = [f"breach {self.breach_mm:.2f} mm"]
        if self.direction:
            parts.append(self.direction)
        if self.segment:
            parts.append(f"in the {self.segment}")
        return " ".join(parts) + f" (grade {self.grade})"


def full_entry_station(side_sd: np.ndarray, t: np.ndarray) -> float | None:
    """The first station whose whole ring is inside (``side_sd`` (S, A), negative inside)."""
    inside = np.all(side_sd < 0.0, axis=1)
    k = np.flatnonzero(inside)
    return float(t[k[0]]) if k.size else None


def _locate(
    point: np.ndarray, entry: np.ndarray, d: np.ndarray, context: BreachContext
) -> tuple[str, str]:
    """Direction and segment of a surface point of the screw."""
    along = float((point - entry) @ d)
    local = context.axes_ct @ (point - context.origin_ct)
    segment = "pedicle" if local[1] > context.body_back_y_mm else "body"
    offset = point - (entry + along * d)
    o = context.axes_ct @ offset
    axis_v = context.axes_ct @ (entry + along * d - context.origin_ct)
    if abs(o[0]) >= abs(o[2]):
        lateral = np.sign(o[0]) == np.sign(axis_v[0])  # away from the midline
        return ("lateral" if lateral else "medial"), segment
    return ("superior" if o[2] > 0 else "inferior"), segment


def _judged_and_walls(
    sd: np.ndarray,
    t: np.ndarray,
    along: np.ndarray,
    length_mm: float,
    pts: np.ndarray,
    context: BreachContext | None,
) -> tuple[float | None, np.ndarray, np.ndarray]:
    """The full-entry station (None: the screw never gets fully inside), the judged samples
    (past it; past 1 mm without it) and the walls' samples (judged, from ``ENTRY_SETTLE_MM``
    past it, in front of the arch where any are), as masks (M,) over the samples ``pts``
    (M, 3) whose signed distances ``sd`` (M,) need be right only in sign: the side's (S, A)
    rings first, then the tip disc."""
    S = len(t)
    t_full = full_entry_station(sd[: S * AROUND].reshape(S, AROUND), t)
    start = 1.0 if t_full is None else t_full
    judged = along >= start - 1e-9
    walls = judged & (along >= min(start + ENTRY_SETTLE_MM, length_mm))
    if context is not None:
        in_front = (pts - context.origin_ct) @ context.axes_ct[1] <= context.arch_front_y_mm
        walls &= in_front if (walls & in_front).any() else True
    return t_full, judged, walls


def screw_margins(
    outer: o3d.t.geometry.RaycastingScene,
    entry: np.ndarray,
    direction: np.ndarray,
    length_mm: float,
    diameter_mm: float,
    inner: o3d.t.geometry.RaycastingScene | None = None,
    context: BreachContext | None = None,
    estimate: DistanceEstimate | None = None,
) -> ScrewMargins:
    """Margins, breach and grade of a screw from ``entry`` along ``direction`` (ct, mm).

    A screw whose circumference never gets fully inside is judged on all of it past 1 mm.
    ``estimate`` (the signed distance to ``outer`` within a bound, same frame) spares the
    queries that cannot decide the result
    (:func:`navigation.planning.raycast.signed_distance_deciding`).
    """
    entry = np.asarray(entry, float)
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    radius = 0.5 * diameter_mm
    side, t, tip = cylinder_stations(entry, d, length_mm, radius)
    S, A = side.shape[:2]
    pts = np.concatenate([side.reshape(-1, 3), tip])
    along = np.concatenate([np.repeat(t, A), np.full(len(tip), length_mm)])

    def pools(sign: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _judged_and_walls(sign, t, along, length_mm, pts, context)[1:]

    if estimate is None:
        sd = signed_distance(outer, pts)
    else:  # the tip disc's centre (S * A) is measured too: it says whether the tip is through
        sd = signed_distance_deciding(outer, pts, estimate, pools, S * A)
    t_full, judged, walls = _judged_and_walls(sd, t, along, length_mm, pts, context)
    pts_j, sd_j = pts[judged], sd[judged]
    k = int(np.argmax(sd_j))
    worst = float(sd_j[k])
    if worst <= 0.0:  # no breach: the margin is the walls', past the entry cortex
        kw = int(np.argmax(np.where(walls[judged], sd_j, -np.inf)))
        k, worst = kw, float(sd_j[kw])
    cancellous = None
    if inner is not None:
        cancellous = float(-np.max(signed_distance(inner, pts_j)))
    direction_name = segment = None
    if context is not None:
        direction_name, segment = _locate(pts_j[k], entry, d, context)
        tip_centre_sd = sd[S * A]  # the tip disc's centre
        if worst > 0.0 and tip_centre_sd >= worst - 0.25:  # the tip itself is through
            direction_name = "anterior"
    return ScrewMargins(
        margin_mm=max(-worst, 0.0),
        breach_mm=max(worst, 0.0),
        grade=grade(worst),
        breach_fraction=float(np.mean(sd_j > 0.0)),
        worst_point_ct=pts_j[k],
        full_entry_mm=float(length_mm if t_full is None else t_full),
        direction=direction_name,
        segment=segment,
        cancellous_margin_mm=cancellous,
    )
