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
3. **Corridor**: the straight line through the pedicle with the largest margin to the cortex
   along a whole screw (entry to 80 % of the way to the anterior cortex), searched on a grid
   of medial angles, sagittal angles and offsets around the first estimate, then refined by
   Nelder-Mead (scipy). The margin is judged past the full-entry station, as the grade is.
4. **Screw**: the largest catalogue diameter that keeps the required margin (default 1.0 mm);
   then, for that diameter, the line is moved toward the superior endplate's angle (sagittal
   angle 0 in the vertebra frame) as far as the margin allows; length: the longest catalogue
   length within 80 % of the path from the entry to the anterior cortex. The result is
   checked with the exact margins (:func:`navigation.margins.screw_margins`) and stepped down
   if it fails.

The entry is where the axis leaves the posterior cortex. Medial angle: in the axial plane of
the vertebra, toward the midline positive; sagittal angle: from the superior endplate, cranial
positive.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage
from skimage.graph import MCP_Geometric

from navigation.margins import ENTRY_SETTLE_MM, BreachContext, screw_margins
from navigation.mesh_io import raycasting_scene
from navigation.screws import Catalogue, Screw, Trajectory, load_catalogue
from navigation.vertebra_frame import OrientationError, VertebraFrame, find_frame
from robot.errors import SpineNavError

PLANNER_VERSION = 2  # bump when plans change: cached plans are keyed by it
GRID_MM = 1.0
PROBE_RADIUS_MM = 2.0  # the fan's screw radius; a wall's margin shrinks 1:1 with the radius
STATION_MM = 0.5
RING = 8
MAX_ENTRY_ZONE_MM = 10.0  # a screw must be fully inside the bone within this depth
TIP_CLEARANCE_MM = 3.0  # a screw longer than the length fraction stops this short of the cortex
MEDIAL_FAN_DEG = (-10.0, 50.0, 2.0)  # medial angles tried: from, to, step
SAGITTAL_FAN_DEG = (-14.0, 14.0, 2.0)  # sagittal angles tried (from the superior endplate)
FAN_BUFFER_MM = 0.2  # the fan's lines must beat the margin by this (grid interpolation)
PIVOT_MM = 1.5  # pivots around the isthmus centre, across and up-down
SAGITTAL_TOLERANCE_DEG = 4.0  # first choice: the largest screw within this of the endplate
CRANIAL_PEDICLE_MIN = -0.15  # isthmus height / body half-height below which z is caudal


class PlanningError(SpineNavError):
    """The mesh does not show what planning needs (a canal, a pedicle, room for a screw)."""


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

    margin_mm: float = 1.0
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


class _Sdf:
    """Signed distance of the bone on a grid in the vertebra frame, trilinear lookups."""

    def __init__(self, scene: o3d.t.geometry.RaycastingScene, lo: np.ndarray, hi: np.ndarray):
        self.lo = lo
        shape = tuple(int(n) for n in np.ceil((hi - lo) / GRID_MM) + 1)
        axes = [lo[i] + GRID_MM * np.arange(shape[i]) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)
        # Three rays vote on the sign of a search grid; exact checks use SIGN_RAYS.
        self.values = scene.compute_signed_distance(o3d.core.Tensor(grid), nsamples=3).numpy()

    def __call__(self, points: np.ndarray) -> np.ndarray:
        idx = ((points.reshape(-1, 3) - self.lo) / GRID_MM).T
        out = ndimage.map_coordinates(self.values, idx, order=1, mode="nearest")
        return out.reshape(points.shape[:-1])


def _direction(side_sign: float, medial: np.ndarray, sagittal: np.ndarray) -> np.ndarray:
    """Unit screw directions (..., 3) in the vertebra frame from the medial and sagittal
    angles (rad): anterior, toward the midline for a positive medial angle."""
    medial, sagittal = np.broadcast_arrays(np.asarray(medial, float), np.asarray(sagittal, float))
    return np.stack(
        [
            -side_sign * np.sin(medial) * np.cos(sagittal),
            -np.cos(medial) * np.cos(sagittal),
            np.sin(sagittal),
        ],
        axis=-1,
    )


def _angles(side_sign: float, d: np.ndarray) -> tuple[float, float]:
    """Medial and sagittal angles (rad) of a direction in the vertebra frame."""
    return float(np.arctan2(-side_sign * d[0], -d[1])), float(np.arcsin(np.clip(d[2], -1, 1)))


@dataclass(frozen=True)
class _Lines:
    """Screw lines evaluated on the grid (vertebra frame, mm), one row per line.

    ``ok`` is False where the pivot is outside the bone or the line never leaves it.
    ``margin_mm`` is a wall's margin past the full-entry station (negative: breach).
    """

    ok: np.ndarray
    entry: np.ndarray
    direction: np.ndarray
    path_mm: np.ndarray
    margin_mm: np.ndarray
    full_entry_mm: np.ndarray


def _evaluate(
    sdf: _Sdf,
    p: np.ndarray,
    d: np.ndarray,
    radius: float,
    fraction: float,
    arch_y: float,
    min_length: float = 0.0,
) -> _Lines:
    """Entry, path to the anterior cortex and margin of screws along lines through the
    pivots ``p`` (N, 3) with directions ``d`` (N, 3), a screw being ``fraction`` of the path
    long (at least ``min_length`` if the path leaves ``TIP_CLEARANCE_MM`` beyond it) and
    ``radius`` thick. The margin is judged as the grade is: a breach past the
    full-entry station, a wall's margin from ``ENTRY_SETTLE_MM`` past it in front of the
    arch (``arch_y``) (vectorised over the lines, on the interpolated grid)."""
    n = len(d)
    rows = np.arange(n)
    s = np.arange(-45.0, 75.0, STATION_MM)
    i0 = int(np.searchsorted(s, 0.0))
    vals = sdf(p[:, None, :] + s[None, :, None] * d[:, None, :])  # (N, K)
    out = vals >= 0.0
    before, after = out[:, :i0], out[:, i0:]
    ok = ~out[:, i0] & before.any(axis=1) & after.any(axis=1)
    ib = i0 - 1 - np.argmax(before[:, ::-1], axis=1)
    ia = np.minimum(i0 + np.argmax(after, axis=1), len(s) - 1)
    ib = np.clip(ib, 0, len(s) - 2)
    vb, vb1 = vals[rows, ib], vals[rows, ib + 1]
    va1, va = vals[rows, np.maximum(ia - 1, 0)], vals[rows, ia]
    with np.errstate(divide="ignore", invalid="ignore"):
        s_in = s[ib] + STATION_MM * np.nan_to_num(vb / (vb - vb1))
        s_out = s[ia - 1] + STATION_MM * np.nan_to_num(-va1 / (va - va1))
    path = np.where(ok, s_out - s_in, 0.0)
    entry = p + s_in[:, None] * d
    length = np.maximum(fraction * path, np.minimum(min_length, path - TIP_CLEARANCE_MM))
    step = 2.0 * STATION_MM  # along the screw: the grid is 1 mm, finer buys nothing
    t = step * np.arange(int(np.ceil(max(length.max(), step) / step)) + 1)
    valid = t[None, :] <= length[:, None] + 1e-9  # (N, S)
    u = np.cross(d, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(d, u)
    a = np.linspace(0.0, 2 * np.pi, RING, endpoint=False)
    ring = radius * (np.cos(a)[None, :, None] * u[:, None] + np.sin(a)[None, :, None] * v[:, None])
    pts = (
        entry[:, None, None, :] + t[None, :, None, None] * d[:, None, None, :] + ring[:, None, :, :]
    )
    side = sdf(pts)  # (N, S, RING)
    worst = np.where(valid, side.max(axis=2), -np.inf)
    all_in = np.all(side < 0.0, axis=2) & valid
    entered = all_in.any(axis=1)
    k = np.argmax(all_in, axis=1)
    t_full = np.where(entered, t[k], length)
    past = t[None, :] >= t_full[:, None]
    settled = t[None, :] >= t_full[:, None] + ENTRY_SETTLE_MM
    settled &= (entry[:, 1:2] + t[None, :] * d[:, 1:2]) <= arch_y
    judged = np.where(past & (settled | (worst > 0.0)), worst, -np.inf)
    top = judged.max(axis=1)
    margin = np.where(np.isfinite(top), -top, -worst.max(axis=1))
    margin = np.where(entered, margin, -worst.max(axis=1))
    return _Lines(ok, entry, d, path, np.where(ok, margin, -np.inf), t_full)


def _pedicle_path(
    sdf: _Sdf, frame: VertebraFrame, sign: float, side: str, body_y: float
) -> tuple[np.ndarray, np.ndarray]:
    """The pedicle's centre line and its isthmus, from the bone's medial axis.

    On one side of the midline the body joins the posterior arch only through that side's
    pedicle. The cheapest path from the deepest point of the half-body into the arch, where
    a step costs more the nearer it runs to the cortex (skimage's minimum-cost path, cost
    1/depth^2), keeps to the middle of the bone and threads the pedicle through its centre;
    it ends where it first reaches the arch behind the canal. The isthmus is the path's
    shallowest point between the canal's walls; the pedicle's axis the line fitted to the
    path within 6 mm of it.

    Returns the isthmus centre and the axis (anterior, unit), in the vertebra frame.
    """
    c = frame.canal_center_vertebra
    y_back = c[1] + frame.canal_half_depth_mm
    xs = sdf.lo[0] + GRID_MM * np.arange(sdf.values.shape[0])
    ys = sdf.lo[1] + GRID_MM * np.arange(sdf.values.shape[1])
    ix = np.flatnonzero(sign * xs > 0.5)  # this side only
    depth = -sdf.values[ix]
    shape = depth.shape
    inside = depth > 0.0
    body = inside & (ys < body_y - 2.0)[None, :, None]
    arch = inside & (ys > y_back + 2.0)[None, :, None]
    if not body.any() or not arch.any():
        raise PlanningError(f"no {side} pedicle: the bone shows no body or arch on this side")
    start = np.unravel_index(np.argmax(np.where(body, depth, -1.0)), shape)
    mcp = MCP_Geometric(np.where(inside, 1.0 / np.maximum(depth, 0.25) ** 2, 1e6))
    cumulative, _ = mcp.find_costs([start])
    end = np.unravel_index(np.argmin(np.where(arch, cumulative, np.inf)), shape)
    idx = np.array(mcp.traceback(end))
    if not np.isfinite(cumulative[end]) or np.any(depth[tuple(idx.T)] <= 0.0):
        raise PlanningError(f"no {side} pedicle: the body and the arch are not joined")
    pts = np.column_stack([xs[ix][idx[:, 0]], ys[idx[:, 1]], sdf.lo[2] + GRID_MM * idx[:, 2]])
    d_path = depth[tuple(idx.T)]
    zone = (pts[:, 1] >= body_y) & (pts[:, 1] <= y_back - 3.0)
    if zone.sum() < 2:
        zone[:] = True
    k = np.flatnonzero(zone)[np.argmin(d_path[zone])]
    q = pts[np.linalg.norm(pts - pts[k], axis=1) <= 6.0]
    _, _, Vt = np.linalg.svd(q - q.mean(axis=0))
    axis = Vt[0] if Vt[0][1] < 0 else -Vt[0]
    centre = q.mean(axis=0) + ((pts[k] - q.mean(axis=0)) @ axis) * axis
    if sdf(centre[None])[0] >= 0.0:
        centre = pts[k]
    return centre, axis


def _reach(sdf: _Sdf, p: np.ndarray, direction: np.ndarray) -> float:
    """Distance from an inside point to the surface along a direction (mm)."""
    t = np.arange(0.0, 40.0, 0.1)
    out = np.flatnonzero(sdf(p + t[:, None] * direction) >= 0.0)
    return float(t[out[0]]) if out.size else 40.0


def _isthmus(sdf: _Sdf, centre: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Centre the isthmus point in its section (across and up-down); width and height."""
    u = np.cross(axis, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    for _ in range(2):
        reach = [_reach(sdf, centre, w) for w in (u, -u, v, -v)]
        centre = centre + 0.5 * (reach[0] - reach[1]) * u + 0.5 * (reach[2] - reach[3]) * v
    return centre, reach[0] + reach[1], reach[2] + reach[3]


def _choose(
    sagittal: np.ndarray, surplus: np.ndarray, prefer: float
) -> tuple[float, int, float] | None:
    """The sagittal angle nearest the endplate's (0) with a safe medial angle, and at it the
    medial angle in the middle of the best safe run (the corridor's bisector: the most
    angular room either way).

    ``surplus`` (medial, sagittal) is each line's margin beyond the required one (safe where
    >= 0). A run's weight is its surplus capped at 1 mm, summed; the medial angle is the
    weighted centre of the run, a continuous function of the bone, so a slightly moved copy
    of a vertebra gets a slightly moved screw, not the neighbouring run's. Of several runs,
    the one holding the pedicle's own medial angle (fractional index ``prefer``) wins, else
    the heaviest. Returns the medial index (fractional), the sagittal index and the run's
    weight.
    """
    for j in np.argsort(np.abs(sagittal), kind="stable"):
        ok = surplus[:, j] >= 0.0
        if not ok.any():
            continue
        best = None
        labels, n = ndimage.label(ok)
        for lab in range(1, n + 1):
            i = np.flatnonzero(labels == lab)
            w = np.clip(surplus[i, j], 0.0, 1.0) + 1e-3
            weight = float(w.sum())
            holds = i[0] - 0.5 <= prefer <= i[-1] + 0.5
            key = (holds, weight)
            if best is None or key > best[0]:
                best = (key, (float((w * i).sum() / w.sum()), int(j), weight))
        return best[1]
    return None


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
    sdf: _Sdf,
    sign: float,
    frame: VertebraFrame,
    side: str,
    settings: PlanSettings,
    context_v: BreachContext,
) -> _Choice:
    """The screw and its line for one pedicle (vertebra frame), checked with the exact
    margins and stepped down (diameter, then length) until it keeps the margin."""
    catalogue = settings.screws()
    centre, axis = _pedicle_path(sdf, frame, sign, side, context_v.body_back_y_mm)
    centre, width, height = _isthmus(sdf, centre, axis)
    medial_axis, _ = _angles(sign, axis)
    medial = np.deg2rad(
        np.arange(*MEDIAL_FAN_DEG)
        if False
        else np.arange(MEDIAL_FAN_DEG[0], MEDIAL_FAN_DEG[1] + 1e-9, MEDIAL_FAN_DEG[2])
    )
    sagittal = np.deg2rad(
        np.arange(SAGITTAL_FAN_DEG[0], SAGITTAL_FAN_DEG[1] + 1e-9, SAGITTAL_FAN_DEG[2])
    )
    prefer = (medial_axis - medial[0]) / (medial[1] - medial[0])
    M, G = np.meshgrid(medial, sagittal, indexing="ij")
    d = _direction(sign, M.ravel(), G.ravel())
    # Pivots: the isthmus centre and four points around it in its section.
    u = np.cross(axis, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    offsets = [(0.0, 0.0), (-PIVOT_MM, 0.0), (PIVOT_MM, 0.0), (0.0, -PIVOT_MM), (0.0, PIVOT_MM)]
    pivots = np.array([centre + a * u + b * v for a, b in offsets])
    P, D = len(pivots), len(d)
    fan = _evaluate(
        sdf,
        np.repeat(pivots, D, axis=0),
        np.tile(d, (P, 1)),
        PROBE_RADIUS_MM,
        settings.length_fraction,
        context_v.arch_front_y_mm,
        catalogue.lengths_mm[0],
    )
    usable = (
        fan.ok
        & (fan.full_entry_mm <= MAX_ENTRY_ZONE_MM)
        & (fan.path_mm >= catalogue.lengths_mm[0] + TIP_CLEARANCE_MM)
    )
    room = np.where(usable, fan.margin_mm + PROBE_RADIUS_MM, -np.inf).reshape(P, *M.shape)
    isthmus = (centre, width, height)

    def exact(
        entry: np.ndarray, direction: np.ndarray, path: float, diameter: float
    ) -> tuple[_Choice, object] | None:
        """The longest catalogue screw on a line that keeps the margin (exact check)."""
        length = catalogue.longest_length(settings.length_fraction * path)
        lengths = [n for n in catalogue.lengths_mm if length is not None and n <= length][::-1]
        # A short path: the shortest screw, if it stops TIP_CLEARANCE_MM short of the cortex.
        short = [n for n in catalogue.lengths_mm if n <= path - TIP_CLEARANCE_MM][:1]
        lengths = lengths or short
        for n in lengths:
            m = screw_margins(scene_v, entry, direction, n, diameter, None, context_v)
            if m.grade == "A" and m.margin_mm >= settings.margin_mm - 1e-6:
                return _Choice(Screw(diameter, n), entry, direction, path, isthmus, []), m
        return None

    first = catalogue.largest_diameter(min(width, height) - 2.0 * settings.margin_mm)
    diameters = [x for x in catalogue.diameters_mm if x <= (first or catalogue.diameters_mm[0])]
    near_endplate = np.abs(np.degrees(sagittal)) <= SAGITTAL_TOLERANCE_DEG
    for allowed in (near_endplate, np.ones_like(near_endplate)):
        for diameter in diameters[::-1]:
            # A wall's margin for this screw: the probe's less the extra radius. Of the
            # pivots, the one with the most angular room.
            surplus = room - 0.5 * diameter - settings.margin_mm - FAN_BUFFER_MM
            surplus = np.where(allowed[None, None, :], surplus, -np.inf)
            picks = [(_choose(sagittal, surplus[q], prefer), q) for q in range(P)]
            picks = [(c, q) for c, q in picks if c is not None]
            if not picks:
                continue
            (i, j, _), q = max(picks, key=lambda x: (x[0][2], -x[1]))
            m_angle = np.interp(i, np.arange(len(medial)), medial)
            direction = _direction(sign, m_angle, sagittal[j])
            line = _evaluate(
                sdf,
                pivots[q][None],
                direction[None],
                PROBE_RADIUS_MM,
                settings.length_fraction,
                context_v.arch_front_y_mm,
                catalogue.lengths_mm[0],
            )
            if not line.ok[0]:
                continue
            found = exact(line.entry[0], line.direction[0], float(line.path_mm[0]), diameter)
            if found is not None:
                return found[0]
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
) -> VertebraPlan:
    """Find the vertebra's frame (unless given) and both pedicles, and plan one screw in each.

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
    sdf = _Sdf(scene_v, lo, hi)
    body_back = c[1] - frame.canal_half_depth_mm
    arch_front = c[1] + frame.canal_half_depth_mm
    context_v = BreachContext(np.eye(3), np.zeros(3), body_back, arch_front)
    context_ct = BreachContext(frame.axes_ct(), frame.T_ct_vertebra[:3, 3], body_back, arch_front)
    plan = VertebraPlan(frame)
    heights = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        try:
            choice = _screw_for(scene_v, sdf, sign, frame, side, settings, context_v)
        except PlanningError as exc:
            raise PlanningError(f"{name} {side}: {exc}") from None
        screw, notes = choice.screw, choice.notes
        centre, width, height = choice.isthmus
        heights.append(centre[2] / max(frame.body_half_height_mm, 1.0))
        entry_ct = frame.to_ct(choice.entry[None])[0]
        d_ct = frame.axes_ct().T @ choice.direction
        anterior_ct = entry_ct + choice.path_mm * d_ct
        medial, sagittal = _angles(sign, choice.direction)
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
    if np.mean(heights) < CRANIAL_PEDICLE_MIN:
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
) -> dict:
    """Margins and grade of a given trajectory (user-entered), as ``info`` entries; the breach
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
    return {"planned_by": "user", "margins": m.to_dict(), "warnings": warnings}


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
