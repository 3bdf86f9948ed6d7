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
ISLAND_FRACTION = 0.05  # a body under 5 % of the vertebra's volume: noise or a chip, left out


def load_mesh(path: str | Path, frame: str = "lps") -> trimesh.Trimesh:
    """Load a closed surface mesh in mm; a RAS mesh (``frame="ras"``) is turned into LPS.

    Raises
    ------
    InputError
        Unknown suffix, unreadable file, no triangles, not watertight (with the number of open
        edges), faces wound inside out (a mirrored export), an extent that is not a
        vertebra's in mm (metres or micrometres), or more than one body (two vertebrae).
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
    mesh = check_mesh(mesh, str(path))
    if frame == "ras":  # x and y negated: a proper rotation, the faces keep their winding
        mesh.apply_transform(np.diag([-1.0, -1.0, 1.0, 1.0]))
    return mesh


def check_mesh(mesh: trimesh.Trimesh, source: str) -> trimesh.Trimesh:
    """The checks planning relies on: a vertebra's size in mm, closed, wound outward, one body.

    Returns the vertebra: the mesh itself, or its one body without the islands of
    segmentation noise (each under :data:`ISLAND_FRACTION` of its volume; their number in
    ``metadata["islands_dropped"]``). A second body larger than that (two vertebrae, a
    detached process) is refused: which one to plan is not the product's guess.
    """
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
    if signed_volume(mesh) < 0:
        raise InputError(
            source,
            "faces",
            "triangles wound outward (positive volume)",
            "inside out: a mirrored export (one axis negated)? fix the normals or re-export",
        )
    return _one_body(mesh, source)


def signed_volume(mesh: trimesh.Trimesh) -> float:
    """The mesh's signed volume (mm^3; negative: faces wound inward), the divergence theorem's
    sum over the faces as trimesh's ``volume``, without the rest of trimesh's mass properties
    (its inertia tensor too: some ten times the arithmetic) that nothing here reads."""
    a, b, c = (np.asarray(mesh.vertices)[mesh.faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->", a, np.cross(b, c))) / 6.0


def face_pieces(mesh: trimesh.Trimesh) -> np.ndarray:
    """Each face's connected piece (F,), 0 first, from the mesh's (cached) face adjacency."""
    return trimesh.graph.connected_component_labels(mesh.face_adjacency, len(mesh.faces))


def _one_body(mesh: trimesh.Trimesh, source: str) -> trimesh.Trimesh:
    labels = face_pieces(mesh)
    if labels.max(initial=0) == 0:
        return mesh
    faces = [np.flatnonzero(labels == k) for k in range(labels.max() + 1)]
    bodies = sorted(mesh.submesh(faces, append=False), key=lambda b: -abs(b.volume))
    volumes = np.array([abs(b.volume) for b in bodies])
    large = volumes >= ISLAND_FRACTION * volumes[0]
    if large.sum() > 1:
        raise InputError(
            source,
            "bodies",
            f"one vertebra (one closed body; islands under {ISLAND_FRACTION:.0%} of its volume "
            "are left out)",
            f"{int(large.sum())} separate bodies of "
            f"{', '.join(f'{v / 1000:.3g}' for v in volumes[large][:4])} cm3: "
            "one vertebra per file (Slicer: Islands, keep the largest)",
        )
    body = bodies[0]
    body.metadata["islands_dropped"] = len(bodies) - 1
    return body
