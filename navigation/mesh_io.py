"""Loading a vertebra mesh (STL, PLY, OBJ in mm) with the checks planning relies on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from robot.errors import InputError

MIN_EXTENT_MM = 15.0
MAX_EXTENT_MM = 400.0
SUFFIXES = (".stl", ".ply", ".obj")


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """Load a closed surface mesh in mm.

    Raises
    ------
    InputError
        Unknown suffix, unreadable file, no triangles, not watertight (with the number of open
        edges), or an extent that is not a vertebra's in mm (metres or micrometres).
    """
    path = Path(path)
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
    extent = float(np.max(mesh.extents))
    if not MIN_EXTENT_MM <= extent <= MAX_EXTENT_MM:
        hint = " (metres?)" if extent < 1.0 else " (micrometres?)" if extent > 1e4 else ""
        raise InputError(
            str(path),
            "units",
            f"a vertebra in mm ({MIN_EXTENT_MM:.0f}-{MAX_EXTENT_MM:.0f} mm across)",
            f"{extent:.4g} across{hint}",
        )
    if not mesh.is_watertight:
        open_edges = int(np.sum(np.bincount(mesh.edges_unique_inverse) == 1))
        raise InputError(
            str(path), "surface", "a closed (watertight) surface", f"{open_edges} open edges"
        )
    if mesh.volume < 0:
        mesh.invert()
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
    return scene.compute_signed_distance(pts).numpy().astype(float)
