"""Automatic pedicle-screw planning from a vertebra mesh alone.

The mesh is in patient coordinates (LPS, as a CT is: +x left, +y posterior, +z cranial); the
vertebra may be tilted by a few degrees. Steps:

1. Occupancy of the mesh on a 1 mm grid (open3d RaycastingScene).
2. The spinal canal: in axial slices, the largest enclosed hole near the midline
   (scipy.ndimage labelling of the background); its centre and extent.
3. For each side, the bone lateral to the canal between the body and the lamina; the isthmus
   is the coronal slice of smallest bone area there (the narrowest cross-section between the
   posterior elements and the body), its centroid the first centre estimate, and the line
   through the centroids of the neighbouring slices the first axis estimate.
4. Refinement: the line (centre in the isthmus plane and direction, 4 parameters) that keeps
   the largest clearance to the cortex over the pedicle (Nelder-Mead on the open3d signed
   distance): the pedicle's axis.
5. Entry where the axis leaves the posterior cortex, the anterior cortex ahead; the screw:
   the largest catalogue diameter within 80 % of the isthmus width, the longest catalogue
   length that stops 3 mm short of the anterior cortex.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage
from scipy.optimize import minimize

from navigation.margins import screw_margins
from navigation.mesh_io import raycasting_scene, signed_distance
from navigation.screws import (
    DIAMETERS_MM,
    LENGTHS_MM,
    Screw,
    Trajectory,
    largest_diameter,
    longest_length,
)
from robot.errors import SpineNavError

GRID_MM = 1.0
DIAMETER_FRACTION = 0.8
ANTERIOR_SAFETY_MM = 3.0
PEDICLE_HALF_SPAN_MM = 4.0


class PlanningError(SpineNavError):
    """The mesh does not show what planning needs (a canal, a pedicle)."""


@dataclass(frozen=True)
class Canal:
    """The spinal canal in an axial slice: centre (x, y, z) and half extents (mm)."""

    center: np.ndarray
    half_width: float
    half_depth: float


@dataclass(frozen=True)
class PedicleEstimate:
    """A pedicle found on the mesh (ct, mm)."""

    side: str
    isthmus_center: np.ndarray
    axis: np.ndarray
    width_mm: float
    height_mm: float
    entry: np.ndarray
    anterior: np.ndarray
    min_clearance_mm: float


def _occupancy(
    scene: o3d.t.geometry.RaycastingScene, lo: np.ndarray, shape: tuple, step: float
) -> np.ndarray:
    """Inside/outside of the mesh on a grid from ``lo`` with spacing ``step`` (mm)."""
    axes = [lo[i] + step * np.arange(shape[i]) for i in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]).astype(np.float32)
    occ = scene.compute_occupancy(o3d.core.Tensor(pts)).numpy()
    return occ.reshape(shape).astype(bool)


def _enclosed_hole(mask_2d: np.ndarray, x_mid: int) -> np.ndarray | None:
    """Indices of the largest background region not touching the border and near the midline."""
    labels, n = ndimage.label(~mask_2d)
    if n < 2:
        return None
    border = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])))
    best = None
    for lab in range(1, n + 1):
        if lab in border:
            continue
        ij = np.argwhere(labels == lab)
        if abs(ij[:, 0].mean() - x_mid) > 0.25 * mask_2d.shape[0]:
            continue
        if best is None or len(ij) > len(best):
            best = ij
    return best


def find_canal(occ: np.ndarray, lo: np.ndarray) -> Canal:
    """The spinal canal: enclosed by the arch over a run of axial slices; measured in the
    middle slice of the longest such run (the canal is open above and below the arch)."""
    x_mid = occ.shape[0] // 2
    holes = [_enclosed_hole(occ[:, :, k], x_mid) for k in range(occ.shape[2])]
    present = np.array([h is not None and len(h) >= 20 for h in holes])
    if not present.any():
        raise PlanningError("no spinal canal found: the mesh shows no enclosed canal")
    runs, start = [], None
    for k, flag in enumerate([*present, False]):
        if flag and start is None:
            start = k
        elif not flag and start is not None:
            runs.append((k - start, start, k - 1))
            start = None
    _, first, last = max(runs)
    k = (first + last) // 2
    ij = holes[k]
    xy = lo[:2] + GRID_MM * ij
    center = np.array([*xy.mean(axis=0), lo[2] + GRID_MM * k])
    half = 0.5 * (np.ptp(xy, axis=0) + GRID_MM)
    return Canal(center, float(half[0]), float(half[1]))


FINE_MM = 0.25


def _pedicle_centerline(
    scene, canal: Canal, sign: float, side: str
) -> tuple[np.ndarray, np.ndarray]:
    """Isthmus centre and axis from coronal slices of the bone lateral to the canal.

    The bone region that continues slice to slice from the isthmus is followed (connected
    components in each slice), so a transverse or articular process beside it does not count.
    """
    x_lo = canal.center[0] + sign * (canal.half_width - 2.0)
    x_hi = canal.center[0] + sign * (canal.half_width + 12.0)
    lo = np.array(
        [min(x_lo, x_hi), canal.center[1] - canal.half_depth - 2.0, canal.center[2] - 10.0]
    )
    hi = np.array(
        [max(x_lo, x_hi), canal.center[1] + canal.half_depth + 2.0, canal.center[2] + 10.0]
    )
    shape = tuple(int(n) for n in np.ceil((hi - lo) / FINE_MM) + 1)
    occ = _occupancy(scene, lo, shape, FINE_MM)
    ys = lo[1] + FINE_MM * np.arange(shape[1])
    inner = np.flatnonzero(
        (ys > canal.center[1] - canal.half_depth + 1.0)
        & (ys < canal.center[1] + canal.half_depth - 1.0)
    )
    if inner.size == 0:
        raise PlanningError(f"no {side} pedicle: the canal is too shallow to bound it")
    areas = occ[:, inner, :].sum(axis=(0, 2))
    if not np.any(areas > 0):
        raise PlanningError(f"no {side} pedicle: no bone lateral to the canal")
    k0 = int(inner[np.argmin(np.where(areas > 0, areas, np.iinfo(int).max))])
    # Follow the connected bone region from the isthmus slice both ways.
    labels, _ = ndimage.label(occ[:, k0, :])
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    current = labels == int(np.argmax(counts))
    comp = {k0: current}
    for step in (1, -1):
        prev = current
        k = k0 + step
        span = round(3.0 / FINE_MM)
        while 0 <= k < shape[1] and abs(k - k0) <= span:
            labels, _ = ndimage.label(occ[:, k, :])
            overlap = np.bincount(labels[prev].ravel(), minlength=labels.max() + 1)
            overlap[0] = 0
            if overlap.max() == 0:
                break
            prev = labels == int(np.argmax(overlap))
            comp[k] = prev
            k += step
    # Only the tubular part: slices no more than 25 % larger than the isthmus (where the
    # pedicle flares into the body or the lamina its centroid leaves the axis).
    smallest = comp[k0].sum()
    cents = []
    for k, mask in sorted(comp.items()):
        if mask.sum() > 1.25 * smallest:
            continue
        ij = np.argwhere(mask)
        cents.append([lo[0] + FINE_MM * ij[:, 0].mean(), ys[k], lo[2] + FINE_MM * ij[:, 1].mean()])
        if k == k0:
            center = np.array(cents[-1])
    cents = np.array(cents)
    if len(cents) < 4:
        raise PlanningError(f"no {side} pedicle: no tubular bone segment lateral to the canal")
    _, _, Vt = np.linalg.svd(cents - cents.mean(axis=0))
    axis = Vt[0] if Vt[0][1] < 0 else -Vt[0]  # into the body: anterior
    return center, axis


def _crossing(
    scene, origin: np.ndarray, direction: np.ndarray, reach: float = 60.0, step: float = 0.05
) -> float:
    """Distance along ``direction`` from an inside point to the surface (linear interpolation)."""
    t = np.arange(0.0, reach, step)
    sd = signed_distance(scene, origin + t[:, None] * direction)
    out = np.flatnonzero(sd > 0.0)
    if out.size == 0:
        return float(reach)
    k = out[0]
    if k == 0:
        return 0.0
    return float(t[k - 1] + step * (-sd[k - 1]) / (sd[k] - sd[k - 1]))


def _perpendicular(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mediolateral-ish and craniocaudal-ish unit vectors perpendicular to d."""
    m = np.cross([0.0, 0.0, 1.0], d)
    m /= np.linalg.norm(m)
    return m, np.cross(d, m)


def _refine_line(
    scene, center: np.ndarray, axis: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Line of largest clearance over the pedicle, from a first estimate."""
    u, v = _perpendicular(axis)
    t = np.linspace(-PEDICLE_HALF_SPAN_MM, PEDICLE_HALF_SPAN_MM, 17)

    def line(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = center + x[0] * u + x[1] * v
        d = axis + x[2] * u + x[3] * v
        return c, d / np.linalg.norm(d)

    def cost(x: np.ndarray) -> float:
        c, d = line(x)
        return float(np.max(signed_distance(scene, c + t[:, None] * d)))

    res = minimize(
        cost,
        np.zeros(4),
        method="Nelder-Mead",
        options={
            "xatol": 1e-3,
            "fatol": 1e-4,
            "initial_simplex": np.vstack([np.zeros(4), np.diag([1.0, 1.0, 0.1, 0.1])]),
            "maxiter": 400,
        },
    )
    c, d = line(res.x)
    return c, d, -float(res.fun)


def find_pedicles(
    mesh: trimesh.Trimesh, scene: o3d.t.geometry.RaycastingScene | None = None
) -> list[PedicleEstimate]:
    """Both pedicles of a vertebra mesh (see the module docstring).

    Raises
    ------
    PlanningError
        No canal, or no bone where a pedicle should be.
    """
    scene = scene or raycasting_scene(mesh)
    lo = mesh.bounds[0] - 2.0
    shape = tuple(int(n) for n in np.ceil((mesh.bounds[1] + 2.0 - lo) / GRID_MM) + 1)
    canal = find_canal(_occupancy(scene, lo, shape, GRID_MM), lo)
    out = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        center0, axis0 = _pedicle_centerline(scene, canal, sign, side)
        center, axis, clearance = _refine_line(scene, center0, axis0)
        back = _crossing(scene, center, -axis)
        ahead = _crossing(scene, center, axis)
        m, h = _perpendicular(axis)
        width = _crossing(scene, center, m) + _crossing(scene, center, -m)
        height = _crossing(scene, center, h) + _crossing(scene, center, -h)
        out.append(
            PedicleEstimate(
                side,
                center,
                axis,
                width,
                height,
                center - back * axis,
                center + ahead * axis,
                clearance,
            )
        )
    return out


def size_screw(scene, ped: PedicleEstimate, inner_scene=None) -> tuple[Screw, object] | None:
    """The screw for a pedicle: the largest catalogue diameter within 80 % of the isthmus
    width and the longest catalogue length short of the anterior cortex, both stepped down
    until the whole screw surface stays in bone (the anterior wall is oblique, so the tip's
    rim can reach it before the axis does)."""
    diameter = largest_diameter(DIAMETER_FRACTION * ped.width_mm)
    available = float(np.linalg.norm(ped.anterior - ped.entry)) - ANTERIOR_SAFETY_MM
    length = longest_length(available)
    if diameter is None or length is None:
        return None
    best = None
    for d in [x for x in DIAMETERS_MM if x <= diameter][::-1]:
        for n in [x for x in LENGTHS_MM if x <= length][::-1]:
            m = screw_margins(scene, ped.entry, ped.axis, n, d, inner_scene)
            if best is None:
                best = (Screw(d, n), m)
            if m.grade == "A":
                return Screw(d, n), m
    return best


def plan_vertebra(
    mesh: trimesh.Trimesh, name: str, inner: trimesh.Trimesh | None = None
) -> list[Trajectory]:
    """Propose one trajectory per pedicle, sized, with margins and grade in ``info``.

    Raises
    ------
    PlanningError
        No canal or pedicle found on the mesh.
    """
    scene = raycasting_scene(mesh)
    inner_scene = raycasting_scene(inner) if inner is not None else None
    out = []
    for ped in find_pedicles(mesh, scene):
        sized = size_screw(scene, ped, inner_scene)
        path = float(np.linalg.norm(ped.anterior - ped.entry))
        if sized is None:
            raise PlanningError(
                f"{name} {ped.side}: pedicle too small for the catalogue "
                f"(width {ped.width_mm:.1f} mm, path {path:.1f} mm)"
            )
        screw, margins = sized
        warnings = []
        if margins.grade != "A":
            warnings.append(
                f"the screw path leaves the bone: breach {margins.breach_mm:.2f} mm "
                f"(grade {margins.grade}) even with the smallest screw"
            )
        info = {
            "planned_by": "auto",
            "side": ped.side,
            "isthmus_center_mm": ped.isthmus_center.tolist(),
            "isthmus_width_mm": ped.width_mm,
            "isthmus_height_mm": ped.height_mm,
            "path_to_anterior_cortex_mm": path,
            "margins": margins.to_dict(),
            "warnings": warnings,
        }
        target = ped.entry + screw.length_mm * ped.axis
        out.append(Trajectory(f"{name} {ped.side}", ped.entry, target, screw, info))
    return out


def evaluate_trajectory(
    mesh: trimesh.Trimesh, trajectory: Trajectory, inner: trimesh.Trimesh | None = None
) -> dict:
    """Margins and grade of a given trajectory (user-entered), as ``info`` entries."""
    scene = raycasting_scene(mesh)
    inner_scene = raycasting_scene(inner) if inner is not None else None
    m = screw_margins(
        scene,
        trajectory.entry_ct,
        trajectory.direction,
        trajectory.screw.length_mm,
        trajectory.screw.diameter_mm,
        inner_scene,
    )
    warnings = []
    if m.grade != "A":
        warnings.append(
            f"the screw path leaves the bone: breach {m.breach_mm:.2f} mm (grade {m.grade})"
        )
    return {"planned_by": "user", "margins": m.to_dict(), "warnings": warnings}
