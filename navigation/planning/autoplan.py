"""Automatic pedicle-screw planning that follows each pedicle in 3D, in the vertebra's frame.

Human and pig vertebrae alike, tilted, rotated or lordotic: everything is done in the
vertebra's own frame (:mod:`navigation.planning.vertebra_frame`), so a rotated or moved copy of a
mesh
gets the same screws. Per side:

1. **Signed distance grid** of the bone in the vertebra frame (open3d, 1 mm, majority of
   rays for the sign), interpolated trilinearly (scipy) for the searches below.
2. **Pedicle**: the pedicle is the bone bridge that forms the canal's lateral wall between
   the body and the posterior arch. Between the canal's anterior and posterior walls, the
   bone on the side that spans front to back (3D connected components) is the pedicle; its
   thinnest coronal section is the isthmus (first centre), the line through the centres of
   the sections near it the first axis.
3. **Corridor**: a fan of lines (medial angles, sagittal angles, five pivots about the
   isthmus centre) evaluated on the grid; each line's room is the largest screw radius that
   touches no wall past the full-entry station, along a whole screw (80 % of the way to the
   anterior cortex). The corridor is the weighted centre of the lines whose room, less a cost
   for leaving the superior endplate's angle, is within 0.5 mm of the best
   (:func:`navigation.planning.corridor.choose_corridor`): a continuous function of the bone. Its
   chord
   to the anterior cortex sets the lengths the screw may have.
4. **Screw**: the largest that keeps the required margin (default 1.0 mm), diameter first,
   then length, anywhere in the pedicle, centred among the lines that take it
   (:func:`navigation.planning.sizing.largest_screw`, the length rule in
   :mod:`navigation.planning.sizing`),
   checked with the exact margins (:func:`navigation.planning.margins.screw_margins`). With none,
   the
   smallest screw on the line with the most room, said so.

The entry is where the axis leaves the posterior cortex. Medial angle: in the axial plane of
the vertebra, toward the midline positive; sagittal angle: from the superior endplate, cranial
positive.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh

from navigation.planning.corridor import (
    PROBE_RADIUS_MM,
    PlanningError,
    SdfGrid,
    angles_of,
)
from navigation.planning.levels import region_of
from navigation.planning.margins import BreachContext, screw_margins
from navigation.planning.pedicle_fan import corridor_window, pedicle_fan
from navigation.planning.plan_checks import check_one_body, published_notes
from navigation.planning.plan_settings import PlanSettings
from navigation.planning.raycast import raycasting_scene
from navigation.planning.screw_lines import Line
from navigation.planning.sizing import (
    LengthWindow,
    largest_screw,
    sized_on_line,
)
from navigation.planning.vertebra_frame import OrientationError, VertebraFrame, find_frame
from navigation.screws import Screw, Trajectory
from navigation.tolerances import TOL

CRANIAL_PEDICLE_MIN = -0.15  # isthmus height / body half-height below which z is caudal


@dataclass(frozen=True)
class PedicleEstimate:
    """A pedicle found on the mesh (ct, mm; angles in the vertebra frame, rad)."""

    side: str
    isthmus_center: np.ndarray
    axis: np.ndarray
    width_mm: float
    height_mm: float
    entry: np.ndarray
    anterior: np.ndarray
    medial_angle: float
    sagittal_angle: float


@dataclass(frozen=True)
class VertebraPlan:
    """Both screws of a vertebra and the frame they were planned in."""

    frame: VertebraFrame
    trajectories: list[Trajectory] = field(default_factory=list)
    pedicles: list[PedicleEstimate] = field(default_factory=list)
    unplannable: dict[str, str] = field(default_factory=dict)  # trajectory name -> reason


@dataclass(frozen=True)
class _Choice:
    screw: Screw
    entry: np.ndarray
    direction: np.ndarray
    path_mm: float
    isthmus: tuple[np.ndarray, float, float]
    notes: list[str]
    sizing: dict = field(default_factory=dict)


def _screw_for(
    scene_v: o3d.t.geometry.RaycastingScene,
    sdf: SdfGrid,
    sign: float,
    frame: VertebraFrame,
    side: str,
    region: str | None,
    settings: PlanSettings,
    context_v: BreachContext,
) -> _Choice:
    """The screw and its line for one pedicle (vertebra frame): the corridor, the length
    window from its chord, and the largest screw that keeps the margin
    (:func:`navigation.planning.sizing.largest_screw`)."""
    fan = pedicle_fan(sdf, sign, frame, side, region, settings, context_v)
    corridor, window, sizing = corridor_window(sdf, sign, fan, region, settings)
    # Seeds for the size search: the fan's lines with the most room for the shortest and
    # for the longest acceptable screw.
    k_room = int(np.argmax(fan.room))
    seeds = []
    for n in dict.fromkeys((window.lengths_mm[-1], window.lengths_mm[0])):
        seed_room = np.where(fan.usable, fan.rooms.margin(n) + PROBE_RADIUS_MM, -np.inf)
        k = int(np.argmax(seed_room))
        k = k if np.isfinite(seed_room[k]) else k_room
        seeds.append((fan.line(k, sign), n, float(seed_room[k]) - settings.margin_mm))
    catalogue, margin = settings.screws(), settings.margin_mm
    sized = largest_screw(sdf, scene_v, context_v, sign, seeds, corridor, window, catalogue, margin)
    if sized is not None:
        sizing.update(grid_diameter_mm=sized.grid_diameter_mm, exact_checks=sized.exact_checks)
        return _Choice(
            sized.screw, sized.entry, sized.direction, sized.path_mm, fan.isthmus, [], sizing
        )
    line = fan.line(k_room, sign)
    return _fallback(sdf, scene_v, context_v, sign, line, window, settings, fan.isthmus, sizing)


def _fallback(
    sdf: SdfGrid,
    scene_v: o3d.t.geometry.RaycastingScene,
    context_v: BreachContext,
    sign: float,
    k_line: Line,
    window: LengthWindow,
    settings: PlanSettings,
    isthmus: tuple[np.ndarray, float, float],
    sizing: dict,
) -> _Choice:
    """The search found no screw: the line with the most room, sized on its own (the largest
    diameter, then the longest length, that meets the rule there); else its smallest screw,
    refused with what it breaks of the rule."""
    catalogue, margin = settings.screws(), settings.margin_mm
    best = None
    for diameter in catalogue.diameters_mm:
        fits = [
            found
            for n in window.lengths_mm
            if (
                found := sized_on_line(
                    sdf, scene_v, context_v, sign, k_line, n, diameter, window, margin
                )
            )[1]
            == []
        ]
        if not fits:
            break
        best = fits[0]
    if best is not None:
        (screw, entry, direction, path_mm, _), _ = best
        sizing.update(fallback="the search's seeds missed: sized on the line with the most room")
        return _Choice(screw, entry, direction, path_mm, isthmus, [], sizing)
    n, diameter = window.lengths_mm[-1], catalogue.diameters_mm[0]
    (screw, entry, direction, path_mm, m), broken = sized_on_line(
        sdf, scene_v, context_v, sign, k_line, n, diameter, window, margin
    )
    note = (
        f"no screw meets the planner's rule; the best, with the most room, is {screw.name}: "
        f"{m.describe() if m is not None else 'no path through the pedicle'}; "
        f"{'; '.join(broken)}"
    )
    return _Choice(screw, entry, direction, path_mm, isthmus, [note], sizing)


def plan_vertebra_full(
    mesh: trimesh.Trimesh,
    name: str,
    inner: trimesh.Trimesh | None = None,
    settings: PlanSettings | None = None,
    frame: VertebraFrame | None = None,
    keep_going: bool = False,
) -> VertebraPlan:
    """Find the vertebra's frame (unless given) and both pedicles, and plan one screw in each.

    With ``keep_going``, a pedicle that cannot be planned is recorded in the plan's
    ``unplannable`` (name and reason) and the other is still planned (a study reports every
    screw); otherwise the first such pedicle raises.

    Raises
    ------
    OrientationError
        The anatomy contradicts the frame the mesh claims (LPS).
    PlanningError
        No canal, no pedicle, or no room for a catalogue screw.
    """
    settings = settings or PlanSettings()
    mesh_notes = check_one_body(mesh)
    scene = raycasting_scene(mesh)
    frame = frame or find_frame(mesh, scene)
    scene_v, sdf, context_v = _vertebra_space(mesh, frame)
    inner_scene = raycasting_scene(inner) if inner is not None else None
    plan = VertebraPlan(frame)
    region = region_of(name)
    heights = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        try:
            choice = _screw_for(scene_v, sdf, sign, frame, side, region, settings, context_v)
        except PlanningError as exc:
            if not keep_going:
                raise PlanningError(f"{name} {side}: {exc}") from None
            plan.unplannable[f"{name} {side}"] = str(exc)
            continue
        heights.append(choice.isthmus[0][2] / max(frame.body_half_height_mm, 1.0))
        trajectory, pedicle = _placed(
            choice, (scene, inner_scene, sdf), frame, (name, side, sign), settings, mesh_notes
        )
        plan.trajectories.append(trajectory)
        plan.pedicles.append(pedicle)
    if heights and np.mean(heights) < CRANIAL_PEDICLE_MIN:
        raise OrientationError(
            "orientation: the pedicles sit in the caudal half of the body, so +z points "
            "inferior (a mirrored or upside-down mesh?)"
        )
    return plan


def _vertebra_space(
    mesh: trimesh.Trimesh, frame: VertebraFrame
) -> tuple[o3d.t.geometry.RaycastingScene, SdfGrid, BreachContext]:
    """The mesh in the vertebra frame as the search queries it: its scene, the signed-distance
    grid over the box of both pedicles, and where a breach is (:func:`breach_context`, in the
    vertebra frame)."""
    mesh_v = mesh.copy()
    mesh_v.apply_transform(frame.T_vertebra_ct)
    scene_v = raycasting_scene(mesh_v)
    w = frame.canal_half_width_mm + 27.0
    c = frame.canal_center_vertebra
    lo = np.array([-w, frame.body_front_y_mm - 2.0, -frame.body_half_height_mm - 9.0])
    hi = np.array([w, c[1] + frame.canal_half_depth_mm + 22.0, frame.body_half_height_mm + 9.0])
    context_ct = breach_context(frame)
    context_v = BreachContext(  # the same, in the vertebra frame
        np.eye(3), np.zeros(3), context_ct.body_back_y_mm, context_ct.arch_front_y_mm
    )
    return scene_v, SdfGrid(scene_v, lo, hi), context_v


@dataclass(frozen=True)
class GridInCt:
    """The vertebra-frame grid's estimate of the distance to the mesh at points in ct
    (:class:`navigation.planning.raycast.DistanceEstimate`): the mesh in the vertebra frame is the
    ct
    mesh moved by ``T_vertebra_ct``, its vertices rounded to float32 again, so the bound
    widens by ``ROUNDING_MM``."""

    sdf: SdfGrid
    T_vertebra_ct: np.ndarray
    ROUNDING_MM = 1e-3

    def estimate(self, points_ct: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T = self.T_vertebra_ct
        values, error = self.sdf.estimate(points_ct @ T[:3, :3].T + T[:3, 3])
        return values, error + self.ROUNDING_MM


def _placed(
    choice: _Choice,
    scenes: tuple,
    frame: VertebraFrame,
    pedicle: tuple[str, str, float],
    settings: PlanSettings,
    mesh_notes: list[str],
) -> tuple[Trajectory, PedicleEstimate]:
    """The chosen screw in ct: its trajectory, with its margins measured on the mesh itself
    (``scenes``: the outer surface's, the inner's or None, and the vertebra-frame grid that
    estimates the outer's distances, :class:`GridInCt`) and the record a surgeon reads,
    and the pedicle's estimate (``pedicle``: the vertebra's name, the side and its sign)."""
    scene, inner_scene, sdf = scenes
    name, side, sign = pedicle
    screw, notes = choice.screw, choice.notes
    centre, width, height = choice.isthmus
    entry_ct = frame.to_ct(choice.entry[None])[0]
    d_ct = frame.axes_ct().T @ choice.direction
    anterior_ct = entry_ct + choice.path_mm * d_ct
    medial, sagittal = angles_of(sign, choice.direction)
    margins = screw_margins(
        scene,
        entry_ct,
        d_ct,
        screw.length_mm,
        screw.diameter_mm,
        inner_scene,
        breach_context(frame),
        GridInCt(sdf, frame.T_vertebra_ct),
    )
    info = {
        "planned_by": "auto",
        "side": side,
        "isthmus_center_mm": frame.to_ct(centre[None])[0].tolist(),
        "isthmus_width_mm": width,
        "isthmus_height_mm": height,
        "path_to_anterior_cortex_mm": choice.path_mm,
        "medial_angle_deg": float(np.degrees(medial)),
        "sagittal_angle_deg": float(np.degrees(sagittal)),
        "margins": margins.to_dict(),
        "margin_required_mm": settings.margin_mm,
        "vertebra_frame": frame.to_dict(),
        "sizing": choice.sizing,
        "warnings": notes,
        "notes": mesh_notes + published_notes(name, float(np.degrees(medial)), choice.sizing),
    }
    target = entry_ct + screw.length_mm * d_ct
    centre_ct = frame.to_ct(centre[None])[0]
    estimate = PedicleEstimate(
        side, centre_ct, d_ct, width, height, entry_ct, anterior_ct, medial, sagittal
    )
    return Trajectory(f"{name} {side}", entry_ct, target, screw, info), estimate


def plan_safe_screws(
    mesh: trimesh.Trimesh,
    name: str,
    settings: PlanSettings | None = None,
    inner: trimesh.Trimesh | None = None,
) -> tuple[VertebraPlan | None, list[Trajectory], dict[str, str]]:
    """The screws a surgeon would place in one vertebra, and the pedicles refused.

    A pedicle without a safe screw (none keeps the margin, or no pedicle) is refused with the
    reason, which names the best screw found; a vertebra without a frame refuses both. Returns
    the plan (None without a frame), the safe trajectories, and ``{"L3 left": reason}``.
    """
    from common.errors import SpineNavError

    try:
        plan = plan_vertebra_full(mesh, name, inner, settings, keep_going=True)
    except SpineNavError as exc:  # no frame, or the wrong way up: the whole vertebra
        return None, [], {f"{name} {side}": str(exc) for side in ("left", "right")}
    return plan, *safe_and_refused(plan)


def safe_and_refused(plan: VertebraPlan) -> tuple[list[Trajectory], dict[str, str]]:
    """A plan's screws a surgeon would place, and its pedicles refused with the reason
    (``{"L3 left": reason}``): one that could not be planned, or whose best screw keeps no
    margin (its warning names that screw, its size and what it breaks)."""
    safe, refused = [], dict(plan.unplannable)
    for t in plan.trajectories:
        if t.info["warnings"]:  # no screw keeps the margin: a surgeon would not place it
            refused[t.name] = t.info["warnings"][0]
        else:
            safe.append(t)
    return safe, refused


def plan_vertebra(
    mesh: trimesh.Trimesh,
    name: str,
    inner: trimesh.Trimesh | None = None,
    settings: PlanSettings | None = None,
) -> list[Trajectory]:
    """One trajectory per pedicle, sized, with margins, angles and grade in ``info``."""
    return plan_vertebra_full(mesh, name, inner, settings).trajectories


def breach_context(frame: VertebraFrame) -> BreachContext:
    """Where a breach is (direction, pedicle or body) in a vertebra's frame, in ct."""
    c = frame.canal_center_vertebra
    return BreachContext(
        frame.axes_ct(),
        frame.T_ct_vertebra[:3, 3],
        c[1] - frame.canal_half_depth_mm,
        c[1] + frame.canal_half_depth_mm,
    )


def evaluate_trajectory(
    mesh: trimesh.Trimesh,
    trajectory: Trajectory,
    inner: trimesh.Trimesh | None = None,
    frame: VertebraFrame | None = None,
    margin_mm: float = TOL.margin_mm,
) -> dict:
    """Margins and grade of a given trajectory (user-entered), as ``info`` entries, with a
    warning when it leaves the bone or keeps less than ``margin_mm`` to the cortex; the breach
    is located in the vertebra's frame when one is given."""
    scene = raycasting_scene(mesh)
    inner_scene = raycasting_scene(inner) if inner is not None else None
    context = breach_context(frame) if frame is not None else None
    m = screw_margins(
        scene,
        trajectory.entry_ct,
        trajectory.direction,
        trajectory.screw.length_mm,
        trajectory.screw.diameter_mm,
        inner_scene,
        context,
    )
    warnings = []
    if m.grade != "A":
        warnings.append(f"the screw path leaves the bone: {m.describe()}")
    elif m.margin_mm < margin_mm:
        warnings.append(
            f"the screw keeps {m.margin_mm:.2f} mm to the cortex, less than the required "
            f"{margin_mm:g} mm (guide refuses it)"
        )
    return {
        "planned_by": "user",
        "margins": m.to_dict(),
        "margin_required_mm": margin_mm,
        "warnings": warnings,
    }


__all__ = [
    "OrientationError",
    "PedicleEstimate",
    "PlanSettings",
    "PlanningError",
    "VertebraPlan",
    "evaluate_trajectory",
    "plan_safe_screws",
    "plan_vertebra",
    "plan_vertebra_full",
    "safe_and_refused",
]
