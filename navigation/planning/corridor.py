"""The corridor search of the planner: a signed-distance grid of the bone in the vertebra
frame, screw lines evaluated on it in batches, the pedicle's centre line from the bone's medial
axis, and the choice of the corridor's bisector (used by :mod:`navigation.planning.autoplan`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage
from skimage.graph import MCP_Geometric

from common.errors import SpineNavError
from navigation.planning.margins import ENTRY_SETTLE_MM
from navigation.planning.raycast import occupancy
from navigation.planning.trilinear import along_lines, ring_max, trilinear
from navigation.planning.vertebra_frame import VertebraFrame

GRID_MM = 1.0
BAND_MM = 6.0  # exact distances within this inside the surface (where margins are decided)
OUTSIDE_BAND_MM = 2.0  # and this outside (a line's crossings; beyond, only "a breach")
PROBE_RADIUS_MM = 2.0  # the fan's screw radius; a wall's margin shrinks 1:1 with the radius
STATION_MM = 0.5
RING = 8
FINE_RING = 12
FINE_ENTRY_MM = 14.0  # the entry zone (10 mm) and the settling past it (2 mm), and some
ISTHMUS_SHIFT_MM = 2.5  # the isthmus centre stays this close to the pedicle's path
TIP_CLEARANCE_MM = 3.0  # a screw longer than the length fraction stops this short of the cortex


class PlanningError(SpineNavError):
    """The mesh does not show what planning needs (a canal, a pedicle, room for a screw)."""


class SdfGrid:
    """Signed distance of the bone on a grid in the vertebra frame, trilinear lookups.

    Exact distances (open3d's closest-point queries, the costly part) are computed only in a
    band from ``BAND_MM`` inside the surface, where screw margins are decided, to
    ``OUTSIDE_BAND_MM`` outside it, where a line's crossings of the cortex are interpolated;
    deeper or farther grid points take the Euclidean distance transform of the occupancy
    (scipy), which is within a voxel of the truth and only ever says "far from the wall" or
    "a breach of more than 2 mm" (a breach's size decides no choice). The sign is the
    occupancy's (:func:`navigation.planning.raycast.occupancy`: ray parity along the grid's lines).
    """

    def __init__(self, scene: o3d.t.geometry.RaycastingScene, lo: np.ndarray, hi: np.ndarray):
        # The box widened to whole voxels of the frame's own lattice: a moved copy of the bone
        # in the same frame is sampled at the same points, whatever box its landmarks gave.
        lo = np.floor(np.asarray(lo, float) / GRID_MM) * GRID_MM
        hi = np.ceil(np.asarray(hi, float) / GRID_MM) * GRID_MM
        self.lo = lo
        shape = tuple(int(n) for n in np.ceil((hi - lo) / GRID_MM) + 1)
        inside = occupancy(scene, lo, shape, GRID_MM)
        # Distance to the other class's voxel centres, less half a voxel: the surface lies
        # between them.
        approx = GRID_MM * np.where(
            inside,
            -ndimage.distance_transform_edt(inside),
            ndimage.distance_transform_edt(~inside),
        )
        approx -= np.sign(approx) * 0.5 * GRID_MM
        band = (approx >= -BAND_MM) & (approx <= OUTSIDE_BAND_MM)
        points = (lo + GRID_MM * np.argwhere(band)).astype(np.float32)  # the band's centres
        exact = scene.compute_distance(o3d.core.Tensor(points)).numpy()
        approx[band] = np.where(inside[band], -exact, exact)
        self.values = approx.astype(np.float32)
        self._exact = band.astype(np.float32)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """The grid's signed distance (mm, float32) at points (..., 3) (vertebra frame, mm),
        trilinear, the nearest face's value beyond the box: scipy's ``map_coordinates``
        (order 1, ``nearest``), bit for bit (:func:`navigation.planning.trilinear.trilinear`)."""
        return trilinear(self.values, points, self.lo, GRID_MM, "nearest")

    def along(self, p: np.ndarray, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The grid's values (N, K) on lines through ``p`` (N, 3) along ``d`` (N, 3) at the
        stations ``s`` (K,): ``self(p[:, None, :] + s[None, :, None] * d[:, None, :])``, bit
        for bit, without the points' array (:func:`navigation.planning.trilinear.along_lines`)."""
        return along_lines(self.values, p, s, d, self.lo, GRID_MM)

    def ring_max(
        self, entry: np.ndarray, t: np.ndarray, d: np.ndarray, ring: np.ndarray
    ) -> np.ndarray:
        """The largest of the grid's values (N, S) on rings ``ring`` (N, R, 3) about lines from
        ``entry`` (N, 3) along ``d`` (N, 3) at the stations ``t`` (S,): ``self(entry[:, None,
        None, :] + t[None, :, None, None] * d[:, None, None, :] + ring[:, None, :, :])
        .max(axis=2)``, bit for bit (:func:`navigation.planning.trilinear.ring_max`)."""
        return ring_max(self.values, entry, t, d, ring, self.lo, GRID_MM)

    def estimate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The grid's signed distance at points (M, 3) and a bound on its error (M,), mm
        (:class:`navigation.planning.raycast.DistanceEstimate`): ``EXACT_ERROR_MM`` where all eight
        voxel centres it interpolates hold exact distances (the band), ``FAR_ERROR_MM`` where
        some hold the distance transform's, infinite outside the grid's box."""
        idx = ((points.reshape(-1, 3) - self.lo) / GRID_MM).T
        exact = trilinear(self._exact, points.reshape(-1, 3), self.lo, GRID_MM, "constant")
        top = np.array(self.values.shape, float)[:, None] - 1.0
        boxed = np.all((idx >= 0.0) & (idx <= top), axis=0)
        error = np.where(exact >= 1.0 - 1e-6, EXACT_ERROR_MM, FAR_ERROR_MM)
        return self(points).reshape(-1), np.where(boxed, error, np.inf)


# The trilinear value at a point whose eight voxel centres hold exact signed distances is within
# this of the point's own (a 1-Lipschitz function: the weights' sum of the corners' distances
# to the point is at most sqrt(sum of the weights' squared distances) = GRID_MM * sqrt(3) / 2
# = 0.87 mm), with room for float32 rounding.
EXACT_ERROR_MM = 0.9 * GRID_MM
# Where some are the distance transform's (more than BAND_MM deep, or OUTSIDE_BAND_MM out):
# the distance to the other class's nearest voxel centre, less half a voxel, is within a voxel
# diagonal of the truth on a surface with no feature finer than a voxel; with the
# interpolation's 0.87 mm, rounded up.
FAR_ERROR_MM = 3.0 * GRID_MM


def direction_from_angles(side_sign: float, medial: np.ndarray, sagittal: np.ndarray) -> np.ndarray:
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


def axial_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors across screw directions ``d`` (..., 3): ``u`` in the vertebra's axial
    plane (left-right for a screw along y), ``v = d x u`` (cranial-caudal)."""
    u = np.cross(d, [0.0, 0.0, 1.0])
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    return u, np.cross(d, u)


def fan_angles(spec: tuple[float, float, float]) -> np.ndarray:
    """Angles (rad) from ``(from_deg, to_deg, step_deg)``, both ends included."""
    return np.deg2rad(np.arange(spec[0], spec[1] + 1e-9, spec[2]))


def angles_of(side_sign: float, d: np.ndarray) -> tuple[float, float]:
    """Medial and sagittal angles (rad) of a direction in the vertebra frame."""
    return float(np.arctan2(-side_sign * d[0], -d[1])), float(np.arcsin(np.clip(d[2], -1, 1)))


@dataclass(frozen=True)
class Lines:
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


@dataclass(frozen=True)
class LineRooms:
    """Screws of one radius along lines, station by station (vertebra frame, mm): what
    :func:`screw_rooms` measured, from which the margin of a screw of any length up to the
    longest measured follows without sampling again.

    Attributes
    ----------
    ok, entry, direction, path_mm : as in :class:`Lines`.
    t : (S,) ndarray
        Stations along the screw from the entry, mm.
    judged : (N, S) ndarray
        The station's worst ring value (signed distance, positive outside) where it counts
        for the margin or as a breach, -inf elsewhere.
    worst : (N, S) ndarray
        The station's worst ring value (-inf beyond the longest screw).
    full_entry_mm : (N,) ndarray
    """

    ok: np.ndarray
    entry: np.ndarray
    direction: np.ndarray
    path_mm: np.ndarray
    t: np.ndarray
    judged: np.ndarray
    worst: np.ndarray
    full_entry_mm: np.ndarray

    def margin(self, length: np.ndarray | float) -> np.ndarray:
        """The margin (N,) of screws ``length`` long (scalar or per line), mm: a wall's past
        the full-entry station, the tip's distance to the anterior cortex along the axis
        included; -inf where the line is not usable."""
        length = np.broadcast_to(np.asarray(length, float), self.ok.shape)
        within = self.t[None, :] <= length[:, None] + 1e-9
        top = np.where(within, self.judged, -np.inf).max(axis=1)
        fallback = -np.where(within, self.worst, -np.inf).max(axis=1)
        m = np.where(np.isfinite(top), -top, fallback)
        m = np.where(self.full_entry_mm <= length, m, fallback)
        m = np.minimum(m, self.path_mm - length)  # the tip stays short of the anterior cortex
        return np.where(self.ok, m, -np.inf)


def line_paths(sdf: SdfGrid, p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
    """Where lines through the pivots ``p`` (N, 3) along ``d`` (N, 3) enter the bone behind
    the pivot and leave it in front (vertebra frame, mm, interpolated on the grid).

    Returns ``ok`` (N,) (False where the pivot is outside the bone or the line never leaves
    it), ``entry`` (N, 3) and ``path`` (N,), the chord from the entry to the far cortex.
    """
    rows = np.arange(len(d))
    s = np.arange(-45.0, 75.0, STATION_MM)
    i0 = int(np.searchsorted(s, 0.0))
    vals = sdf.along(p, s, d)  # (N, K)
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
    return ok, p + s_in[:, None] * d, np.where(ok, s_out - s_in, 0.0)


def screw_rooms(
    sdf: SdfGrid,
    p: np.ndarray,
    d: np.ndarray,
    radius: float,
    longest: float,
    arch_y: float,
    paths: tuple[np.ndarray, ...] | None = None,
    fine: bool = False,
) -> LineRooms:
    """Screws ``radius`` thick along lines through the pivots ``p`` (N, 3) with directions
    ``d`` (N, 3), measured station by station up to ``longest`` mm from the entry (vectorised
    over the lines, on the interpolated grid; ``paths`` from :func:`line_paths` when already
    known). The margin is judged as the grade is: a breach past the full-entry station, a
    wall's margin from ``ENTRY_SETTLE_MM`` past it in front of the arch (``arch_y``)."""
    ok, entry, path = paths if paths is not None else line_paths(sdf, p, d)
    # Along the screw every 1 mm and 8 points around (the grid is 1 mm); ``fine``: every
    # 0.5 mm through the entry zone, where the full-entry station decides where the margin is
    # judged, and 12 points around.
    step = 2.0 * STATION_MM
    t = step * np.arange(int(np.ceil(max(longest, step) / step)) + 1)
    if fine:
        t = np.union1d(np.arange(0.0, FINE_ENTRY_MM, STATION_MM), t)
    u, v = axial_basis(d)
    a = np.linspace(0.0, 2 * np.pi, FINE_RING if fine else RING, endpoint=False)
    ring = radius * (np.cos(a)[None, :, None] * u[:, None] + np.sin(a)[None, :, None] * v[:, None])
    worst = sdf.ring_max(entry, t, d, ring)  # (N, S): each station's worst ring point
    all_in = worst < 0.0  # the whole ring inside
    entered = all_in.any(axis=1)
    k = np.argmax(all_in, axis=1)
    t_full = np.where(entered, t[k], np.inf)
    past = t[None, :] >= t_full[:, None]
    settled = t[None, :] >= t_full[:, None] + ENTRY_SETTLE_MM
    settled &= (entry[:, 1:2] + t[None, :] * d[:, 1:2]) <= arch_y
    judged = np.where(past & (settled | (worst > 0.0)), worst, -np.inf)
    return LineRooms(ok, entry, d, path, t, judged, worst, t_full)


def evaluate_lines(
    sdf: SdfGrid,
    p: np.ndarray,
    d: np.ndarray,
    radius: float,
    fraction: float,
    arch_y: float,
    min_length: float = 0.0,
) -> Lines:
    """Entry, path to the anterior cortex and margin of screws along lines through the
    pivots ``p`` (N, 3) with directions ``d`` (N, 3), a screw being ``fraction`` of the path
    long (at least ``min_length`` if the path leaves ``TIP_CLEARANCE_MM`` beyond it) and
    ``radius`` thick (:func:`screw_rooms`)."""
    paths = line_paths(sdf, p, d)
    path = paths[2]
    length = np.maximum(fraction * path, np.minimum(min_length, path - TIP_CLEARANCE_MM))
    rooms = screw_rooms(sdf, p, d, radius, float(length.max(initial=0.0)), arch_y, paths)
    margin = rooms.margin(length)
    t_full = np.where(np.isfinite(rooms.full_entry_mm), rooms.full_entry_mm, length)
    return Lines(rooms.ok, rooms.entry, d, rooms.path_mm, margin, t_full)


def pedicle_path(
    sdf: SdfGrid, frame: VertebraFrame, sign: float, side: str, body_y: float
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
    # Up to the first row of the arch: a path's first arch voxel lies in it (a step moves one
    # row), and costs are positive, so the cheapest arch voxel is there; rows behind it would
    # only cost the search time.
    first_arch_row = int(np.searchsorted(ys, y_back + 2.0, side="right"))
    ys = ys[: first_arch_row + 1]
    depth = -sdf.values[ix, : first_arch_row + 1]
    shape = depth.shape
    inside = depth > 0.0
    body = inside & (ys < body_y - 2.0)[None, :, None]
    arch = inside & (ys > y_back + 2.0)[None, :, None]
    if not body.any() or not arch.any():
        raise PlanningError(f"no {side} pedicle: the bone shows no body or arch on this side")
    start = np.unravel_index(np.argmax(np.where(body, depth, -1.0)), shape)
    mcp = MCP_Geometric(np.where(inside, 1.0 / np.maximum(depth, 0.25) ** 2, 1e6))
    # Dijkstra stopped at the first arch voxel it settles: the cheapest (its cost and its path
    # are final when it is settled), without settling the rest of the box (the bone's far
    # parts and every voxel outside it, at 1e6 a step): a quarter of the time.
    cumulative, _ = mcp.find_costs([start], ends=np.argwhere(arch), find_all_ends=False)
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


def reach_along(sdf: SdfGrid, p: np.ndarray, direction: np.ndarray) -> float:
    """Distance from an inside point to the surface along a direction (mm)."""
    t = np.arange(0.0, 40.0, 0.1)
    out = np.flatnonzero(sdf(p + t[:, None] * direction) >= 0.0)
    return float(t[out[0]]) if out.size else 40.0


def centre_isthmus(
    sdf: SdfGrid, centre: np.ndarray, axis: np.ndarray
) -> tuple[np.ndarray, float, float]:
    """Centre the isthmus point in its section (across and up-down); width and height."""
    u, v = axial_basis(axis)
    start = centre
    for _ in range(2):
        reach = [reach_along(sdf, centre, w) for w in (u, -u, v, -v)]
        centre = centre + 0.5 * (reach[0] - reach[1]) * u + 0.5 * (reach[2] - reach[3]) * v
        # The path already runs through the middle of the bone: a long reach one way is not
        # the pedicle's wall but bone beyond it (a transverse process at L5, a rib head), so
        # the centre moves at most ISTHMUS_SHIFT_MM from the path across and up-down.
        offset = centre - start
        centre = (
            start
            + np.clip(offset @ u, -ISTHMUS_SHIFT_MM, ISTHMUS_SHIFT_MM) * u
            + np.clip(offset @ v, -ISTHMUS_SHIFT_MM, ISTHMUS_SHIFT_MM) * v
        )
    return centre, reach[0] + reach[1], reach[2] + reach[3]


CORRIDOR_BAND_MM = 0.5  # lines within this of the best score share in the choice
SAGITTAL_COST_MM = 0.6  # a line's score loses this much room at 10 deg from the endplate


@dataclass(frozen=True)
class Corridor:
    """The chosen line through a pedicle (vertebra frame) and the best line of the fan.

    ``pivot`` (3,), mm; ``medial`` and ``sagittal`` angles, rad; ``best`` is the fan's single
    best-scoring line and ``widest`` its line with the most room, as ``(pivot, medial,
    sagittal)``: the fall-backs, in this order, when the centre cannot take a screw.
    """

    pivot: np.ndarray
    medial: float
    sagittal: float
    best: tuple[np.ndarray, float, float]
    widest: tuple[np.ndarray, float, float]

    def as_line(self) -> tuple[np.ndarray, float, float]:
        return self.pivot, self.medial, self.sagittal


def choose_corridor(
    room: np.ndarray, pivots: np.ndarray, medial: np.ndarray, sagittal: np.ndarray
) -> Corridor | None:
    """The centre of the pedicle's best corridor, a continuous function of the bone.

    ``room`` (P, M, S) is each fan line's room: the largest screw radius that touches no
    wall past the full-entry station (-inf: unusable), for pivots ``pivots`` (P, 3), medial
    angles ``medial`` (M,) and sagittal angles ``sagittal`` (S,) (rad). A line's score is
    its room less a cost growing with the square of its sagittal angle (the screw follows the
    superior endplate as far as the corridor allows). Every line within
    ``CORRIDOR_BAND_MM`` of the best score weighs in, linearly, in the connected set of
    angles holding the best line; the choice is the weighted mean pivot and angles. Chosen
    this way, not as the best line or a thresholded run, the corridor does not jump when a
    moved copy of the bone shifts a score by a hair, and it does not depend on the screw
    diameter (the screw is sized on it afterwards). None when no line is usable.
    """
    cost = SAGITTAL_COST_MM * (np.degrees(sagittal) / 10.0) ** 2
    score = room - cost[None, None, :]
    top = float(score.max())
    if not np.isfinite(top):
        return None
    q, i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    w = np.clip((score - (top - CORRIDOR_BAND_MM)) / CORRIDOR_BAND_MM, 0.0, 1.0)
    labels, _ = ndimage.label(w.max(axis=0) > 0.0)
    w = w * (labels == labels[i, j])[None]
    total = float(w.sum())
    return Corridor(
        w.sum(axis=(1, 2)) @ pivots / total,
        float(w.sum(axis=(0, 2)) @ medial / total),
        float(w.sum(axis=(0, 1)) @ sagittal / total),
        _line_at((q, i, j), pivots, medial, sagittal),
        _line_at(np.unravel_index(int(np.argmax(room)), room.shape), pivots, medial, sagittal),
    )


def _line_at(index: tuple, pivots: np.ndarray, medial: np.ndarray, sagittal: np.ndarray):
    q, i, j = index
    return pivots[q], float(medial[i]), float(sagittal[j])
