"""The vertebra's own anatomical frame, found from its surface mesh alone.

A plan must belong to the vertebra, not to the CT's axes: patients lie tilted, the lumbar
spine is lordotic (L5's endplates are tilted 20-30 deg from the scanner's axial plane) and
scoliotic vertebrae rotate. The frame is built from the anatomy:

1. **Left-right symmetry plane** (:mod:`navigation.planning.frame_symmetry`): the plane
   whose mirror image of the surface lies closest to the surface itself (robust mean of the
   mirrored points' distances, open3d unsigned distance), started from the principal axes of
   the bone and the file's x axis, refined by point-to-plane ICP of the mirrored surface
   (open3d closest points, scipy least squares). Its normal is the left-right axis.
2. **Canal axis**: the spinal canal is the one through-hole of a vertebra. Looking along a
   direction in the symmetry plane, the bone's silhouette (every triangle filled, OpenCV)
   shows the canal as an enclosed hole on the midline
   (:mod:`navigation.planning.frame_silhouette`); the direction with the largest hole is
   the canal's axis.
3. **Anterior**: the vertebral body is the thickest part of the bone; the direction from the
   canal to the deepest inside point (Euclidean distance transform, scipy) is anterior.
4. **Superior endplate**: a plane fitted (robust weighted least squares) to the body's
   cranial face, the body bounded by the canal's front wall (rays from the canal, open3d);
   its normal, kept in the symmetry plane, is the frame's z. Planning keeps screws parallel
   to it. The fit is made in the frame it defines (a fixed point, scipy's secant method) with
   soft selection edges, so the frame is the bone's, not the search's: a copy of the bone
   turned 10-30 deg gets the same frame within 0.003 deg and 0.001 mm, and the planner the
   same plan.

The sign of the canal axis (cranial or caudal) cannot be read from a symmetric shape alone;
it is taken from the file's claim (z superior) and checked afterwards by the planner against
the pedicles' height on the body (they arise from its cranial half).

Frame ``vertebra``: x to the vertebra's left, y posterior, z superior (superior endplate
normal), origin at the centre of the vertebral body; the same axes as LPS for a vertebra
lying straight in a CT. ``T_ct_vertebra`` maps vertebra points into the file's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage
from scipy.optimize import root_scalar

from common.errors import SpineNavError
from common.geometry import perpendicular_basis
from navigation.planning.frame_silhouette import (
    SILHOUETTE_MM,
    canal_hole,
    outline_mesh,
    silhouette,
    voxel_silhouette,
)
from navigation.planning.frame_symmetry import symmetry_plane, unit
from navigation.planning.raycast import occupancy_grid, raycasting_scene
from navigation.tolerances import TOL
from robot.transforms import make_transform, transform_points

GRID_MM = 1.0  # voxel size of the inside grid (body depth, body points)
OUTLINE_VOXEL_MM = 0.75
ENDPLATE_CONE_DEG = (30.0, 40.0)  # a face's normal this near the axis counts fully, to none
RAMP_MM = 2.0  # the endplate selection's edges fade over this width (mm)
ENDPLATE_ROUNDS = 12  # secant steps of the endplate's fixed point, at most
ENDPLATE_XTOL_RAD = 1e-8  # the fixed point's tilt to this (rad)
FRAME_PASSES = 8  # endplate fits and canal-wall measurements in turn, at most
FRAME_XTOL_MM = 1e-3  # a pass that moves the canal's wall less than this ends them


class OrientationError(SpineNavError):
    """The anatomy contradicts the frame the mesh file claims (LPS or RAS)."""


class AnatomyError(SpineNavError):
    """The mesh does not show what a vertebra's frame needs (a canal, a body)."""


@dataclass(frozen=True)
class VertebraFrame:
    """A vertebra's anatomical frame and the landmarks that define it.

    Attributes
    ----------
    T_ct_vertebra : (4, 4) ndarray
        The vertebra frame (x left, y posterior, z superior, origin at the body centre) in the
        mesh's frame ``ct``, mm.
    canal_center_vertebra : (3,) ndarray
        Centre of the canal's narrowest outline (vertebra frame, mm).
    canal_half_width_mm, canal_half_depth_mm : float
        Half extents of that outline across (x) and front to back (y).
    body_front_y_mm : float
        The body's anterior extent along y (vertebra frame, mm; negative).
    body_half_height_mm : float
        Half the body's height between its endplates at the centre, mm.
    symmetry_rms_mm : float
        Robust RMS distance of the mirrored surface to the surface (bilateral asymmetry).
    endplate_tilt_deg : float
        Angle between the canal axis and the superior endplate normal, deg.
    posterior_offset_deg : float
        Angle between the anatomy's posterior axis and the file's +y, deg.
    """

    T_ct_vertebra: np.ndarray
    canal_center_vertebra: np.ndarray
    canal_half_width_mm: float
    canal_half_depth_mm: float
    body_front_y_mm: float
    body_half_height_mm: float
    symmetry_rms_mm: float
    endplate_tilt_deg: float
    posterior_offset_deg: float

    @property
    def T_vertebra_ct(self) -> np.ndarray:
        R = self.T_ct_vertebra[:3, :3]
        return make_transform(R.T, -R.T @ self.T_ct_vertebra[:3, 3])

    def to_vertebra(self, points_ct: np.ndarray) -> np.ndarray:
        """Points (N, 3) from ``ct`` into the vertebra frame."""
        return transform_points(self.T_vertebra_ct, points_ct)

    def to_ct(self, points_vertebra: np.ndarray) -> np.ndarray:
        """Points (N, 3) from the vertebra frame into ``ct``."""
        return transform_points(self.T_ct_vertebra, points_vertebra)

    def axes_ct(self) -> np.ndarray:
        """The frame's x (left), y (posterior), z (superior) axes in ct, rows of (3, 3)."""
        return self.T_ct_vertebra[:3, :3].T.copy()

    def to_dict(self) -> dict:
        return {
            "T_ct_vertebra": self.T_ct_vertebra.tolist(),
            "canal_center_mm": self.to_ct(self.canal_center_vertebra[None])[0].tolist(),
            "canal_half_width_mm": self.canal_half_width_mm,
            "canal_half_depth_mm": self.canal_half_depth_mm,
            "body_half_height_mm": self.body_half_height_mm,
            "symmetry_rms_mm": self.symmetry_rms_mm,
            "endplate_tilt_deg": self.endplate_tilt_deg,
            "posterior_offset_deg": self.posterior_offset_deg,
        }


def canal_axis(inside: np.ndarray, n: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Direction in the symmetry plane along which the canal is seen as the largest hole.

    Returns the unit axis (signed toward the file's +z), the canal's pixels' centre in the
    plane across the axis at the bone's mid-height along it (a point in ct) and the hole's
    area (mm^2).
    """
    a, b = perpendicular_basis(n)
    # The coarse search looks at every other voxel along each axis at twice the pixel: the
    # canal's hole (~15 x 18 mm) stays a hole, at an eighth of the points.
    key = np.round((inside - inside.min(axis=0)) / GRID_MM).astype(int)
    sparse = inside[np.all(key % 2 == 0, axis=1)]

    def hole(psi: float, points: np.ndarray = inside, pixel: float = GRID_MM) -> tuple:
        d = np.cos(psi) * a + np.sin(psi) * b
        w = np.cross(n, d)
        sil, lo = voxel_silhouette(points, n, w, pixel)
        ij = canal_hole(sil, lo, c, pixel)
        if ij is None:
            return 0.0, None
        uv = lo + pixel * (ij.mean(axis=0) + 0.5)
        return pixel**2 * len(ij), uv[0] * n + uv[1] * w + (points.mean(axis=0) @ d) * d

    coarse = np.deg2rad(np.arange(0.0, 180.0, 6.0))
    areas = [hole(p, sparse, 2.0 * GRID_MM)[0] for p in coarse]
    k = int(np.argmax(areas))
    if areas[k] <= 0.0:
        raise AnatomyError("no spinal canal: the bone shows no enclosed hole on its midline")
    fine = coarse[k] + np.deg2rad(np.arange(-6.0, 6.01, 1.0))
    results = [hole(p) for p in fine]
    j = int(np.argmax([r[0] for r in results]))
    psi = fine[j]
    d = np.cos(psi) * a + np.sin(psi) * b
    area, centre = results[j]
    if d[2] < 0:
        d = -d
    return d, centre, area


def _ramp(x: np.ndarray, width: float) -> np.ndarray:
    """0 below -width/2, 1 above width/2, linear between: a selection's soft edge."""
    return np.clip(0.5 + np.asarray(x, float) / width, 0.0, 1.0)


def _fit_plane(
    points: np.ndarray, weights: np.ndarray, rounds: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Robust weighted least-squares plane (centroid, unit normal) of points (N, 3): each
    round the points beyond about 2.5 RMS (at least 0.5 mm) of the last plane fade out.
    Every weight is continuous in the points, so a slightly moved selection gives a slightly
    moved plane (a hard cut would jump)."""
    w = np.asarray(weights, float)
    for _ in range(rounds):
        c = w @ points / w.sum()
        q = points - c
        _, vectors = np.linalg.eigh(q.T @ (q * w[:, None]))
        normal = vectors[:, 0]
        r = np.abs(q @ normal)
        s = max(2.5 * np.sqrt(w @ r**2 / w.sum()), 0.5)
        w = weights * _ramp(s - r, 0.4 * s)
    return c, normal


@dataclass(frozen=True)
class _Endplates:
    """The body's endplates fitted in one frame (coordinates relative to the canal point)."""

    superior_c: np.ndarray
    superior_n: np.ndarray  # toward +z
    inferior_c: np.ndarray


def _endplates(verts: np.ndarray, normals: np.ndarray, body_back_y: float) -> _Endplates:
    """The superior and inferior endplates: planes fitted to the body's faces that look up
    (down) within ``ENDPLATE_CONE_DEG`` of z, above (below) the body's mid-height. The body is
    the bone more than 2 mm in front of ``body_back_y`` (the canal's front) and within 70 % of
    the body's half width of the midline. Every edge of the selection is soft (``RAMP_MM``,
    the cone's two angles), so the fit is continuous in the frame it is made in.

    Parameters
    ----------
    verts, normals : (N, 3) ndarray
        The mesh's vertices and unit vertex normals in the frame (mm).
    body_back_y : float
        The canal's anterior wall along y (mm).
    """
    body = verts[:, 1] < body_back_y - 2.0
    if body.sum() < 50:
        raise AnatomyError("no vertebral body in front of the canal")
    half_width = float(np.abs(verts[body, 0]).max())
    weight = _ramp(body_back_y - 2.0 - verts[:, 1], RAMP_MM) * _ramp(
        0.7 * half_width - np.abs(verts[:, 0]), RAMP_MM
    )
    keep = weight > 0.0
    verts, normals, weight = verts[keep], normals[keep], weight[keep]
    zc = 0.5 * (verts[:, 2].min() + verts[:, 2].max())
    lo, hi = np.cos(np.deg2rad(ENDPLATE_CONE_DEG[::-1]))
    up = weight * np.clip((normals[:, 2] - lo) / (hi - lo), 0, 1) * _ramp(verts[:, 2] - zc, RAMP_MM)
    down = (
        weight * np.clip((-normals[:, 2] - lo) / (hi - lo), 0, 1) * _ramp(zc - verts[:, 2], RAMP_MM)
    )
    if (up > 0.5).sum() < 20 or (down > 0.5).sum() < 20:
        raise AnatomyError("no endplates: the body shows no cranial or caudal face")
    sup_c, sup_n = _fit_plane(verts[up > 0.0], up[up > 0.0])
    inf_c, _ = _fit_plane(verts[down > 0.0], down[down > 0.0])  # sets the body's mid-height
    return _Endplates(sup_c, sup_n if sup_n[2] > 0 else -sup_n, inf_c)


def _about_x(normal: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) about x that turns z to ``normal`` kept in the y-z plane."""
    z = unit(np.array([0.0, normal[1], normal[2]]))
    return np.column_stack([[1.0, 0.0, 0.0], np.cross(z, [1.0, 0.0, 0.0]), z])


def _endplate_frame(
    vertices: np.ndarray,
    normals: np.ndarray,
    R0: np.ndarray,
    pivot: np.ndarray,
    front_ct: np.ndarray,
    theta0: float,
) -> tuple[np.ndarray, _Endplates, float]:
    """The frame R0 turned about its x by the tilt whose endplate fit (:func:`_endplates`) is
    level in it, the fit and the tilt (rad; searched from ``theta0``).

    The canal axis R0's z only starts the search (its search is 1 deg coarse and its optimum
    flat); the fixed point belongs to the bone, so a moved copy of the bone gets the same frame
    to far below a voxel. A fit made in a frame turned by delta turns back by about 0.6
    delta (the concave endplate's selection moves with the frame), so the plain iteration
    oscillates: scipy's secant method finds the fixed point in a few fits.

    Parameters
    ----------
    vertices, normals : (N, 3) ndarray
        The mesh's vertices (ct, mm) and unit vertex normals.
    R0 : (3, 3) ndarray
        Axes (columns: left, posterior, along the canal) in ct.
    pivot : (3,) ndarray
        A point in the canal at the bone's mid-height (ct, mm): the frame turns about it.
    front_ct : (3,) ndarray
        A point on the canal's anterior wall (ct, mm): the body lies in front of it.
    """

    def fitted(theta: float) -> tuple[np.ndarray, _Endplates]:
        R = R0 @ _about_x(np.array([0.0, -np.sin(theta), np.cos(theta)]))
        back_y = float((front_ct - pivot) @ R[:, 1])
        return R, _endplates((vertices - pivot) @ R, normals @ R, back_y)

    fits: dict[float, tuple[np.ndarray, _Endplates]] = {}  # the secant asks again for some

    def turn(theta: float) -> float:
        if theta not in fits:
            fits[theta] = fitted(theta)
        n_fit = fits[theta][1].superior_n
        return float(np.arctan2(-n_fit[1], n_fit[2]))

    first = theta0 + turn(theta0)
    found = root_scalar(
        turn, x0=theta0, x1=first, method="secant", xtol=ENDPLATE_XTOL_RAD, maxiter=ENDPLATE_ROUNDS
    )
    theta = float(found.root) if found.converged else first
    R, fit = fits[theta] if theta in fits else fitted(theta)
    return R, fit, theta


def _canal_front(
    scene: o3d.t.geometry.RaycastingScene, R: np.ndarray, pivot: np.ndarray, heights: np.ndarray
) -> np.ndarray:
    """A point on the canal's anterior wall (ct, mm): where rays from the canal, on and
    beside the midline at ``heights`` (mm along R's z from ``pivot``), sent anterior (-y of R)
    first meet the bone, the most posterior of them (the wall's narrowest place, as the
    canal's outline shows it). Continuous in the frame, where a silhouette's edge moves by
    whole pixels.

    Parameters
    ----------
    R : (3, 3) ndarray
        Axes (columns: left, posterior, superior) in ct.
    pivot : (3,) ndarray
        A point inside the canal (ct, mm), on or near the midline.
    """
    x, z = np.meshgrid([-2.0, 0.0, 2.0], heights, indexing="ij")
    starts = pivot + x.reshape(-1, 1) * R[:, 0] + z.reshape(-1, 1) * R[:, 2]
    rays = np.hstack([starts, np.tile(-R[:, 1], (len(starts), 1))]).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    t = hits["t_hit"].numpy().astype(float)
    # A ray that meets a face turned away from it started inside bone (a lamina bridging the
    # canal at that height): it says nothing about the wall.
    entering = hits["primitive_normals"].numpy() @ R[:, 1] > 0.0
    t = t[np.isfinite(t) & entering]
    if len(t) == 0:
        raise AnatomyError("no vertebral body in front of the canal")
    return pivot - float(np.min(t)) * R[:, 1]


def find_frame(
    mesh: trimesh.Trimesh, scene: o3d.t.geometry.RaycastingScene | None = None
) -> VertebraFrame:
    """The vertebra's anatomical frame (see the module docstring).

    Raises
    ------
    AnatomyError
        No canal, or no body in front of it.
    OrientationError
        The anatomy's posterior axis points away from the file's +y (e.g. a RAS mesh read as
        LPS), or more than 75 deg off it.
    """
    scene = scene or raycasting_scene(mesh)
    inside, lo, occ = occupancy_grid(scene, mesh.bounds, GRID_MM)
    n, c, sym_rms = symmetry_plane(mesh, scene, inside)
    d, canal_ct, _ = canal_axis(inside, n, c)
    # Anterior: toward the deepest inside point (the body), across the canal axis.
    depth = ndimage.distance_transform_edt(occ) * GRID_MM
    deep = lo + GRID_MM * np.array(np.unravel_index(np.argmax(depth), depth.shape))
    ap = np.cross(n, d)
    if (deep - canal_ct) @ ap > 0:  # ap points to the body: make it posterior
        ap = -ap
    # Right-handed: x = y x z. The symmetry normal's sign follows from posterior and superior.
    x_axis = np.cross(ap, d)
    posterior_offset = _check_posterior(ap)
    # The endplates, fitted in the frame they define (:func:`_endplate_frame`), and the
    # canal's front wall that bounds the body, seen in that frame (:func:`_canal_front`), in
    # turn until the wall stops moving: continuous landmarks only, so that a moved copy of the
    # bone gets the same frame (a silhouette's pixels would move it by 0.2 deg).
    R0 = np.column_stack([x_axis, ap, d])
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    vertex_normals = np.asarray(mesh.vertex_normals)
    pivot = canal_ct + (c - canal_ct @ n) * n  # the canal's point moved onto the plane
    R, theta, heights, front_ct = R0, 0.0, np.arange(-5.0, 5.1, 1.0), None
    for _ in range(FRAME_PASSES):
        seen, front_ct = front_ct, _canal_front(scene, R, pivot, heights)
        if seen is not None and abs((front_ct - seen) @ R[:, 1]) < FRAME_XTOL_MM:
            break
        R, fit, theta = _endplate_frame(vertices, vertex_normals, R0, pivot, front_ct, theta)
        low, high = fit.inferior_c[2] + RAMP_MM, fit.superior_c[2] - RAMP_MM
        heights = np.linspace(low, high, max(int((high - low) / GRID_MM), 2))
    # Origin: the body's centre, from continuous landmarks only: on the symmetry plane,
    # midway between the endplates' centroids (fitted to surface vertices).
    mid = 0.5 * (fit.superior_c + fit.inferior_c)
    origin = pivot + R @ np.array([0.0, mid[1], mid[2]])
    T = make_transform(R, origin)
    # The canal's outline seen along z, from the mesh simplified in the frame (a moved copy of
    # the bone in the same frame gives the same outline).
    vertices_v = (vertices - origin) @ R
    simple = outline_mesh(vertices_v, faces)
    cx, cy, half_w, half_d = _canal_outline(simple, np.eye(3)[0], np.eye(3)[1], np.zeros(3))
    canal_v = np.array([cx, cy, 0.0])
    tilt = float(np.degrees(np.arccos(np.clip(R[:, 2] @ d, -1.0, 1.0))))
    half_height = 0.5 * float(fit.superior_c[2] - fit.inferior_c[2])
    return VertebraFrame(
        T_ct_vertebra=T,
        canal_center_vertebra=canal_v,
        canal_half_width_mm=half_w,
        canal_half_depth_mm=half_d,
        body_front_y_mm=float(vertices_v[:, 1].min()),
        body_half_height_mm=half_height,
        symmetry_rms_mm=sym_rms,
        endplate_tilt_deg=tilt,
        posterior_offset_deg=posterior_offset,
    )


def _check_posterior(ap: np.ndarray) -> float:
    """The posterior axis's angle from the file's +y (deg); an OrientationError beyond
    ``TOL.max_posterior_offset_deg`` (a RAS mesh read as LPS, or one turned far)."""
    posterior_offset = float(np.degrees(np.arccos(np.clip(ap[1], -1.0, 1.0))))
    if posterior_offset > TOL.max_posterior_offset_deg:
        hint = (
            "; is it a RAS mesh? (read it with --frame ras)"
            if ap[1] < 0
            else "; the mesh is turned far from the stated frame"
        )
        raise OrientationError(
            f"orientation: the spinous process points {posterior_offset:.0f} deg away from +y "
            f"(posterior in LPS){hint}"
        )
    return posterior_offset


def _canal_outline(
    outline: tuple[np.ndarray, np.ndarray], x: np.ndarray, y: np.ndarray, origin: np.ndarray
) -> tuple[float, float, float, float]:
    """The canal's narrowest outline seen along x cross y: its centre (x, y relative to
    ``origin``), half width and half depth, mm."""
    sil, lo = silhouette(*outline, x, y)
    ij = canal_hole(sil, lo, float(origin @ x))
    if ij is None:
        raise AnatomyError("no spinal canal along the canal axis")
    uv = lo + SILHOUETTE_MM * (ij + 0.5)
    cx = 0.5 * (uv[:, 0].min() + uv[:, 0].max()) - origin @ x
    cy = 0.5 * (uv[:, 1].min() + uv[:, 1].max()) - origin @ y
    half_w = 0.5 * (float(np.ptp(uv[:, 0])) + SILHOUETTE_MM)
    half_d = 0.5 * (float(np.ptp(uv[:, 1])) + SILHOUETTE_MM)
    return float(cx), float(cy), half_w, half_d
