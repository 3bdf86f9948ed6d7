"""Loading a vertebra mesh (STL, PLY, OBJ in mm) with the checks planning relies on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from common.errors import InputError

MIN_EXTENT_MM = 15.0
MAX_EXTENT_MM = 400.0
SUFFIXES = (".stl", ".ply", ".obj")
# Rays cast to decide inside/outside (open3d's parity test): one ray that grazes an edge can
# flip a sign, so a point 3 mm inside can read 3 mm outside; the majority of five cannot flip
# without three coincident grazes.
SIGN_RAYS = 5


FRAMES = ("lps", "ras")


def load_mesh(path: str | Path, frame: str = "lps") -> trimesh.Trimesh:
    """Load a closed surface mesh in mm; a RAS mesh (``frame="ras"``) is turned into LPS.

    Raises
    ------
    InputError
        Unknown suffix, unreadable file, no triangles, not watertight (with the number of open
        edges), faces wound inside out (a mirrored export), or an extent that is not a
        vertebra's in mm (metres or micrometres).
    """
    path = Path(path)
    if frame not in FRAMES:
        raise InputError("--frame", "value", f"one of {FRAMES}", repr(frame))
    if path.suffix.lower() not in SUFFIXES:
        raise InputError(str(path), "file", "an STL, PLY or OBJ mesh", path.suffix or "no suffix")
    if not path.is_file():
        raise InputError(str(path), "file", "a readable mesh file", "no such file")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise InputError(str(path), "file", "a readable mesh", type(exc).__name__) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(str(path), "triangles", "a triangle mesh", "no triangles")
    check_mesh(mesh, str(path))
    if frame == "ras":  # x and y negated: a proper rotation, the faces keep their winding
        mesh.apply_transform(np.diag([-1.0, -1.0, 1.0, 1.0]))
    return mesh


def check_mesh(mesh: trimesh.Trimesh, source: str) -> trimesh.Trimesh:
    """The checks planning relies on: a vertebra's size in mm, closed, wound outward."""
    extent = float(np.max(mesh.extents))
    if not MIN_EXTENT_MM <= extent <= MAX_EXTENT_MM:
        hint = " (metres?)" if extent < 1.0 else " (micrometres?)" if extent > 1e4 else ""
        raise InputError(
            source,
            "units",
            f"a vertebra in mm ({MIN_EXTENT_MM:.0f}-{MAX_EXTENT_MM:.0f} mm across)",
            f"{extent:.4g} across{hint}",
        )
    if not mesh.is_watertight:
        open_edges = int(np.sum(np.bincount(mesh.edges_unique_inverse) == 1))
        raise InputError(
            source, "surface", "a closed (watertight) surface", f"{open_edges} open edges"
        )
    if mesh.volume < 0:
        raise InputError(
            source,
            "faces",
            "triangles wound outward (positive volume)",
            "inside out: a mirrored export (one axis negated)? fix the normals or re-export",
        )
    return mesh


def raycasting_scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    """An open3d scene for signed distances (negative inside) to a mesh."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    return scene


def signed_distance(scene: o3d.t.geometry.RaycastingScene, points: np.ndarray) -> np.ndarray:
    """Signed distance (mm, negative inside) of points (N, 3) to the scene's surface."""
    pts = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_signed_distance(pts, nsamples=SIGN_RAYS).numpy().astype(float)


def occupancy_grid(
    scene: o3d.t.geometry.RaycastingScene, bounds: np.ndarray, step: float, pad: float = 2.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inside/outside of the scene on a regular grid over ``bounds`` (2, 3) padded by ``pad``.

    Returns
    -------
    inside : (K, 3) ndarray
        Centres of the inside voxels, mm.
    lo : (3,) ndarray
        The grid's first voxel centre, mm.
    occ : (I, J, K) bool ndarray
        Occupancy, indexed like ``lo + step * (i, j, k)``.
    """
    lo = np.asarray(bounds[0], float) - pad
    shape = tuple(int(n) for n in np.ceil((np.asarray(bounds[1]) + pad - lo) / step) + 1)
    axes = [lo[i] + step * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)
    occ = scene.compute_occupancy(o3d.core.Tensor(grid), nsamples=SIGN_RAYS).numpy() > 0.5
    idx = np.argwhere(occ)
    return lo + step * idx, lo, occ
