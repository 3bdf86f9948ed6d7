"""One pedicle's corridor fan and length window, the first steps of
:mod:`navigation.planning.autoplan`
(vertebra frame): the pedicle's centre line and isthmus, a fan of lines (medial and sagittal
angles about five pivots) measured on the signed-distance grid with the level's shortest screw,
the corridor chosen from it, and the catalogue lengths the pedicle axis's depth allows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navigation.planning.corridor import (
    PROBE_RADIUS_MM,
    TIP_CLEARANCE_MM,
    LineRooms,
    PlanningError,
    SdfGrid,
    angles_of,
    axial_basis,
    centre_isthmus,
    choose_corridor,
    direction_from_angles,
    fan_angles,
    line_paths,
    pedicle_path,
    screw_rooms,
)
from navigation.planning.margins import BreachContext
from navigation.planning.plan_checks import porcine_body
from navigation.planning.plan_settings import PlanSettings
from navigation.planning.screw_lines import MEDIAL_LIMIT_DEG, SAGITTAL_LIMIT_DEG, Line
from navigation.planning.sizing import LengthWindow, entry_ok, length_window, level_minimum_mm
from navigation.planning.vertebra_frame import VertebraFrame

MEDIAL_FAN_DEG = (0.0, 50.0, 2.0)  # medial angles tried: from, to, step (convergent)
SAGITTAL_FAN_DEG = (-14.0, 14.0, 2.0)  # sagittal angles tried (from the superior endplate)
PIVOT_MM = 1.5  # pivots around the isthmus centre, across and up-down


def axis_depth(sdf: SdfGrid, sign: float, centre: np.ndarray, axis: np.ndarray) -> float | None:
    """The pedicle axis's depth (mm): from its entry to the anterior cortex along the line
    through the isthmus centre along the pedicle, its angles turned into the screw limits
    (convergent); None if that line finds no path (vertebra frame)."""
    medial, sagittal = angles_of(sign, axis)
    medial = float(np.clip(medial, *np.deg2rad(MEDIAL_LIMIT_DEG)))
    sagittal = float(np.clip(sagittal, *np.deg2rad(SAGITTAL_LIMIT_DEG)))
    d = direction_from_angles(sign, medial, sagittal)
    ok, _, path = line_paths(sdf, centre[None], d[None])
    return float(path[0]) if ok[0] else None


@dataclass(frozen=True)
class PedicleFan:
    """One pedicle's corridor fan (vertebra frame): the isthmus, the pedicle's axis, the lines
    (pivots times medial and sagittal angles, rad), their paths and rooms for the level's
    shortest screw (``room``: -inf where a line is not usable)."""

    isthmus: tuple[np.ndarray, float, float]
    axis: np.ndarray
    pivots: np.ndarray
    medial: np.ndarray
    sagittal: np.ndarray
    p: np.ndarray
    d: np.ndarray
    path: np.ndarray
    rooms: LineRooms
    usable: np.ndarray
    room: np.ndarray
    porcine: bool

    def line(self, k: int, sign: float) -> Line:
        return Line(self.p[k], *(float(x) for x in angles_of(sign, self.d[k])))


def pedicle_fan(
    sdf: SdfGrid,
    sign: float,
    frame: VertebraFrame,
    side: str,
    region: str | None,
    settings: PlanSettings,
    context_v: BreachContext,
) -> PedicleFan:
    """The pedicle, its isthmus and the corridor fan measured on the grid (:class:`PedicleFan`)."""
    catalogue = settings.screws()
    centre, axis = pedicle_path(sdf, frame, sign, side, context_v.body_back_y_mm)
    centre, width, height = centre_isthmus(sdf, centre, axis)
    medial, sagittal = fan_angles(MEDIAL_FAN_DEG), fan_angles(SAGITTAL_FAN_DEG)
    M, G = np.meshgrid(medial, sagittal, indexing="ij")
    d = direction_from_angles(sign, M.ravel(), G.ravel())
    # Pivots: the isthmus centre and four points around it in its section.
    u, v = axial_basis(axis)
    offsets = [(0.0, 0.0), (-PIVOT_MM, 0.0), (PIVOT_MM, 0.0), (0.0, -PIVOT_MM), (0.0, PIVOT_MM)]
    pivots = np.array([centre + a * u + b * v for a, b in offsets])
    P, D = len(pivots), len(d)
    p_all, d_all = np.repeat(pivots, D, axis=0), np.tile(d, (P, 1))
    paths = line_paths(sdf, p_all, d_all)
    path = paths[2]
    # The fan's lines are measured with the shortest catalogue screw the level accepts (never
    # the catalogue's 20 mm in a lumbar vertebra): a line too short for it is no corridor.
    porcine = porcine_body(frame)
    level_min = level_minimum_mm(region, catalogue, porcine)
    shortest = next((n for n in catalogue.lengths_mm if n >= level_min - 1e-9), level_min)
    length = np.maximum(
        settings.length_fraction * path, np.minimum(shortest, path - TIP_CLEARANCE_MM)
    )
    rooms = screw_rooms(
        sdf, p_all, d_all, PROBE_RADIUS_MM, float(length.max()), context_v.arch_front_y_mm, paths
    )
    usable = (
        rooms.ok
        & entry_ok(rooms.full_entry_mm, rooms.entry, context_v.arch_front_y_mm)
        & (path >= shortest + TIP_CLEARANCE_MM)
    )
    room = np.where(usable, rooms.margin(length) + PROBE_RADIUS_MM, -np.inf)
    if not np.isfinite(room).any():
        raise PlanningError(
            f"no room for the level's shortest screw ({catalogue.diameters_mm[0]:.1f} x "
            f"{shortest:.0f} mm, its minimum length): isthmus {width:.1f} x {height:.1f} mm"
        )
    isthmus = (centre, width, height)
    return PedicleFan(
        isthmus, axis, pivots, medial, sagittal, p_all, d_all, path, rooms, usable, room, porcine
    )


def corridor_window(
    sdf: SdfGrid, sign: float, fan: PedicleFan, region: str | None, settings: PlanSettings
) -> tuple[Line, LengthWindow, dict]:
    """The corridor (its centre line), the length window from the pedicle axis's depth or the
    corridor's chord, and the sizing record so far; PlanningError where no length fits."""
    P, M, S = len(fan.pivots), len(fan.medial), len(fan.sagittal)
    corridor = choose_corridor(fan.room.reshape(P, M, S), fan.pivots, fan.medial, fan.sagittal)
    c_pivot, c_medial, c_sagittal = corridor.as_line()
    c_dir = direction_from_angles(sign, c_medial, c_sagittal)
    c_ok, _, c_path = line_paths(sdf, c_pivot[None], c_dir[None])
    k_room = int(np.argmax(fan.room))
    chord = float(c_path[0]) if c_ok[0] else float(fan.path[k_room])
    # The depth that bounds the length from below: the pedicle axis's, or the corridor's
    # chord where that is longer (both convergent; the longer asks the longer screw).
    depth = max(axis_depth(sdf, sign, fan.isthmus[0], fan.axis) or 0.0, chord)
    catalogue = settings.screws()
    window, why = length_window(depth, region, catalogue, settings.length_fraction, fan.porcine)
    if window is None:
        best_d = 2.0 * (float(fan.room[k_room]) - settings.margin_mm)
        raise PlanningError(
            f"{why}; the best line found has room for a {max(best_d, 0.0):.1f} mm screw on a "
            f"path of {float(fan.path[k_room]):.1f} mm"
        )
    sizing = {
        "pedicle_chord_mm": chord,
        "pedicle_axis_depth_mm": depth,
        "length_min_mm": window.minimum_mm,
        "lengths_considered_mm": list(window.lengths_mm),
        "length_floor_mm": window.level_min_mm,
        "length_rule": window.describe(),
        "region": region,
        "porcine": fan.porcine,
    }
    return Line(c_pivot, c_medial, c_sagittal), window, sizing
