"""An exhaustive reference for the planner's screw size: the largest screw that fits anywhere.

Slow and brute force on purpose, and written apart from the planner so that it shares none of
its search: the planner's only contribution is the safety rule the answer must satisfy, the
exact check :func:`navigation.margins.screw_margins` (grade A, the required margin past the
full-entry station) and the entry rule (full entry within the entry zone, the entry behind the
canal's posterior wall: through the posterior elements, not the side of the body). For one
pedicle and one screw length:

1. **Every line through the pedicle.** The bone's signed distance on a 0.5 mm grid (open3d's
   exact distance at every grid point, not the planner's 1 mm band), over the half of the
   vertebra the screw can reach. Pivots every 0.5 mm on the plane through the canal's centre
   (the pedicle is the only bone beside the canal there) wherever the smallest screw fits
   (to within half the pivots' diagonal),
   times every direction in the planner's stated ranges at 1 deg (medial and sagittal, in the
   vertebra frame): some 10^5 to 10^6 lines. Each line's entry is where it leaves the bone
   going back from its pivot.
2. **Axis screen.** A cylinder of radius r keeps a margin m wherever its axis is r + m from the
   cortex (triangle inequality), so the axis depth along each line bounds the screw it takes
   from below: per line the largest catalogue radius whose axis keeps r past the full-entry
   station (within the entry zone) and r + m where the margin is judged.
3. **Exact size.** The best 60 lines, spread over the pedicle, are sized by bisection with the
   exact check (continuous diameter, 0.02 mm), and the best five are refined by a pattern
   search over the line (pivot across it 0.5 -> 0.125 mm, angles 1 -> 0.25 deg) on the exact
   size.

The result is the largest diameter (continuous and catalogue) that fits at that length, and its
line. Used by ``bench_planning``; minutes per vertebra, never by the planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh

from navigation.margins import BreachContext, screw_margins
from navigation.raycast import raycasting_scene
from navigation.vertebra_frame import VertebraFrame

GRID_MM = 0.5
STEP_MM = 0.5
PIVOT_MM = 0.5
ANGLE_DEG = 1.0
EXACT_LINES = 60  # lines of the screen sized with the exact check
REFINED_LINES = 5  # of those, refined by the pattern search
SCREEN_SLACK_MM = PIVOT_MM / np.sqrt(2.0)  # a fitting line's distance to the nearest grid line


@dataclass(frozen=True)
class ReferenceSize:
    """The largest screw found for one pedicle at one length (vertebra frame, mm)."""

    diameter_mm: float  # continuous, exact check
    catalogue_mm: float | None  # the largest catalogue diameter not above it
    entry: np.ndarray
    direction: np.ndarray
    lines: int  # lines screened


def _direction(sign: float, medial: np.ndarray, sagittal: np.ndarray) -> np.ndarray:
    # The planner's convention (vertebra frame: x left, y posterior, z superior), restated.
    return np.stack(
        [
            -sign * np.sin(medial) * np.cos(sagittal),
            -np.cos(medial) * np.cos(sagittal),
            np.sin(sagittal),
        ],
        axis=-1,
    )


class _Field:
    """Signed depth (positive inside, mm) on a 0.5 mm grid, trilinear."""

    def __init__(self, scene: o3d.t.geometry.RaycastingScene, lo: np.ndarray, hi: np.ndarray):
        from scipy import ndimage

        self._ndimage = ndimage
        self.lo = lo
        shape = tuple(int(n) for n in np.ceil((hi - lo) / GRID_MM) + 1)
        axes = [lo[i] + GRID_MM * np.arange(shape[i]) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)
        sd = scene.compute_signed_distance(o3d.core.Tensor(grid), nsamples=5).numpy()
        self.values = -sd.astype(np.float32)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        idx = ((points.reshape(-1, 3) - self.lo) / GRID_MM).T
        out = self._ndimage.map_coordinates(self.values, idx, order=1, mode="constant", cval=-9)
        return out.reshape(points.shape[:-1])


def _exact_diameter(
    scene: o3d.t.geometry.RaycastingScene,
    context: BreachContext,
    pivot: np.ndarray,
    d: np.ndarray,
    length: float,
    margin: float,
    entry_zone: float,
    hi: float = 9.5,
) -> tuple[float, np.ndarray | None]:
    """The largest diameter (mm, 0.02 mm) a line takes under the exact check, and its entry."""
    rays = o3d.core.Tensor(np.concatenate([pivot, -d])[None].astype(np.float32))
    t = float(scene.cast_rays(rays)["t_hit"].numpy()[0])
    entry = pivot - t * d
    if not np.isfinite(t) or entry[1] < context.arch_front_y_mm:  # not through the arch
        return 0.0, None

    def fits(diameter: float) -> bool:
        m = screw_margins(scene, entry, d, length, diameter, None, context)
        return m.grade == "A" and m.margin_mm >= margin - 1e-6 and m.full_entry_mm <= entry_zone

    lo = 0.0
    if not fits(2.0):
        return 0.0, entry
    lo = 2.0
    while hi - lo > 0.02:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return lo, entry


def reference_size(
    mesh_ct: trimesh.Trimesh,
    frame: VertebraFrame,
    side: str,
    length_mm: float,
    diameters_mm: tuple[float, ...],
    margin_mm: float,
    entry_zone_mm: float,
    medial_deg: tuple[float, float],
    sagittal_deg: tuple[float, float],
) -> ReferenceSize:
    """The largest screw of ``length_mm`` that fits the pedicle on ``side`` anywhere.

    ``diameters_mm`` is the catalogue (ascending); ``medial_deg`` and ``sagittal_deg`` the
    planner's stated angle ranges (from, to).
    """
    sign = 1.0 if side == "left" else -1.0
    mesh_v = mesh_ct.copy()
    mesh_v.apply_transform(frame.T_vertebra_ct)
    scene = raycasting_scene(mesh_v)
    context = BreachContext(
        np.eye(3),
        np.zeros(3),
        frame.canal_center_vertebra[1] - frame.canal_half_depth_mm,
        frame.canal_center_vertebra[1] + frame.canal_half_depth_mm,
    )
    c = frame.canal_center_vertebra
    lo_v, hi_v = np.asarray(mesh_v.bounds[0]), np.asarray(mesh_v.bounds[1])
    lo, hi = lo_v - 1.0, hi_v + 1.0  # this side of the midline only
    lo[0], hi[0] = (-2.0, hi[0]) if sign > 0 else (lo[0], 2.0)
    field = _Field(scene, lo, hi)
    radii = np.array(diameters_mm) / 2.0
    # Pivots: the plane through the canal's centre, wherever the smallest screw fits.
    xs = np.arange(0.0, hi_v[0] if sign > 0 else -lo_v[0], PIVOT_MM) * sign
    zs = np.arange(lo_v[2], hi_v[2], PIVOT_MM)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    pivots = np.column_stack([X.ravel(), np.full(X.size, c[1]), Z.ravel()])
    # A line that fits crosses the plane within half a diagonal of a grid pivot, whose depth
    # is then at most that much under the line's (the field is 1-Lipschitz): screening at the
    # full r + m would drop a thin pedicle's only lines (the pig's T10-T11, 5.3-5.8 mm wide).
    pivots = pivots[field(pivots) >= radii[0] + margin_mm - SCREEN_SLACK_MM]
    medial = np.deg2rad(np.arange(medial_deg[0], medial_deg[1] + 1e-9, ANGLE_DEG))
    sagittal = np.deg2rad(np.arange(sagittal_deg[0], sagittal_deg[1] + 1e-9, ANGLE_DEG))
    M, G = np.meshgrid(medial, sagittal, indexing="ij")
    dirs = _direction(sign, M.ravel(), G.ravel())
    back = np.arange(0.0, 45.0, STEP_MM)
    along = np.arange(0.0, length_mm + 1e-9, STEP_MM)
    judged_from = along >= 0.0
    best = np.full((len(pivots), len(dirs)), -1, int)
    for k, p in enumerate(pivots):
        # Entry: the first station outside going back from the pivot.
        f_back = field(p[None, None, :] - back[None, :, None] * dirs[:, None, :])
        out = f_back < 0.0
        has = out.any(axis=1)
        t_in = back[np.argmax(out, axis=1)] - 0.5 * STEP_MM
        entry = p[None, :] - t_in[:, None] * dirs
        has &= entry[:, 1] >= context.arch_front_y_mm
        f = field(entry[:, None, :] + along[None, :, None] * dirs[:, None, :])  # (D, S)
        y = entry[:, None, 1] + along[None, :] * dirs[:, None, 1]
        front = y <= context.arch_front_y_mm
        for i, r in enumerate(radii):
            # The screen passes a grid line within the slack of the rule: the line that fits
            # may lie between grid lines; the exact sizing below decides.
            inside = f >= r - SCREEN_SLACK_MM
            first = np.argmax(inside, axis=1)
            ok = has & inside.any(axis=1) & (along[first] <= entry_zone_mm)
            past = judged_from[None, :] & (along[None, :] >= along[first][:, None])
            walls = (along[None, :] >= along[first][:, None] + 2.0) & front
            ok &= np.all(~past | inside, axis=1)
            ok &= np.all(~walls | (f >= r + margin_mm - SCREEN_SLACK_MM), axis=1)
            best[k] = np.where(ok, i, best[k])
            if not ok.any():
                break
    lines = best.size
    if best.size == 0 or best.max() < 0:  # no pivot takes the smallest screw, or no line
        return ReferenceSize(0.0, None, np.full(3, np.nan), np.full(3, np.nan), lines)
    # The best lines, spread: at most two per pivot.
    order = np.argsort(-best, axis=None, kind="stable")
    picked, per_pivot = [], {}
    for flat in order:
        k, j = np.unravel_index(flat, best.shape)
        if best[k, j] < best.max() - 2 or len(picked) >= EXACT_LINES:
            break
        if per_pivot.get(k, 0) < 2:
            per_pivot[k] = per_pivot.get(k, 0) + 1
            picked.append((pivots[k], float(M.ravel()[j]), float(G.ravel()[j])))

    def size(pivot: np.ndarray, m: float, g: float) -> tuple[float, np.ndarray | None]:
        d = _direction(sign, np.array(m), np.array(g))
        return _exact_diameter(scene, context, pivot, d, length_mm, margin_mm, entry_zone_mm)

    scored = sorted(((size(*line)[0], i) for i, line in enumerate(picked)), reverse=True)
    top = (0.0, None, None)
    for value, i in scored[:REFINED_LINES]:
        line = picked[i]
        steps = (PIVOT_MM, np.deg2rad(ANGLE_DEG))
        while steps[0] >= 0.125 - 1e-9:
            moved = True
            while moved:
                moved = False
                p, m, g = line
                # The pivot moves across the line (in its own plane), the angles turn.
                u = np.cross(_direction(sign, np.array(m), np.array(g)), [0.0, 0.0, 1.0])
                u /= np.linalg.norm(u)
                w = np.cross(_direction(sign, np.array(m), np.array(g)), u)
                for cand in (
                    (p + steps[0] * u, m, g),
                    (p - steps[0] * u, m, g),
                    (p + steps[0] * w, m, g),
                    (p - steps[0] * w, m, g),
                    (p, m + steps[1], g),
                    (p, m - steps[1], g),
                    (p, m, g + steps[1]),
                    (p, m, g - steps[1]),
                ):
                    v = size(*cand)[0]
                    if v > value + 0.01:
                        line, value, moved = cand, v, True
                        break
            steps = (steps[0] / 2.0, steps[1] / 2.0)
        if value > top[0]:
            top = (value, line, size(*line)[1])
    value, line, entry = top
    fitting = [x for x in diameters_mm if x <= value + 1e-9]
    d = _direction(sign, np.array(line[1]), np.array(line[2]))
    return ReferenceSize(value, max(fitting) if fitting else None, entry, d, lines)
