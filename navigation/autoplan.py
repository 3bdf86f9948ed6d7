"""Automatic pedicle-screw planning that follows each pedicle in 3D, in the vertebra's frame.

Human and pig vertebrae alike, tilted, rotated or lordotic: everything is done in the
vertebra's own frame (:mod:`navigation.vertebra_frame`), so a rotated or moved copy of a mesh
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
   (:func:`navigation.corridor.choose_corridor`): a continuous function of the bone, chosen
   before and independently of the screw size, so a moved copy gets the same line.
4. **Screw**: on that line, the largest catalogue diameter that keeps the required margin
   (default 1.0 mm) and the longest catalogue length within 80 % of the path from the entry
   to the anterior cortex, checked with the exact margins
   (:func:`navigation.margins.screw_margins`) and stepped down if it fails; the fan's single
   best line is the fall-back.

The entry is where the axis leaves the posterior cortex. Medial angle: in the axial plane of
the vertebra, toward the midline positive; sagittal angle: from the superior endplate, cranial
positive.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh

from navigation.corridor import (
    PROBE_RADIUS_MM,
    TIP_CLEARANCE_MM,
    PlanningError,
    SdfGrid,
    angles_of,
    axial_basis,
    centre_isthmus,
    choose_corridor,
    direction_from_angles,
    evaluate_lines,
    fan_angles,
    pedicle_path,
)
from navigation.formats.catalogue import load_catalogue
from navigation.margins import BreachContext, screw_margins
from navigation.raycast import raycasting_scene
from navigation.screws import Catalogue, Screw, Trajectory
from navigation.tolerances import TOL
from navigation.vertebra_frame import OrientationError, VertebraFrame, find_frame

PLANNER_VERSION = 5  # bump when plans change: cached plans are keyed by it
MAX_ENTRY_ZONE_MM = 10.0  # a screw must be fully inside the bone within this depth
MEDIAL_FAN_DEG = (-10.0, 50.0, 2.0)  # medial angles tried: from, to, step
SAGITTAL_FAN_DEG = (-14.0, 14.0, 2.0)  # sagittal angles tried (from the superior endplate)
SIZE_SLACK_MM = 0.25  # the exact check may allow a screw this much thicker than the grid
PIVOT_MM = 1.5  # pivots around the isthmus centre, across and up-down
CRANIAL_PEDICLE_MIN = -0.15  # isthmus height / body half-height below which z is caudal


@dataclass(frozen=True)
class PlanSettings:
    """What the planner aims for.

    Attributes
    ----------
    margin_mm : float
        Required distance from the screw surface to the cortex past the full-entry station.
    length_fraction : float
        Screw length as a fraction of the path from the entry to the anterior cortex.
    catalogue : Catalogue or None
        Screws to choose from (None: the shipped catalogue).
    """

    margin_mm: float = TOL.margin_mm
    length_fraction: float = 0.8
    catalogue: Catalogue | None = None

    def screws(self) -> Catalogue:
        return self.catalogue or load_catalogue()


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


def _screw_for(
    scene_v: o3d.t.geometry.RaycastingScene,
    sdf: SdfGrid,
    sign: float,
    frame: VertebraFrame,
    side: str,
    settings: PlanSettings,
    context_v: BreachContext,
) -> _Choice:
    """The screw and its line for one pedicle (vertebra frame), checked with the exact
    margins and stepped down (diameter, then length) until it keeps the margin."""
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

    def lines(p: np.ndarray, d: np.ndarray):
        return evaluate_lines(
            sdf,
            p,
            d,
            PROBE_RADIUS_MM,
            settings.length_fraction,
            context_v.arch_front_y_mm,
            catalogue.lengths_mm[0],
        )

    fan = lines(np.repeat(pivots, D, axis=0), np.tile(d, (P, 1)))
    usable = (
        fan.ok
        & (fan.full_entry_mm <= MAX_ENTRY_ZONE_MM)
        & (fan.path_mm >= catalogue.lengths_mm[0] + TIP_CLEARANCE_MM)
    )
    room = np.where(usable, fan.margin_mm + PROBE_RADIUS_MM, -np.inf).reshape(P, *M.shape)
    isthmus = (centre, width, height)

    def exact(
        entry: np.ndarray, direction: np.ndarray, path: float, diameter: float
    ) -> _Choice | None:
        """The longest catalogue screw on a line that keeps the margin (exact check)."""
        length = catalogue.longest_length(settings.length_fraction * path)
        lengths = [n for n in catalogue.lengths_mm if length is not None and n <= length][::-1]
        # A short path: the shortest screw, if it stops TIP_CLEARANCE_MM short of the cortex.
        short = [n for n in catalogue.lengths_mm if n <= path - TIP_CLEARANCE_MM][:1]
        lengths = lengths or short
        for n in lengths:
            m = screw_margins(scene_v, entry, direction, n, diameter, None, context_v)
            if m.grade == "A" and m.margin_mm >= settings.margin_mm - 1e-6:
                return _Choice(Screw(diameter, n), entry, direction, path, isthmus, [])
        return None

    corridor = choose_corridor(room, pivots, medial, sagittal)
    candidates = [] if corridor is None else [corridor.as_line(), corridor.best, corridor.widest]
    first = catalogue.largest_diameter(min(width, height) - 2.0 * settings.margin_mm)
    for pivot, m_angle, s_angle in candidates:
        # The corridor first, then sized: the largest diameter its room allows, stepped down
        # on the exact check.
        line = lines(pivot[None], direction_from_angles(sign, m_angle, s_angle)[None])
        if not line.ok[0]:
            continue
        fits = 2.0 * (float(line.margin_mm[0]) + PROBE_RADIUS_MM - settings.margin_mm)
        top = min(fits + 2.0 * SIZE_SLACK_MM, first or catalogue.diameters_mm[0])
        for diameter in [x for x in catalogue.diameters_mm if x <= top][::-1]:
            found = exact(line.entry[0], line.direction[0], float(line.path_mm[0]), diameter)
            if found is not None:
                return found
    # No screw keeps the margin: the smallest on the line with the most room, said so.
    if not np.isfinite(room).any():
        raise PlanningError(
            f"no room for the shortest catalogue screw ({catalogue.diameters_mm[0]:.1f} x "
            f"{catalogue.lengths_mm[0]:.0f} mm): isthmus {width:.1f} x {height:.1f} mm"
        )
    k = int(np.argmax(room))
    path = float(fan.path_mm[k])
    n = catalogue.longest_length(settings.length_fraction * path) or catalogue.lengths_mm[0]
    diameter = catalogue.diameters_mm[0]
    m = screw_margins(scene_v, fan.entry[k], fan.direction[k], n, diameter, None, context_v)
    note = (
        f"no screw keeps the required {settings.margin_mm:.1f} mm margin; the best, with the "
        f"most room, is {Screw(diameter, n).name}: {m.describe()}"
    )
    return _Choice(Screw(diameter, n), fan.entry[k], fan.direction[k], path, isthmus, [note])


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
    scene = raycasting_scene(mesh)
    frame = frame or find_frame(mesh, scene)
    mesh_v = mesh.copy()
    mesh_v.apply_transform(frame.T_vertebra_ct)
    scene_v = raycasting_scene(mesh_v)
    inner_scene = raycasting_scene(inner) if inner is not None else None
    w = frame.canal_half_width_mm + 27.0
    c = frame.canal_center_vertebra
    lo = np.array([-w, frame.body_front_y_mm - 2.0, -frame.body_half_height_mm - 9.0])
    hi = np.array([w, c[1] + frame.canal_half_depth_mm + 22.0, frame.body_half_height_mm + 9.0])
    sdf = SdfGrid(scene_v, lo, hi)
    context_ct = breach_context(frame)
    context_v = BreachContext(  # the same, in the vertebra frame
        np.eye(3), np.zeros(3), context_ct.body_back_y_mm, context_ct.arch_front_y_mm
    )
    plan = VertebraPlan(frame)
    heights = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        try:
            choice = _screw_for(scene_v, sdf, sign, frame, side, settings, context_v)
        except PlanningError as exc:
            if not keep_going:
                raise PlanningError(f"{name} {side}: {exc}") from None
            plan.unplannable[f"{name} {side}"] = str(exc)
            continue
        screw, notes = choice.screw, choice.notes
        centre, width, height = choice.isthmus
        heights.append(centre[2] / max(frame.body_half_height_mm, 1.0))
        entry_ct = frame.to_ct(choice.entry[None])[0]
        d_ct = frame.axes_ct().T @ choice.direction
        anterior_ct = entry_ct + choice.path_mm * d_ct
        medial, sagittal = angles_of(sign, choice.direction)
        margins = screw_margins(
            scene, entry_ct, d_ct, screw.length_mm, screw.diameter_mm, inner_scene, context_ct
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
            "warnings": notes,
        }
        target = entry_ct + screw.length_mm * d_ct
        plan.trajectories.append(Trajectory(f"{name} {side}", entry_ct, target, screw, info))
        plan.pedicles.append(
            PedicleEstimate(
                side,
                frame.to_ct(centre[None])[0],
                d_ct,
                width,
                height,
                entry_ct,
                anterior_ct,
                medial,
                sagittal,
            )
        )
    if heights and np.mean(heights) < CRANIAL_PEDICLE_MIN:
        raise OrientationError(
            "orientation: the pedicles sit in the caudal half of the body, so +z points "
            "inferior (a mirrored or upside-down mesh?)"
        )
    return plan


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
    "plan_vertebra",
    "plan_vertebra_full",
]
