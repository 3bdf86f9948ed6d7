"""A third measurement of the pedicle axis's depth to the anterior cortex (issue 36), from the
mesh's cross-sections and a ray cast, sharing no code with the planner
(:mod:`navigation.planning.pedicle_fan`: a signed-distance grid, a minimum-cost path, ray parity
on the grid) or with the reference (:mod:`benchmarks.reference_search`: the judge's winding
number and distance, the line of most room).

The surgeon's reading of a CT (Zindrick et al., Spine 1987: the pedicle axis through the
isthmus centre, its length from the posterior cortex to the anterior cortex of the body):

1. **Coronal sections** (planes across the vertebra's front-to-back axis, every ``STEP_MM``,
   trimesh's mesh-plane intersection, shapely's polygons): where the section falls apart into a
   left and a right piece the canal separates them, and each piece is that side's pedicle (with
   the root of its arch). The **isthmus** is the smallest piece; the **pedicle** the run of
   pieces about it no larger than ``PEDICLE_AREA_RATIO`` times the isthmus.
2. The **axis** lies in the plane of the superior endplate through the isthmus (the axial CT
   cut on which Zindrick and Ebraheim measure the pedicle's transverse angle and chord: the
   vertebra frame's sagittal angle 0); its medial angle is that of the straight line fitted
   (least squares) to the pieces' centroids over the run, in that plane; where it diverges
   (lateral toward the front) it is turned to 0 deg medial, as the planner's and the
   reference's convergent axes are. The centroids' rise and fall is not used: the superior
   articular process and the transverse process's root enter the posterior sections and tilt
   it (20-26 deg on the shared human L3 and L4, a line out through the endplate).
3. The **depth** is the chord of that line through the bone, by a ray cast on the raw triangles
   (trimesh's ray-triangle test, every crossing): from the last surface crossing behind the
   isthmus (the posterior cortex, the entry) to the first in front of it (the anterior cortex).
   The depth is also read on the axis turned ``SPREAD_DEG`` each way (medial and sagittal):
   how sharply the number depends on the line.

Only the vertebra frame's axes (``T_vertebra_ct``: which way is front, left and up) are an
input; the canal, the pedicles and the isthmus are found here. Used by
``benchmarks.bench_sizing`` and ``tests/test_plan_judge.py``; never by the planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

STEP_MM = 0.5  # between coronal sections
COARSE_MM = 2.0  # ... first this far apart, to find the pedicle
PEDICLE_AREA_RATIO = 1.6  # the pedicle's run: sections no larger than this times the isthmus
MIN_PIECE_MM2 = 20.0  # smaller pieces of a section (a process's tip) are not a pedicle
SPREAD_DEG = 3.0
FAR_MM = 200.0  # the ray starts this far behind the isthmus


@dataclass(frozen=True)
class SliceAxis:
    """One pedicle's axis by sections (vertebra frame: x left, y posterior, z superior; mm)."""

    isthmus: np.ndarray  # (3,) the centroid of the smallest section
    isthmus_area_mm2: float
    direction: np.ndarray  # (3,) unit, anterior
    medial_deg: float  # toward the midline going forward, after the turn to >= 0
    sagittal_deg: float
    depth_mm: float  # entry (posterior cortex) to the anterior cortex along the axis
    entry: np.ndarray  # (3,)
    spread_mm: tuple[float, float]  # the depth's least and most over the axis turned +/-3 deg


def _pieces(mesh_v: trimesh.Trimesh, y: float, sign: float) -> list[tuple[float, np.ndarray]]:
    """The section at ``y`` where the canal splits it: ``(area, centroid (3,))`` of its pieces
    on ``sign``'s side, or [] where a piece crosses the midline (the body in front, the arch
    behind) or a side has none."""
    section = mesh_v.section(plane_origin=[0.0, y, 0.0], plane_normal=[0.0, 1.0, 0.0])
    if section is None:
        return []
    # The plane's own (x, z): the section in the vertebra frame's coordinates, no re-fitting.
    to_2d = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, y], [0, 0, 0, 1.0]])
    planar, _ = section.to_2D(to_2D=to_2d)
    polys = [p for p in planar.polygons_full if p.area >= MIN_PIECE_MM2]
    if any(p.bounds[0] < 0.0 < p.bounds[2] for p in polys):
        return []
    side = [p for p in polys if p.centroid.x * sign > 0]
    if not side or len(side) == len(polys):
        return []
    return [(p.area, np.array([p.centroid.x, y, p.centroid.y])) for p in side]


def _longest_run(mesh_v: trimesh.Trimesh, ys: np.ndarray, sign: float) -> list:
    """Over the sections at ``ys`` (front to back), the longest run of split ones: per section
    the side's largest piece (the pedicle, not a process's tip), ``(area, centroid)``."""
    best: list = []
    run: list = []
    for y in ys:
        pieces = _pieces(mesh_v, float(y), sign)
        if pieces:
            run.append(max(pieces, key=lambda p: p[0]))
            continue
        best, run = (run if len(run) > len(best) else best), []
    return run if len(run) > len(best) else best


def _pedicle_run(mesh_v: trimesh.Trimesh, sign: float) -> list[tuple[float, np.ndarray]]:
    """The pedicle's sections every ``STEP_MM``: the split run found on sections
    ``COARSE_MM`` apart, then read again finely from a coarse step before it to one after."""
    lo, hi = mesh_v.bounds[:, 1]
    coarse = _longest_run(mesh_v, np.arange(lo + STEP_MM, hi, COARSE_MM), sign)
    if not coarse:
        return []
    y0, y1 = coarse[0][1][1] - COARSE_MM, coarse[-1][1][1] + COARSE_MM
    return _longest_run(mesh_v, np.arange(y0, y1 + 1e-9, STEP_MM), sign)


def _chord(mesh_v: trimesh.Trimesh, through: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    """Every crossing of the line through ``through`` along ``d`` with the surface: the
    distances (mm, from ``through``) of the last behind it and the first ahead of it."""
    hits, _, _ = mesh_v.ray.intersects_location(
        (through - FAR_MM * d)[None], d[None], multiple_hits=True
    )
    s = (hits - through) @ d
    behind, ahead = s[s < 0.0], s[s > 0.0]
    if not behind.size or not ahead.size:
        return np.nan, np.nan
    return float(behind.max()), float(ahead.min())


def _direction(sign: float, medial: float, sagittal: float) -> np.ndarray:
    # x left, y posterior, z superior; anterior is -y; medial is toward -sign * x.
    return np.array(
        [
            -sign * np.sin(medial) * np.cos(sagittal),
            -np.cos(medial) * np.cos(sagittal),
            np.sin(sagittal),
        ]
    )


def slice_axis(mesh_ct: trimesh.Trimesh, T_vertebra_ct: np.ndarray, side: str) -> SliceAxis:
    """The pedicle axis of ``side`` ("left"/"right") by sections, and its depth (mm); raises
    ValueError where the sections show no pedicle on that side."""
    sign = 1.0 if side == "left" else -1.0
    mesh_v = mesh_ct.copy()
    mesh_v.apply_transform(T_vertebra_ct)
    rows = _pedicle_run(mesh_v, sign)
    if len(rows) < 3:
        raise ValueError(f"no {side} pedicle in the sections")
    areas = np.array([a for a, _ in rows])
    k = int(np.argmin(areas))
    run = areas <= PEDICLE_AREA_RATIO * areas[k]
    # The contiguous run about the isthmus only.
    lo_k = k
    while lo_k > 0 and run[lo_k - 1]:
        lo_k -= 1
    hi_k = k
    while hi_k + 1 < len(rows) and run[hi_k + 1]:
        hi_k += 1
    pts = np.array([c for _, c in rows[lo_k : hi_k + 1]])
    isthmus = rows[k][1]
    # The least-squares line: x and z as functions of y (the sections are planes of y).
    ys = pts[:, 1]
    slope_x = np.polyfit(ys, pts[:, 0], 1)[0] if len(ys) >= 2 else 0.0
    # Going anterior (y decreasing) x changes by -slope_x per mm; medial is toward -sign * x.
    medial = max(float(np.arctan(sign * slope_x)), 0.0)
    sagittal = 0.0
    d = _direction(sign, medial, sagittal)
    back, front = _chord(mesh_v, isthmus, d)
    spread = []
    a = np.deg2rad(SPREAD_DEG)
    for dm, ds in ((a, 0.0), (-a, 0.0), (0.0, a), (0.0, -a)):
        b, f = _chord(mesh_v, isthmus, _direction(sign, max(medial + dm, 0.0), sagittal + ds))
        spread.append(f - b)
    return SliceAxis(
        isthmus,
        float(areas[k]),
        d,
        float(np.degrees(medial)),
        float(np.degrees(sagittal)),
        front - back,
        isthmus + back * d,
        (float(np.nanmin(spread)), float(np.nanmax(spread))),
    )
