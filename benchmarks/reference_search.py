"""A brute-force reference for the planner's screw, graded by the independent judge (issue 36).

Slow on purpose, and sharing no code with the planner's search or its safety check: every
screw it accepts is graded by :class:`benchmarks.judge.Judge` (winding number and closest-point
distance on the raw mesh, sampled every 0.25 mm), never by :mod:`navigation.margins`. What it
takes from the plan: the vertebra's frame (to say which way is medial and posterior) and the
shortest acceptable length the plan's rule gives (``sizing.length_min_mm``: the rule under
test is the planner's choice within it, not the rule's own bound). Its own surgeon's rules, stated
here: medial 0-50 deg (convergent), sagittal -20 to 20 deg from the superior endplate, the
entry through the posterior elements (behind the canal's posterior wall), the whole
circumference in bone within 10 mm of the entry, grade A and the margin by the judge, and no
screw longer than 80 % of its own line's path to the anterior cortex unless it is the shortest
acceptable stopping 3 mm short.

1. **Entries over the whole posterior surface** of the side: the mesh's surface sampled every
   ``ENTRY_MM`` behind the canal's posterior wall on this side of the midline, times every
   direction at ``ANGLE_DEG``: some 10^5 to 10^6 lines, searched for **every length** from the
   shortest acceptable up, not only the one the planner chose.
2. **Screen** on a 0.5 mm grid of the judge's signed depth: a cylinder of radius r keeps a margin
   m wherever its axis is r + m deep (triangle inequality), so the axis depth bounds the screw a
   line takes; per line and length the largest catalogue radius that passes, within the grid's
   slack.
3. **Judge**: from the largest diameter and the longest length down, the screened lines (best
   first, spread) are graded by the judge; the first that passes is the reference. Then one size
   up is tried on the best lines and on a pattern search about them (entry 0.5 -> 0.25 mm,
   angles 1 -> 0.5 deg), maximising the judge's margin.

Minutes per pedicle; used by ``bench_sizing``, never by the planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from benchmarks.judge import Judge

GRID_MM = 0.5
STEP_MM = 0.5
ENTRY_MM = 2.5
ANGLE_DEG = 3.0
MEDIAL_DEG = (0.0, 50.0)
SAGITTAL_DEG = (-20.0, 20.0)
ENTRY_ZONE_MM = 10.0
FRACTION = 0.8
TIP_CLEARANCE_MM = 3.0
SLACK_MM = 0.35  # a fitting line's depth on the grid may read this much under the true one
JUDGED_LINES = 24  # screened lines graded per size and length
REFINED_LINES = 3


@dataclass(frozen=True)
class ReferenceScrew:
    """The reference's screw for one pedicle (vertebra frame, mm); 0 mm: none fits."""

    diameter_mm: float
    length_mm: float
    entry: np.ndarray
    direction: np.ndarray
    margin_mm: float  # the judge's
    lines: int  # lines screened


def _direction(sign: float, medial: np.ndarray, sagittal: np.ndarray) -> np.ndarray:
    # Vertebra frame: x left, y posterior, z superior; medial positive toward the midline.
    return np.stack(
        [
            -sign * np.sin(medial) * np.cos(sagittal),
            -np.cos(medial) * np.cos(sagittal),
            np.sin(sagittal),
        ],
        axis=-1,
    )


class _Field:
    """The judge's signed depth (positive inside, mm) on a 0.5 mm grid, trilinear."""

    def __init__(self, judge: Judge, lo: np.ndarray, hi: np.ndarray):
        self.lo = lo
        shape = tuple(int(n) for n in np.ceil((hi - lo) / GRID_MM) + 1)
        axes = [lo[i] + GRID_MM * np.arange(shape[i]) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        self.values = judge.depth(grid).reshape(shape).astype(np.float32)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        idx = ((points.reshape(-1, 3) - self.lo) / GRID_MM).T
        out = ndimage.map_coordinates(self.values, idx, order=1, mode="constant", cval=-9.0)
        return out.reshape(points.shape[:-1])


def _screen(
    field: _Field,
    entries: np.ndarray,
    dirs: np.ndarray,
    lengths: tuple[float, ...],
    radii: np.ndarray,
    margin: float,
    minimum: float,
) -> np.ndarray:
    """Per line (E * D) and length, the largest radius index that passes the screen (-1)."""
    along = np.arange(0.0, max(lengths) / FRACTION + 8.0, STEP_MM)
    idx = np.arange(len(along))[None, :]
    settle = round(2.0 / STEP_MM)
    n_arr = np.array(lengths)
    best = np.full((len(entries) * len(dirs), len(lengths)), -1, np.int8)
    for k, e in enumerate(entries):
        f = field(e[None, None, :] + along[None, :, None] * dirs[:, None, :])  # (D, S)
        inside = f > 0.0
        exit_ = (np.cumsum(inside, axis=1) > 0) & ~inside
        path = np.where(exit_.any(axis=1), along[np.argmax(exit_, axis=1)], along[-1])
        length_ok = (n_arr[None] <= FRACTION * path[:, None] + 1e-9) | (
            (n_arr[None] <= minimum + 1e-9) & (n_arr[None] <= path[:, None] - TIP_CLEARANCE_MM)
        )
        rows = slice(k * len(dirs), (k + 1) * len(dirs))
        for i, r in enumerate(radii):
            deep = f >= r - SLACK_MM
            first = np.argmax(deep, axis=1)[:, None]
            ok_entry = deep.any(axis=1) & (along[first[:, 0]] <= ENTRY_ZONE_MM)
            # The first station past the full entry out of the bone, and the first past the
            # settle short of the margin: a length passes if it ends before both.
            gap = ~deep & (idx >= first)
            thin = (f < r + margin - SLACK_MM) & (idx >= first + settle)
            t_gap = np.where(gap.any(axis=1), along[np.argmax(gap, axis=1)], np.inf)
            t_thin = np.where(thin.any(axis=1), along[np.argmax(thin, axis=1)], np.inf)
            ok = ok_entry[:, None] & (np.minimum(t_gap, t_thin)[:, None] > n_arr[None] + 1e-9)
            ok &= length_ok
            if not ok.any():
                break
            best[rows] = np.where(ok, i, best[rows])
    return best


def _posterior_entries(mesh_v: trimesh.Trimesh, sign: float, arch_y: float) -> np.ndarray:
    """Surface points every ``ENTRY_MM`` behind the canal's posterior wall on one side."""
    pts, _ = trimesh.sample.sample_surface(mesh_v, 60000, seed=0)
    pts = pts[(pts[:, 1] >= arch_y) & (sign * pts[:, 0] > 1.0)]
    key = np.floor(pts / ENTRY_MM).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return pts[np.sort(first)]


def reference_screw(
    mesh_ct: trimesh.Trimesh,
    T_vertebra_ct: np.ndarray,
    arch_front_y_mm: float,
    side: str,
    length_min_mm: float,
    catalogue: tuple[tuple[float, ...], tuple[float, ...]],
    margin_mm: float,
) -> ReferenceScrew:
    """The widest, then longest, catalogue screw on ``side`` the judge passes, searched from
    entries over the whole posterior surface and over every acceptable length.

    ``catalogue`` is ``(diameters, lengths)`` ascending; ``arch_front_y_mm`` the canal's
    posterior wall along the vertebra's posterior axis.
    """
    sign = 1.0 if side == "left" else -1.0
    mesh_v = mesh_ct.copy()
    mesh_v.apply_transform(T_vertebra_ct)
    judge = Judge(mesh_v)
    front = (np.array([0.0, arch_front_y_mm, 0.0]), np.array([0.0, 1.0, 0.0]))
    diameters, all_lengths = catalogue
    lengths = tuple(n for n in all_lengths if n >= length_min_mm - 1e-9)
    lo, hi = np.asarray(mesh_v.bounds[0]) - 1.0, np.asarray(mesh_v.bounds[1]) + 1.0
    lo[0], hi[0] = (-2.0, hi[0]) if sign > 0 else (lo[0], 2.0)
    field = _Field(judge, lo, hi)
    entries = _posterior_entries(mesh_v, sign, arch_front_y_mm)
    medial = np.deg2rad(np.arange(MEDIAL_DEG[0], MEDIAL_DEG[1] + 1e-9, ANGLE_DEG))
    sagittal = np.deg2rad(np.arange(SAGITTAL_DEG[0], SAGITTAL_DEG[1] + 1e-9, ANGLE_DEG))
    M, G = (x.ravel() for x in np.meshgrid(medial, sagittal, indexing="ij"))
    dirs = _direction(sign, M, G)
    radii = np.array(diameters) / 2.0
    best = _screen(field, entries, dirs, lengths, radii, margin_mm, lengths[0] if lengths else 0)
    lines = best.shape[0]
    none = ReferenceScrew(0.0, 0.0, np.full(3, np.nan), np.full(3, np.nan), 0.0, lines)
    if not lengths or best.max() < 0:
        return none

    def line(flat: int) -> tuple[np.ndarray, float, float]:
        e, k = divmod(int(flat), len(dirs))
        return entries[e], float(M[k]), float(G[k])

    def passes(cands: list[tuple[np.ndarray, float, float]], n: float, d: float) -> list:
        screws = [(e, _direction(sign, np.array(m), np.array(g)), n, d) for e, m, g in cands]
        verdicts = judge.screws(screws, front)
        return [
            (v.margin_mm, c)
            for v, c in zip(verdicts, cands, strict=True)
            if v.grade == "A"
            and v.margin_mm >= margin_mm - 1e-6
            and v.full_entry_mm <= ENTRY_ZONE_MM
        ]

    found = None
    for i in range(int(best.max()), -1, -1):
        for j in range(len(lengths) - 1, -1, -1):
            picked = _spread(np.flatnonzero(best[:, j] >= i), len(dirs))
            ok = passes([line(f) for f in picked], lengths[j], diameters[i]) if picked.size else []
            if ok:
                found = (i, j, max(ok, key=lambda x: x[0]))
                break
        if found:
            break
    # One size up: the best lines of the screen for it, then a pattern search about them.
    i0 = found[0] if found else -1
    for i in [i0 + 1] if i0 + 1 < len(diameters) else []:
        for j in range(len(lengths) - 1, -1, -1):
            picked = _spread(np.flatnonzero(best[:, j] >= i - 1), len(dirs))[:REFINED_LINES]
            up = _refine(
                judge, front, sign, [line(f) for f in picked], lengths[j], diameters[i], margin_mm
            )
            if up is not None:
                found = (i, j, up)
                break
    if found is None:
        return none
    i, j, (margin, (e, m, g)) = found
    d = _direction(sign, np.array(m), np.array(g))
    return ReferenceScrew(diameters[i], lengths[j], e, d, margin, lines)


def _spread(flat: np.ndarray, per_entry: int) -> np.ndarray:
    """Up to ``JUDGED_LINES`` of the lines, at most two per entry, spread over the entries."""
    if flat.size == 0:
        return flat
    entry = flat // per_entry
    keep, seen = [], {}
    for k, e in zip(flat, entry, strict=True):
        if seen.get(int(e), 0) < 2:
            seen[int(e)] = seen.get(int(e), 0) + 1
            keep.append(k)
    keep = np.array(keep)
    step = max(len(keep) // JUDGED_LINES, 1)
    return keep[::step][:JUDGED_LINES]


def _refine(
    judge: Judge,
    front: tuple[np.ndarray, np.ndarray],
    sign: float,
    starts: list[tuple[np.ndarray, float, float]],
    length: float,
    diameter: float,
    margin_mm: float,
) -> tuple[float, tuple[np.ndarray, float, float]] | None:
    """A pattern search about each start that maximises the judge's margin for this screw;
    the first line that keeps ``margin_mm`` (with its margin), or None."""

    for start in starts:
        current, value = start, None
        for entry_mm, angle_deg in ((0.5, 1.0), (0.25, 0.5)):
            moved = True
            while moved:
                e, m, g = current
                d = _direction(sign, np.array(m), np.array(g))
                u = np.cross(d, [0.0, 0.0, 1.0])
                u /= np.linalg.norm(u)
                w = np.cross(d, u)
                a = np.deg2rad(angle_deg)
                cands = [current] + [
                    (e + entry_mm * s * x, m, g) for x in (u, w) for s in (1.0, -1.0)
                ]
                cands += [(e, m + a * s, g) for s in (1.0, -1.0) if np.degrees(m + a * s) >= 0.0]
                cands += [(e, m, g + a * s) for s in (1.0, -1.0)]
                verdicts = judge.screws(
                    front=front,
                    screws=[
                        (c[0], _direction(sign, np.array(c[1]), np.array(c[2])), length, diameter)
                        for c in cands
                    ],
                )
                scores = [
                    v.margin_mm
                    if v.grade == "A" and v.full_entry_mm <= ENTRY_ZONE_MM
                    else -v.breach_mm - 1.0
                    for v in verdicts
                ]
                k = int(np.argmax(scores))
                moved = k != 0 and scores[k] > scores[0] + 0.01
                current, value = cands[k], scores[k]
                if value >= margin_mm - 1e-6:
                    return value, current
    return None
