"""Vertebra meshes: STL, PLY or OBJ in mm, in ct (LPS; a RAS export is turned into LPS), with
the checks planning relies on (a vertebra's size in mm, closed, wound outward)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from common.errors import InputError

MIN_EXTENT_MM = 15.0
MAX_EXTENT_MM = 400.0
SUFFIXES = (".stl", ".ply", ".obj")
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
