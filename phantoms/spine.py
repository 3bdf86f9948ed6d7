"""The synthetic pig spine: levels of T10-T15 and L1-L6 (default L1-L6) posed along a gently
curved spine, their facet joints set against each other, on a base plate with fiducial
spheres, a patient reference array clamped to a spinous process, and the robot's marker array
geometry. Writes meshes (STL and PLY), ground truth JSON and marker files.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import trimesh

from common.errors import InputError
from common.processes import child_pool
from navigation.formats.points import write_points
from phantoms import markers
from phantoms.facets import inferior_facet_shifts, joint_gaps
from phantoms.formats import PHANTOM_TRUTH, write_marker_geometry, write_truth
from phantoms.vertebra import (
    DISC_MM,
    LEVELS,
    VertebraDims,
    canal_center,
    grid_size,
    mesh_vertebra,
    varied_dims,
)
from phantoms.vertebra_truth import measure_morphometry, pedicle_truth
from robot.transforms import make_transform, transform_points

MAX_RESOLUTION_MM = 0.5
MEMORY_LIMIT_BYTES = 8 * 1024**3
BYTES_PER_SAMPLE = 40  # volume, block repeats, marching cubes and SDF temporaries (measured)
TRUTH_FORMAT = PHANTOM_TRUTH


def parse_levels(text: str, source: str = "--levels") -> list[str]:
    """``"all"`` (T10-L6), ``"L1-L6"``, ``"T14-L2"`` or ``"L3"`` into a list of level names."""
    if text.strip().lower() == "all":
        return list(LEVELS)
    parts = [p.strip().upper() for p in text.split("-")]
    if len(parts) not in (1, 2) or any(p not in LEVELS for p in parts):
        raise InputError(
            source,
            "levels",
            f"all, a level or a range of {LEVELS[0]}..{LEVELS[-1]} such as L2-L4 or T14-L2",
            repr(text),
        )
    first, last = LEVELS.index(parts[0]), LEVELS.index(parts[-1])
    if last < first:
        raise InputError(
            source, "levels", "a cranial-to-caudal range such as L2-L4", f"{text!r} runs backwards"
        )
    return list(LEVELS[first : last + 1])


def memory_estimate(dims: list[VertebraDims], resolution_mm: float) -> int:
    """Peak bytes to mesh the largest vertebra at a resolution."""
    return max(grid_size(d, resolution_mm) for d in dims) * BYTES_PER_SAMPLE


def check_resolution(dims: list[VertebraDims], resolution_mm: float) -> None:
    """Refuse a resolution coarser than 0.5 mm or one that would exhaust memory."""
    if not (np.isfinite(resolution_mm) and 0.0 < resolution_mm <= MAX_RESOLUTION_MM):
        raise InputError(
            "--resolution",
            "resolution_mm",
            f"a grid spacing in (0, {MAX_RESOLUTION_MM}] mm",
            str(resolution_mm),
        )
    need = memory_estimate(dims, resolution_mm)
    if need > MEMORY_LIMIT_BYTES:
        raise InputError(
            "--resolution",
            "resolution_mm",
            f"a grid that fits in {MEMORY_LIMIT_BYTES / 1024**3:.0f} GiB",
            f"{resolution_mm} mm needs about {need / 1024**3:.0f} GiB per vertebra",
        )


def level_poses(dims: list[VertebraDims], rng: np.random.Generator) -> list[np.ndarray]:
    """``T_ct_level`` of each level: stacked caudally (-z) with discs, a gentle curve, jitter."""
    heights = [2 * d.body_half_height for d in dims]
    centres = -np.cumsum([0.0] + [0.5 * (a + b) + DISC_MM for a, b in itertools.pairwise(heights)])
    centres -= centres.mean()
    poses = []
    for k, z in enumerate(centres):
        s = (k - (len(dims) - 1) / 2.0) / max(len(dims), 1)
        angle = np.deg2rad(6.0 * s + rng.normal(0.0, 1.0))  # slight kyphosis and variation
        yaw = np.deg2rad(rng.normal(0.0, 1.0))
        c, sn = np.cos(angle), np.sin(angle)
        Rx = np.array([[1, 0, 0], [0, c, -sn], [0, sn, c]])
        cy, sy = np.cos(yaw), np.sin(yaw)
        Ry = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        t = np.array([rng.normal(0.0, 0.5), 4.0 * s**2 + rng.normal(0.0, 0.5), z])
        poses.append(make_transform(Ry @ Rx, t))
    return poses


def posed_levels(
    levels: list[str], rng: np.random.Generator
) -> tuple[list[VertebraDims], list[np.ndarray], list[dict]]:
    """Each level's seeded dimensions and pose ``T_ct_level``, the inferior facets set against
    the next level's superior ones as posed, and the facet joints' measured gaps."""
    dims = [varied_dims(name, rng) for name in levels]
    poses = level_poses(dims, rng)
    for k in range(len(dims) - 1):
        dims[k] = replace(dims[k], inferior_facet_angle_deg=dims[k + 1].facet_angle_deg)
        shift = inferior_facet_shifts(dims[k], poses[k], dims[k + 1], poses[k + 1])
        dims[k] = replace(
            dims[k], iap_shift_left_mm=shift["left"], iap_shift_right_mm=shift["right"]
        )
    joints = []
    for k in range(len(dims) - 1):
        gaps = joint_gaps(dims[k], poses[k], dims[k + 1], poses[k + 1])
        for side, gap in gaps.items():
            joints.append(
                {
                    "levels": f"{levels[k]}-{levels[k + 1]}",
                    "side": side,
                    "gap_mm": gap,
                    "facet_angle_deg": dims[k + 1].facet_angle_deg,
                }
            )
    return dims, poses, joints


@dataclass(frozen=True)
class LevelResult:
    """One meshed level, in the ct frame."""

    name: str
    dims: VertebraDims
    T_ct_level: np.ndarray
    outer: trimesh.Trimesh
    inner: trimesh.Trimesh
    truth: dict


def _float32_exact(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh as an STL file (float32 vertices) will hold it, still closed.

    Two vertices a hair apart can round to the same float32 point, and the STL read back then
    has edges shared by four triangles (not watertight). Only then: the vertices are rounded
    to float32 and merged, the collapsed triangles dropped (an edge collapse keeps the surface
    closed). Meshes without such a pair are returned unchanged, bit for bit.
    """
    v32 = mesh.vertices.astype(np.float32)
    if len(np.unique(v32, axis=0)) == len(v32):
        return mesh
    out = trimesh.Trimesh(v32.astype(float), mesh.faces, process=False)
    out.merge_vertices()
    out.update_faces(out.nondegenerate_faces())
    out.update_faces(out.unique_faces())
    out.remove_unreferenced_vertices()
    return out


def _build_level(args: tuple[str, VertebraDims, np.ndarray, float]) -> LevelResult:
    name, dims, T, res = args
    meshes = mesh_vertebra(dims, res)
    outer = meshes.outer.copy()
    inner = meshes.inner.copy()
    outer.apply_transform(T)
    inner.apply_transform(T)
    outer, inner = _float32_exact(outer), _float32_exact(inner)
    R = T[:3, :3]
    peds = []
    for p in pedicle_truth(dims):
        peds.append(
            {
                "side": p.side,
                "isthmus_center_mm": transform_points(T, p.isthmus_center[None])[0].tolist(),
                "axis": (R @ p.axis).tolist(),
                "isthmus_width_mm": p.isthmus_width,
                "isthmus_height_mm": p.isthmus_height,
                "entry_mm": transform_points(T, p.entry[None])[0].tolist(),
                "anterior_cortex_mm": transform_points(T, p.anterior_cortex[None])[0].tolist(),
                "cortex_to_cortex_mm": p.cortex_to_cortex,
                "corridor_start_mm": transform_points(T, p.corridor_start[None])[0].tolist(),
                "corridor_end_mm": transform_points(T, p.corridor_end[None])[0].tolist(),
                "corridor_length_mm": p.corridor_length,
            }
        )
    truth = {
        "level": name,
        "T_ct_level": T.tolist(),
        "pedicles": peds,
        "canal": {
            "center_mm": transform_points(T, canal_center(dims)[None])[0].tolist(),
            "axis": (R @ np.array([0.0, 0.0, 1.0])).tolist(),
            "width_mm": 2 * dims.canal_half_width,
            "depth_mm": 2 * dims.canal_half_depth,
        },
        "dimensions_mm_deg": asdict(dims),
        "morphometry_mm_deg": measure_morphometry(dims),
        "outer_volume_mm3": float(outer.volume),
        "inner_volume_mm3": float(inner.volume),
        "triangles": {"outer": len(outer.faces), "inner": len(inner.faces)},
    }
    return LevelResult(name, dims, T, outer, inner, truth)


@dataclass(frozen=True)
class Phantom:
    """A built phantom: levels, fiducials, reference array pose, ground truth."""

    levels: list[LevelResult]
    fiducials: dict[str, np.ndarray]
    T_ct_ref: np.ndarray
    truth: dict


def build_phantom(
    levels: list[str],
    seed: int,
    resolution_mm: float = 0.5,
    workers: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> Phantom:
    """Build the phantom in memory (seeded: the same seed gives the same meshes)."""
    rng = np.random.default_rng(seed)
    dims, poses, joints = posed_levels(levels, rng)
    check_resolution(dims, resolution_mm)
    jobs = [(name, d, T, resolution_mm) for name, d, T in zip(levels, dims, poses, strict=True)]
    workers = workers or min(2, os.cpu_count() or 1, len(jobs))
    if mp.current_process().daemon:  # e.g. a Dask worker: it may not start processes
        workers = 1
    results: list[LevelResult] = []
    if workers > 1:
        with child_pool(workers) as pool:
            for r in pool.map(_build_level, jobs):
                results.append(r)
                if progress:
                    progress(f"meshed {r.name}")
    else:
        for job in jobs:
            results.append(_build_level(job))
            if progress:
                progress(f"meshed {job[0]}")
    z = np.array([T[2, 3] for T in poses])
    half_length = 0.5 * (z.max() - z.min()) + max(d.body_half_height for d in dims)
    plate_y = -max(d.body_half_depth for d in dims) - 18.0
    fiducials = markers.fiducial_positions(half_length, plate_y)
    # The reference array: clamped to the tip of the most cranial spinous process, its marker
    # plane facing the tracker above (posterior, +y), cranial of the clamp.
    first = results[0]
    d0 = first.dims
    tip_local = np.array(
        [
            0.0,
            canal_center(d0)[1] + d0.canal_half_depth + d0.lamina_thickness + d0.spinous_length,
            0.0,
        ]
    )
    clamp = transform_points(first.T_ct_level, tip_local[None])[0]
    R_ct_ref = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T_ct_ref = make_transform(R_ct_ref, clamp + np.array([0.0, 30.0, 110.0]))
    truth = {
        "format": TRUTH_FORMAT,
        "seed": seed,
        "resolution_mm": resolution_mm,
        "cortex_mm": d0.cortex,
        "frame": "ct: LPS (+x left, +y posterior, +z cranial), mm",
        "levels": [r.truth for r in results],
        "facet_joints": joints,
        "fiducials": [{"name": n, "center_mm": p.tolist()} for n, p in fiducials.items()],
        "base_plate": {"top_y_mm": plate_y, "note": "fiducial spheres on posts above the plate"},
        "ref": {
            "T_ct_ref": T_ct_ref.tolist(),
            "geometry": "ref_geometry.json",
            "clamped_to": f"{first.name} spinous process",
        },
        "robot_marker": {"geometry": "robot_marker_geometry.json"},
    }
    return Phantom(results, fiducials, T_ct_ref, truth)


def _base_plate(phantom: Phantom) -> trimesh.Trimesh:
    """The base plate, fiducial posts and fiducial spheres (4 mm), ct frame."""
    y = phantom.truth["base_plate"]["top_y_mm"]
    zs = [p[2] for p in phantom.fiducials.values()]
    plate = trimesh.creation.box([150.0, 8.0, max(zs) - min(zs) + 40.0])
    plate.apply_translation([0.0, y - 4.0, 0.5 * (max(zs) + min(zs))])
    parts = [plate]
    for p in phantom.fiducials.values():
        height = p[1] - y
        post = trimesh.creation.cylinder(radius=2.5, height=height, sections=24)
        post.apply_transform(
            make_transform(
                np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), [p[0], y + height / 2 - 2.0, p[2]]
            )
        )
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
        sphere.apply_translation(p)
        parts += [post, sphere]
    return trimesh.util.concatenate(parts)


def write_phantom(phantom: Phantom, folder: str | Path) -> list[Path]:
    """Write every file of the phantom into ``folder`` (a new or empty folder, created if
    missing: the commands build it as a temporary folder and put it in place when complete,
    so nothing is ever mixed with an older phantom).

    Raises
    ------
    InputError
        ``folder`` cannot be written.
    """
    tmp = Path(folder)
    try:
        tmp.mkdir(parents=True, exist_ok=True)
        files: list[Path] = []
        for r in phantom.levels:
            for kind, mesh in (("outer", r.outer), ("inner", r.inner)):
                for ext in ("stl", "ply"):
                    path = tmp / f"{r.name}_{kind}.{ext}"
                    mesh.export(path)
                    files.append(path)
        for kind in ("outer", "inner"):
            spine = trimesh.util.concatenate([getattr(r, kind) for r in phantom.levels])
            path = tmp / f"spine_{kind}.stl"
            spine.export(path)
            files.append(path)
        path = tmp / "base_plate.stl"
        _base_plate(phantom).export(path)
        files.append(path)
        files.append(write_truth(tmp / "truth.json", phantom.truth))
        for name, label, geometry in (
            ("ref", "patient reference (NDI 8700339 geometry)", markers.REF_MARKERS_MM),
            ("robot_marker", "robot tool-interface array", markers.ROBOT_MARKERS_MM),
        ):
            files.append(
                write_marker_geometry(
                    tmp / f"{name}_geometry.json", label, geometry, markers.SPHERE_DIAMETER_MM
                )
            )
        files.append(write_points(tmp / "fiducials_ct.csv", phantom.fiducials))
        return files
    except OSError as exc:
        raise InputError(str(tmp), "--out", "a writable folder", exc.strerror) from None
