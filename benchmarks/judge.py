"""An independent judge of a planned screw (issue 36): breach and margin from the raw mesh.

It shares no code with the planner's own check (:mod:`navigation.planning.margins`,
:mod:`navigation.planning.sizing`,
:mod:`navigation.planning.corridor`, :mod:`navigation.planning.raycast`): no signed-distance grid,
no ray-parity
inside test, no vertebra frame. The screw's cylinder surface is sampled every
``STEP_MM`` (0.25 mm) along its axis and around its circumference, and its tip disc in rings
0.25 mm apart; each sample is

- **inside or outside** by the mesh's generalized winding number (libigl's fast winding number,
  Barill et al., SIGGRAPH 2018: inside where it exceeds 1/2), not by casting rays, so a ray
  grazing an edge cannot flip it and a small hole in the mesh does not open it;
- at the **distance** to the nearest triangle (open3d's closest-point query, unsigned).

The screw is judged as a surgeon reads a CT (Gertzbein & Robbins 1990): past the full-entry
station (the first station whose whole ring is inside; before it the screw is still entering
the sloped entry cortex), the **breach** is the deepest reach of a sample outside the bone; the
**margin** is the smallest distance of a sample to the cortex from ``SETTLE_MM`` past that
station to the tip; given the plane of the canal's posterior wall (``front``), only in front of
it, in the pedicle and the body, as surgeons mean the margin (behind it the screw is still in
the posterior elements it enters through; a breach there still counts). Grade A is no breach.

Used by ``bench_sizing`` (:mod:`benchmarks.reference_search`), ``bench_planning`` and the
planning tests; never by the planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import open3d as o3d
import trimesh

STEP_MM = 0.25
SETTLE_MM = 2.0  # the entry cortex the screw has just passed is not a wall
GRADES = ((2.0, "B"), (4.0, "C"), (6.0, "D"))


@dataclass(frozen=True)
class Verdict:
    """The judge's reading of one screw (mm)."""

    breach_mm: float  # deepest reach outside the bone past the full entry (0: none)
    margin_mm: float  # smallest distance to the cortex from SETTLE_MM past it (0 if breached)
    full_entry_mm: float  # from the entry to the first station wholly inside
    samples: int

    @property
    def grade(self) -> str:
        if self.breach_mm <= 0.0:
            return "A"
        return next((g for bound, g in GRADES if self.breach_mm < bound), "E")


def canal_front(frame) -> tuple[np.ndarray, np.ndarray]:
    """The plane of a vertebra's canal posterior wall in its mesh's frame: a point on it and
    the posterior unit axis (from a :class:`navigation.planning.vertebra_frame.VertebraFrame`)."""
    c = frame.canal_center_vertebra
    point = frame.to_ct(np.array([[0.0, c[1] + frame.canal_half_depth_mm, 0.0]]))[0]
    return point, frame.axes_ct()[1]


class Judge:
    """The judge for one mesh (``ct``, mm): :meth:`screw` grades a screw on it."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(mesh.faces, dtype=np.int64)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(self.vertices.astype(np.float32)),
            o3d.core.Tensor(self.faces.astype(np.uint32)),
        )

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Signed depth of points (N, 3): distance to the surface, positive inside (mm)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        wn = igl.fast_winding_number(self.vertices, self.faces, pts)
        dist = self._scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
        return np.where(wn > 0.5, dist, -dist).astype(float)

    def screw(
        self,
        entry: np.ndarray,
        direction: np.ndarray,
        length_mm: float,
        diameter_mm: float,
        front: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Verdict:
        """Breach, margin and full entry of a screw from ``entry`` along ``direction`` (mm).
        ``front``: a point on the canal's posterior wall and the posterior unit axis (mesh
        frame); the margin is judged in front of that plane (else everywhere)."""
        return self.screws([(entry, direction, length_mm, diameter_mm)], front)[0]

    def screws(
        self,
        screws: list[tuple[np.ndarray, np.ndarray, float, float]],
        front: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> list[Verdict]:
        """:meth:`screw` for many ``(entry, direction, length_mm, diameter_mm)`` at once (one
        winding-number evaluation)."""
        sampled = [_samples(*x) for x in screws]
        depth = self.depth(np.vstack([pts for pts, *_ in sampled]))
        out, k = [], 0
        for (pts, along, stations, around), (*_, length_mm, _) in zip(sampled, screws, strict=True):
            ahead = None if front is None else (pts - front[0]) @ front[1] <= 0.0
            out.append(_verdict(depth[k : k + len(pts)], along, stations, around, length_mm, ahead))
            k += len(pts)
        return out


def _samples(
    entry: np.ndarray, direction: np.ndarray, length_mm: float, diameter_mm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The screw's surface samples (M, 3), each one's distance along the axis (M,), the
    stations (S,) and the samples per ring: side rings first, then the tip disc."""
    entry = np.asarray(entry, float)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    r = 0.5 * diameter_mm
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    t = np.linspace(0.0, length_mm, int(np.ceil(length_mm / STEP_MM)) + 1)
    n_around = max(int(np.ceil(2 * np.pi * r / STEP_MM)), 8)
    a = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    ring = r * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)
    side = (entry + t[:, None, None] * d + ring[None]).reshape(-1, 3)
    end = entry + length_mm * d
    tip = [end[None]]
    for rho in np.arange(STEP_MM, r, STEP_MM):
        b = np.linspace(0.0, 2 * np.pi, max(int(np.ceil(2 * np.pi * rho / STEP_MM)), 6), False)
        tip.append(end + rho * (np.cos(b)[:, None] * u + np.sin(b)[:, None] * v))
    tip = np.vstack(tip)
    along = np.concatenate([np.repeat(t, n_around), np.full(len(tip), length_mm)])
    return np.vstack([side, tip]), along, t, n_around


def _verdict(
    depth: np.ndarray,
    along: np.ndarray,
    t: np.ndarray,
    n_around: int,
    length_mm: float,
    ahead: np.ndarray | None = None,
) -> Verdict:
    side_depth = depth[: len(t) * n_around].reshape(len(t), n_around)
    whole = np.flatnonzero(np.all(side_depth > 0.0, axis=1))
    t_full = float(t[whole[0]]) if whole.size else float(length_mm)
    # Never wholly inside: judged on all of it past the first millimetre.
    past = along >= (t_full if whole.size else min(1.0, length_mm)) - 1e-9
    breach = max(float(-depth[past].min()), 0.0)
    walls = along >= min(t_full + SETTLE_MM, length_mm) - 1e-9
    if ahead is not None and (walls & ahead).any():
        walls &= ahead
    margin = 0.0 if breach > 0.0 else float(depth[walls].min())
    return Verdict(breach, max(margin, 0.0), t_full, int(depth.size))
