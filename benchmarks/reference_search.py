"""A brute-force reference for the planner's screw, graded by the independent judge (issue 36).

Slow on purpose, and sharing no code with the planner's search, its length rule or its safety
check (:mod:`navigation.planning.sizing`, :mod:`navigation.planning.corridor`,
:mod:`navigation.planning.margins`): every
screw it accepts is graded by :class:`benchmarks.judge.Judge` (winding number and closest-point
distance on the raw mesh, sampled every 0.25 mm), every line's entry and path to the anterior
cortex are found on the judge's inside test, and the pedicle axis that bounds the length is
its own (below).

**What it shares with the plan, and why that cannot bias the grade.** Two inputs:

- the vertebra's frame (``T_vertebra_ct``) and the plane of the canal's posterior wall
  (``arch_front_y_mm``): they say which way is medial, posterior and superior, so the
  surgeon's limits below (medial 0-50 deg, sagittal +/-20 deg, the entry behind the canal)
  are read in the same axes the plan was made in. They decide no breach: the judge's breach is
  read on the raw mesh wherever a sample lies, frame or none; the plane only restricts where
  the margin is read (in front of it, the pedicle and the body), and the planner is held to
  the same plane, so a frame turned a few degrees moves the feasible set of both alike and
  the deficit still measures the search. The frame itself is checked against the anatomy
  elsewhere (``tests/test_vertebra_frame.py``: a copy turned 10-30 deg gets the same frame).
- the level's minimum (``level_min_mm``: lumbar 35, thoracic 25, porcine 20 mm): a number from
  the catalogue for the level named, not a measurement.

**Its own rules** (a surgeon's, restated here): medial 0-50 deg (convergent), sagittal -20 to
20 deg from the superior endplate, the entry through the posterior elements (behind the canal's
posterior wall), the whole circumference in bone within 10 mm of the entry, grade A and the
margin by the judge. **Its own length rule**: the depth D is the pedicle axis's, measured by
sections and a ray cast (:mod:`benchmarks.pedicle_slices`: the line through the isthmus in the
superior endplate's plane, turned as the centroids of the pedicle's coronal sections about it,
from the posterior cortex to the anterior cortex; Zindrick et al. 1987), not by the judge's
inside test on the line of most room (that line is not the pedicle's: see
:func:`_pedicle_rule`). The shortest acceptable screw is the
shortest catalogue length that reaches 70 % of D (rounded up), never below the level minimum;
the longest the longest within 80 % of D; every screw also within 80 % of its own line's path;
where the minimum is above 80 % of D, the minimum only, stopping 3 mm short of the cortex
(Krag et al. 1988; the planner's rule, written again).

1. **Entries over the whole posterior surface** of the side: the mesh's surface sampled every
   ``ENTRY_MM`` behind the canal's posterior wall on this side of the midline, times every
   direction at ``ANGLE_DEG`` within the limits; each line's entry is where it first crosses
   into the bone coming from behind (from 15 mm behind the sampled point).
2. **Screen** on a 0.5 mm grid of the judge's signed depth: a cylinder of radius r keeps a
   margin m wherever its axis is r + m deep (triangle inequality), so the axis depth bounds the
   screw a line takes; per line and length the largest catalogue radius that passes, within
   the grid's slack.
3. **Judge**: from the largest diameter and the longest length down, the screened lines (best
   first, spread) are graded by the judge, each line's entry and path measured again on the
   judge's exact inside test; the first that keeps every rule is the reference. Then larger
   sizes are tried by a pattern search about the best lines (entry 0.5 -> 0.25 mm across the
   line, angles 1 -> 0.5 deg), every step snapped back to the surface and held to every rule,
   maximising the judge's margin, while one passes.

Minutes per pedicle; used by ``bench_sizing``, never by the planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from benchmarks.judge import Judge
from benchmarks.pedicle_slices import slice_axis

GRID_MM = 0.5
STEP_MM = 0.5
ENTRY_MM = 2.5
ANGLE_DEG = 3.0
MEDIAL_DEG = (0.0, 50.0)
SAGITTAL_DEG = (-20.0, 20.0)
ENTRY_ZONE_MM = 10.0
SHORTEST_FRACTION = 0.7
LONGEST_FRACTION = 0.8
TIP_CLEARANCE_MM = 3.0
BACK_MM = 15.0  # a line's entry is searched from this far behind its sampled surface point
SETTLE_MM = 2.0  # a screw's margin is screened from this past its full entry
SNAP_STEP_MM = 0.1  # the exact entry and path: the judge's inside test every 0.1 mm
SLACK_MM = 0.35  # a fitting line's depth on the grid may read this much under the true one
JUDGED_LINES = 24  # screened lines graded per size and length
REFINED_LINES = 3


@dataclass(frozen=True)
class LengthRule:
    """The lengths the reference allows (mm), from its own pedicle axis's depth."""

    depth_mm: float
    lengths_mm: tuple[float, ...]  # ascending
    level_min_mm: float
    forced: bool  # the minimum is above 80 % of the depth: it alone, 3 mm short of the cortex

    @property
    def minimum_mm(self) -> float:
        return self.lengths_mm[0]

    def allows(self, length_mm: float, path_mm: float) -> bool:
        """A screw of ``length_mm`` on a line whose own path to the anterior cortex is
        ``path_mm``."""
        if not any(abs(length_mm - n) < 1e-6 for n in self.lengths_mm):
            return False
        if self.forced:
            return length_mm <= path_mm - TIP_CLEARANCE_MM + 1e-9
        return length_mm <= LONGEST_FRACTION * path_mm + 1e-9

    def allows_paths(self, path_mm: np.ndarray) -> np.ndarray:
        """:meth:`allows` for every length (L,) on lines with paths ``path_mm`` (N,): (N, L)."""
        n, p = np.array(self.lengths_mm)[None, :], np.asarray(path_mm, float)[:, None]
        if self.forced:
            return n <= p - TIP_CLEARANCE_MM + 1e-9
        return n <= LONGEST_FRACTION * p + 1e-9


def length_rule(depth_mm: float, lengths: tuple[float, ...], level_min_mm: float):
    """The reference's :class:`LengthRule` for a depth, or None (no length fits)."""
    # The shortest catalogue length at or above 70 % of the depth and the level minimum: a
    # floor, rounded up (the nearest length may lie 2.5 mm under 70 %).
    reaching = [n for n in lengths if n >= max(SHORTEST_FRACTION * depth_mm, level_min_mm) - 1e-9]
    if not reaching:
        return None
    low = min(reaching)
    allowed = tuple(n for n in lengths if low <= n <= LONGEST_FRACTION * depth_mm + 1e-9)
    if allowed:
        return LengthRule(depth_mm, allowed, level_min_mm, False)
    if low <= depth_mm - TIP_CLEARANCE_MM:
        return LengthRule(depth_mm, (low,), level_min_mm, True)
    return None


@dataclass(frozen=True)
class ReferenceScrew:
    """The reference's screw for one pedicle (vertebra frame, mm); 0 mm: none fits."""

    diameter_mm: float
    length_mm: float
    entry: np.ndarray
    direction: np.ndarray
    margin_mm: float  # the judge's
    lines: int  # lines screened
    rule: LengthRule | None  # its length rule (None: no length fits the pedicle axis)


def _direction(sign: float, medial, sagittal) -> np.ndarray:
    # Vertebra frame: x left, y posterior, z superior; medial positive toward the midline.
    medial, sagittal = np.broadcast_arrays(np.asarray(medial, float), np.asarray(sagittal, float))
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


def _entered(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per line (rows of depths along it), the first station inside after one outside (the
    entry from behind) and whether there is one."""
    ins = f >= 0.0
    cross = ins & (np.cumsum(~ins, axis=1) > 0)
    return np.argmax(cross, axis=1), cross.any(axis=1)


def measure_lines(judge: Judge, points: np.ndarray, dirs: np.ndarray, reach_mm: float = 90.0):
    """Exact entries and paths of lines through ``points`` (N, 3) along ``dirs`` (N, 3), on the
    judge's inside test every ``SNAP_STEP_MM``: where each first crosses into the bone from
    ``BACK_MM`` behind the point, and the path from there to where it first leaves. Returns
    ``ok`` (N,), ``entry`` (N, 3), ``path`` (N,), mm."""
    t = np.arange(-BACK_MM, reach_mm, SNAP_STEP_MM)
    pts = points[:, None, :] + t[None, :, None] * dirs[:, None, :]
    f = judge.depth(pts.reshape(-1, 3)).reshape(len(points), len(t))
    k, ok = _entered(f)
    rows = np.arange(len(points))
    prev = np.maximum(k - 1, 0)
    frac = np.clip(-f[rows, prev] / np.maximum(f[rows, k] - f[rows, prev], 1e-9), 0.0, 1.0)
    s_in = t[prev] + SNAP_STEP_MM * frac
    out = (f < 0.0) & (np.arange(len(t))[None, :] > k[:, None])
    s_out = np.where(out.any(axis=1), t[np.argmax(out, axis=1)], t[-1])
    return ok, points + s_in[:, None] * dirs, np.where(ok, s_out - s_in, 0.0)


def _rows(f: np.ndarray, k0: np.ndarray, count: int) -> np.ndarray:
    """Each row of ``f`` from its index ``k0`` on, ``count`` long (-9: beyond the samples)."""
    idx = k0[:, None] + np.arange(count)[None, :]
    vals = np.take_along_axis(f, np.minimum(idx, f.shape[1] - 1), axis=1)
    return np.where(idx < f.shape[1], vals, -9.0)


def _line_depths(field: _Field, e: np.ndarray, dirs: np.ndarray, reach: float, arch_y: float):
    """Along every direction from one surface point: depths from the line's entry (D, S),
    the stations (S,), the path, the entry offset, whether the station is in front of the
    canal's posterior wall (D, S), and whether the line enters at all (D,)."""
    back = np.arange(-BACK_MM, 0.0, STEP_MM)
    ahead = np.arange(0.0, reach, STEP_MM)
    f = field(e[None, None, :] + np.concatenate([back, ahead])[None, :, None] * dirs[:, None, :])
    k0, ok = _entered(f)
    g = _rows(f, k0, len(ahead))
    offset = np.concatenate([back, ahead])[k0]
    out = (g < 0.0) & (np.arange(len(ahead))[None, :] > 0)
    path = np.where(out.any(axis=1), ahead[np.argmax(out, axis=1)], ahead[-1])
    y = e[1] + (offset[:, None] + ahead[None, :]) * dirs[:, 1:2]
    ok &= e[1] + offset * dirs[:, 1] >= arch_y  # the entry behind the canal's posterior wall
    return g, ahead, path, y <= arch_y, ok


def _screen(field, entries, dirs, lengths, radii, margin, arch_y):
    """Per line (E * D): its path, and a function that gives, for a length rule, per line and
    length the largest radius index that passes (-1)."""
    reach = max(lengths) / LONGEST_FRACTION + 8.0
    per_entry = [_line_depths(field, e, dirs, reach, arch_y) for e in entries]
    paths = np.concatenate([x[2] for x in per_entry])

    def fits(rule: LengthRule) -> np.ndarray:
        n_arr = np.array(rule.lengths_mm)
        best = np.full((len(paths), len(n_arr)), -1, np.int8)
        for k, (g, along, path, front, ok) in enumerate(per_entry):
            length_ok = rule.allows_paths(path)
            rows = slice(k * len(dirs), (k + 1) * len(dirs))
            best[rows] = _radius_fits(g, along, front, ok, length_ok, n_arr, radii, margin)
        return best

    return paths, fits


def _radius_fits(g, along, front, ok, length_ok, n_arr, radii, margin) -> np.ndarray:
    """Per line (D) and length, the largest radius index whose screw passes the screen."""
    idx = np.arange(len(along))[None, :]
    settle = round(SETTLE_MM / STEP_MM)
    best = np.full((len(g), len(n_arr)), -1, np.int8)
    for i, r in enumerate(radii):
        deep = g >= r - SLACK_MM
        first = np.argmax(deep, axis=1)[:, None]
        ok_entry = ok & deep.any(axis=1) & (along[first[:, 0]] <= ENTRY_ZONE_MM)
        # The first station past the full entry out of the bone, and the first past the settle
        # in front of the canal's posterior wall short of the margin: a length passes if it
        # ends before both.
        gap = ~deep & (idx >= first)
        thin = (g < r + margin - SLACK_MM) & (idx >= first + settle) & front
        t_gap = np.where(gap.any(axis=1), along[np.argmax(gap, axis=1)], np.inf)
        t_thin = np.where(thin.any(axis=1), along[np.argmax(thin, axis=1)], np.inf)
        passed = ok_entry[:, None] & (np.minimum(t_gap, t_thin)[:, None] > n_arr[None] + 1e-9)
        passed &= length_ok
        if not passed.any():
            break
        best = np.where(passed, i, best)
    return best


def _posterior_entries(mesh_v: trimesh.Trimesh, sign: float, arch_y: float) -> np.ndarray:
    """Surface points every ``ENTRY_MM`` behind the canal's posterior wall on one side."""
    pts, _ = trimesh.sample.sample_surface(mesh_v, 60000, seed=0)
    pts = pts[(pts[:, 1] >= arch_y) & (sign * pts[:, 0] > 1.0)]
    key = np.floor(pts / ENTRY_MM).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return pts[np.sort(first)]


@dataclass(frozen=True)
class _Search:
    """One pedicle's search: the judge, the side, the rules (vertebra frame)."""

    judge: Judge
    sign: float
    arch_y: float
    rule: LengthRule
    margin_mm: float

    @property
    def front(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.0, self.arch_y, 0.0]), np.array([0.0, 1.0, 0.0])

    def scores(self, cands: list, length: float, diameter: float) -> list[tuple[float, tuple]]:
        """Each candidate line ``(point, medial, sagittal)`` snapped to its entry: the judge's
        margin if it keeps every rule, else a negative score; and the snapped line."""
        m = np.clip([c[1] for c in cands], *np.deg2rad(MEDIAL_DEG))
        g = np.clip([c[2] for c in cands], *np.deg2rad(SAGITTAL_DEG))
        dirs = _direction(self.sign, m, g)
        ok, entry, path = measure_lines(self.judge, np.array([c[0] for c in cands]), dirs)
        verdicts = self.judge.screws(
            [(entry[k], dirs[k], length, diameter) for k in range(len(cands))], self.front
        )
        out = []
        for k, v in enumerate(verdicts):
            keeps = (
                ok[k]
                and entry[k][1] >= self.arch_y
                and v.full_entry_mm <= ENTRY_ZONE_MM
                and self.rule.allows(length, float(path[k]))
            )
            score = v.margin_mm if keeps and v.grade == "A" else -v.breach_mm - 1.0 - (not keeps)
            out.append((score, (entry[k], float(m[k]), float(g[k]))))
        return out

    def first_passing(self, cands: list, length: float, diameter: float):
        """The passing candidate with the most margin, or None."""
        ok = [x for x in self.scores(cands, length, diameter) if x[0] >= self.margin_mm - 1e-6]
        return max(ok, key=lambda x: x[0]) if ok else None

    def refine(self, starts: list, length: float, diameter: float):
        """A pattern search about each start that maximises the judge's margin for this
        screw, every step snapped to the surface and held to the rules; the first line that
        keeps ``margin_mm`` (with its margin), or None."""
        for current in starts:
            score = self.scores([current], length, diameter)[0][0]
            for entry_mm, angle_deg in ((0.5, 1.0), (0.25, 0.5)):
                moved = True
                while moved and score < self.margin_mm - 1e-6:
                    cands = self._neighbours(current, entry_mm, np.deg2rad(angle_deg))
                    scored = self.scores(cands, length, diameter)
                    k = int(np.argmax([s for s, _ in scored]))
                    moved = scored[k][0] > score + 0.01
                    if moved:
                        score, current = scored[k]
            if score >= self.margin_mm - 1e-6:
                return score, current
        return None

    def _neighbours(self, line: tuple, entry_mm: float, a: float) -> list:
        e, m, g = line
        d = _direction(self.sign, m, g)
        u = np.cross(d, [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        w = np.cross(d, u)
        out = [(e + entry_mm * s * x, m, g) for x in (u, w) for s in (1.0, -1.0)]
        lo_m, hi_m = np.deg2rad(MEDIAL_DEG)
        lo_g, hi_g = np.deg2rad(SAGITTAL_DEG)
        out += [(e, m + a * s, g) for s in (1.0, -1.0) if lo_m - 1e-9 <= m + a * s <= hi_m + 1e-9]
        out += [(e, m, g + a * s) for s in (1.0, -1.0) if lo_g - 1e-9 <= g + a * s <= hi_g + 1e-9]
        return out


def _pedicle_rule(mesh_ct, T_vertebra_ct, side, lengths, level_min_mm) -> LengthRule | None:
    """The reference's length rule from the pedicle axis by sections
    (:func:`benchmarks.pedicle_slices.slice_axis`); None where the sections show no pedicle.

    Not the line of most room among the screened lines (this module's rule until issue 36's
    last figure): on the shared human L2 the most room (2.2-2.5 mm) is flat within 0.25 mm
    over lines from two entries 10 mm apart, the pedicle's posterior surface (y 35-37 mm) and
    the top of the superior articular process behind it (y 46 mm, the line running 14-20 deg
    caudal), so the median path of that band read 52 mm on the left and 62 mm on the right of
    a mesh symmetric to 0.7 mm: the extra 10 mm were the articular process, not the pedicle.
    The pedicle axis by its sections reads 55.5 and 55.2 mm there."""
    try:
        depth = slice_axis(mesh_ct, T_vertebra_ct, side).depth_mm
    except ValueError:
        return None
    return length_rule(depth, lengths, level_min_mm) if np.isfinite(depth) else None


def reference_screw(
    mesh_ct: trimesh.Trimesh,
    T_vertebra_ct: np.ndarray,
    arch_front_y_mm: float,
    side: str,
    level_min_mm: float,
    catalogue: tuple[tuple[float, ...], tuple[float, ...]],
    margin_mm: float,
) -> ReferenceScrew:
    """The widest, then longest, catalogue screw on ``side`` the judge passes under the
    reference's own rules, searched from entries over the whole posterior surface and over
    every length its rule allows.

    ``catalogue`` is ``(diameters, lengths)`` ascending; ``arch_front_y_mm`` the canal's
    posterior wall along the vertebra's posterior axis; ``level_min_mm`` the catalogue's
    shortest screw for the level.
    """
    sign = 1.0 if side == "left" else -1.0
    mesh_v = mesh_ct.copy()
    mesh_v.apply_transform(T_vertebra_ct)
    judge = Judge(mesh_v)
    diameters, lengths = (tuple(float(x) for x in c) for c in catalogue)
    lo, hi = np.asarray(mesh_v.bounds[0]) - 1.0, np.asarray(mesh_v.bounds[1]) + 1.0
    lo[0], hi[0] = (-2.0, hi[0]) if sign > 0 else (lo[0], 2.0)
    field = _Field(judge, lo, hi)
    entries = _posterior_entries(mesh_v, sign, arch_front_y_mm)
    medial = np.deg2rad(np.arange(MEDIAL_DEG[0], MEDIAL_DEG[1] + 1e-9, ANGLE_DEG))
    sagittal = np.deg2rad(np.arange(SAGITTAL_DEG[0], SAGITTAL_DEG[1] + 1e-9, ANGLE_DEG))
    M, G = (x.ravel() for x in np.meshgrid(medial, sagittal, indexing="ij"))
    dirs = _direction(sign, M, G)
    radii = np.array(diameters) / 2.0
    paths, fits = _screen(field, entries, dirs, lengths, radii, margin_mm, arch_front_y_mm)
    rule = _pedicle_rule(mesh_ct, T_vertebra_ct, side, lengths, level_min_mm)
    none = ReferenceScrew(0.0, 0.0, np.full(3, np.nan), np.full(3, np.nan), 0.0, len(paths), rule)
    if rule is None:
        return none
    best = fits(rule)
    if best.max() < 0:
        return none
    search = _Search(judge, sign, arch_front_y_mm, rule, margin_mm)

    def line(flat: int) -> tuple[np.ndarray, float, float]:
        e, k = divmod(int(flat), len(dirs))
        return entries[e], float(M[k]), float(G[k])

    found = _judged(search, best, rule, diameters, line, len(dirs))
    if found is None:
        return none
    found = _sized_up(search, best, rule, diameters, line, len(dirs), found)
    i, j, (margin, (e, m, g)) = found
    d = _direction(sign, m, g)
    return ReferenceScrew(diameters[i], rule.lengths_mm[j], e, d, margin, len(paths), rule)


def _judged(search, best, rule, diameters, line, per_entry):
    """From the largest screened diameter and the longest length down, the first size the
    judge passes on a spread of its screened lines: ``(i, j, (margin, line))`` or None."""
    for i in range(int(best.max()), -1, -1):
        for j in range(len(rule.lengths_mm) - 1, -1, -1):
            picked = _spread(np.flatnonzero(best[:, j] >= i), per_entry)
            if not picked.size:
                continue
            hit = search.first_passing([line(f) for f in picked], rule.lengths_mm[j], diameters[i])
            if hit is not None:
                return i, j, hit
    return None


def _sized_up(search, best, rule, diameters, line, per_entry, found):
    """Larger sizes while one passes: the pattern search from the found line and the
    screened lines that took the found size."""
    i, _, (_, start) = found
    while i + 1 < len(diameters):
        up = None
        for j in range(len(rule.lengths_mm) - 1, -1, -1):
            picked = _spread(np.flatnonzero(best[:, j] >= i), per_entry)[:REFINED_LINES]
            up = search.refine(
                [start, *[line(f) for f in picked]], rule.lengths_mm[j], diameters[i + 1]
            )
            if up is not None:
                found = (i + 1, j, up)
                break
        if up is None:
            break
        i, start = i + 1, up[1]
    return found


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
