"""CT label maps (NIfTI, nibabel) in: a vertebra's surface, and the CT's HU along a screw.

A label map is a NIfTI volume of integer labels with an affine from voxel indices to world
coordinates in RAS (NIfTI's convention, whatever the voxel axes' order). A vertebra's surface
is marching cubes (scikit-image) of its label's largest connected component, smoothed by a
Gaussian of half a voxel so the surface does not step with the voxels, taken to world
coordinates by the affine and then to the product's LPS (x and y negated).

Label numbers: VerSe (C1-C7 1-7, T1-T12 8-19, L1-L6 20-25, T13 28) and TotalSegmentator's
``total`` task (v2: L5 27, L4 28, L3 29, L2 30, L1 31, T12 32 ... T1 43, C7 44 ... C1 50,
S1 26) are known by name: ``--label L3`` with ``--label-scheme verse|totalsegmentator``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage

from common.errors import InputError
from navigation.formats.ct import read_ct
from navigation.formats.mesh import check_mesh, signed_volume
from navigation.formats.nifti import read_nifti
from navigation.tolerances import TOL

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def _names(first: int, prefix: str, count: int, step: int = 1) -> dict[str, int]:
    return {f"{prefix}{k + 1}": first + step * k for k in range(count)}


LABEL_SCHEMES: dict[str, dict[str, int]] = {
    "verse": {
        **_names(1, "C", 7),
        **_names(8, "T", 12),
        **_names(20, "L", 6),
        # VerSe's own transitional T13 is 28; the pig's further thoracic levels extend the
        # numbering past it (29-32: T14-T17), clear of VerSe's sacrum (26) and coccyx (27).
        "T13": 28,
        "T14": 29,
        "T15": 30,
        "T16": 31,
        "T17": 32,
    },
    "totalsegmentator": {
        **_names(31, "L", 5, -1),
        **_names(43, "T", 12, -1),
        **_names(50, "C", 7, -1),
        "S1": 26,
    },
}


@dataclass(frozen=True)
class LabelSurface:
    """A vertebra's surface from a label map.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        Closed surface, outward normals, LPS mm.
    label : int
    name : str
        The level's name when the scheme knows it, else ``label <n>``.
    voxel_mm : (3,) ndarray
        Voxel size along the map's axes, mm.
    voxels : int
        Voxels of the label's largest component.
    """

    mesh: trimesh.Trimesh
    label: int
    name: str
    voxel_mm: np.ndarray
    voxels: int


def resolve_label(text: str, scheme: str, source: str = "--label") -> tuple[int, str]:
    """A label number from ``"22"`` or a level name (``"L3"``) in the given scheme."""
    table = LABEL_SCHEMES.get(scheme)
    if table is None:
        raise InputError("--label-scheme", "value", f"one of {sorted(LABEL_SCHEMES)}", scheme)
    names = {v: k for k, v in table.items()}
    key = text.strip().upper()
    if key in table:
        return table[key], key
    try:
        value = int(text)
    except ValueError:
        raise InputError(
            source, "value", f"a label number or a level name of {scheme} (e.g. L3)", repr(text)
        ) from None
    return value, names.get(value, f"label {value}")


def read_label_map(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A NIfTI label map's integer labels and its affine (voxel -> RAS mm).

    Raises
    ------
    InputError
        Unreadable file, not 3D, no affine, or values that are not integers.
    """
    data, affine = read_nifti(path)
    if not np.issubdtype(data.dtype, np.integer):
        rounded = np.rint(data)
        if not np.allclose(data, rounded):
            raise InputError(str(path), "voxels", "integer labels", f"{data.dtype} values")
        data = rounded.astype(np.int64)
    return np.asarray(data), affine


def label_surface(path: str | Path, label: str, scheme: str = "verse") -> LabelSurface:
    """The surface of one label of a NIfTI label map, in LPS mm.

    Raises
    ------
    InputError
        Unreadable file, not 3D, no affine, a label not in the map or empty.
    """
    data, affine = read_label_map(path)
    value, name = resolve_label(label, scheme)
    return surface_of(data, affine, value, name, str(path))


def surface_of(
    data: np.ndarray, affine: np.ndarray, value: int, name: str, source: str
) -> LabelSurface:
    """The surface of label ``value`` of a label map (``data``, ``affine`` voxel -> RAS), in
    LPS mm: its largest connected component, smoothed by half a voxel, marching cubes.

    Raises
    ------
    InputError
        The label is not in the map, or too small for a vertebra.
    """
    from skimage.measure import marching_cubes

    mask = data == value
    if not mask.any():
        present = [int(v) for v in np.unique(data) if v != 0]
        shown = ", ".join(str(v) for v in present[:12]) + (" ..." if len(present) > 12 else "")
        raise InputError(
            source,
            "label",
            f"a label present in the map (present: {shown or 'none'})",
            f"{value} ({name}) has no voxels",
        )
    labels, n = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    if n > 1:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        mask = labels == int(np.argmax(sizes))
    voxels = int(mask.sum())
    if voxels < 50:
        raise InputError(source, "label", "a vertebra of at least 50 voxels", f"{voxels}")
    # Crop, pad (a closed surface) and smooth by half a voxel before marching cubes.
    idx = np.argwhere(mask)
    lo, hi = idx.min(axis=0) - 3, idx.max(axis=0) + 4
    lo_c = np.maximum(lo, 0)
    sub = np.zeros(hi - lo, float)
    crop = mask[lo_c[0] : hi[0], lo_c[1] : hi[1], lo_c[2] : hi[2]]
    off = lo_c - lo
    sub[
        off[0] : off[0] + crop.shape[0],
        off[1] : off[1] + crop.shape[1],
        off[2] : off[2] + crop.shape[2],
    ] = crop
    sub = ndimage.gaussian_filter(sub, 0.5)
    verts, faces, _, _ = marching_cubes(sub, 0.5)
    ijk = verts + lo
    world_ras = ijk @ affine[:3, :3].T + affine[:3, 3]
    points_lps = world_ras * np.array([-1.0, -1.0, 1.0])
    mesh = trimesh.Trimesh(points_lps, faces, process=True)
    if signed_volume(mesh) < 0:  # an affine with a negative determinant turns it inside out
        mesh.invert()
    check_mesh(mesh, f"{source} label {value}")
    voxel_mm = np.linalg.norm(affine[:3, :3], axis=0)
    return LabelSurface(mesh, value, name, voxel_mm, voxels)


def wall_hu(
    ct_path: str | Path, points_lps: np.ndarray, vertebra_lps: np.ndarray | None = None
) -> tuple[float, float]:
    """Mean and minimum CT value (HU) at points (N, 3) in LPS mm, trilinear.

    Plausibility: the CT must contain the points (and the vertebra's surface points
    ``vertebra_lps``, when given: the CT covers the label map) and show bone along the screw
    (a mean above :attr:`navigation.tolerances.NavigationTolerances.min_wall_hu`): air or
    soft tissue there means a CT of another patient, region or frame than the plan's.

    Raises
    ------
    InputError
        Unreadable CT, a voxel not a number, points outside its volume, or no bone along the screw.
    """
    from navigation.formats.ct import check_ct_finite

    data, affine = read_ct(ct_path)
    check_ct_finite(data, str(ct_path))
    inverse = np.linalg.inv(affine[:3, :3])

    def sample(points: np.ndarray) -> np.ndarray:
        ras = np.asarray(points, float) * np.array([-1.0, -1.0, 1.0])
        ijk = (ras - affine[:3, 3]) @ inverse.T
        return ndimage.map_coordinates(
            np.asarray(data, float), ijk.T, order=1, mode="constant", cval=np.nan
        )

    if vertebra_lps is not None:
        outside = float(np.mean(np.isnan(sample(vertebra_lps))))
        if outside > 0.0:
            raise InputError(
                str(ct_path),
                "volume",
                "a CT that covers the vertebra of the label map",
                f"{100 * outside:.0f} % of its surface outside the CT",
            )
    values = sample(points_lps)
    if np.isnan(values).any():
        raise InputError(
            str(ct_path), "volume", "a CT that contains the screw", "the screw lies outside it"
        )
    mean = float(values.mean())
    if mean < TOL.min_wall_hu:
        raise InputError(
            str(ct_path),
            "HU",
            f"bone along the screw (mean above {TOL.min_wall_hu:g} HU)",
            f"mean {mean:.0f} HU (air or soft tissue: a CT of another patient, region or frame)",
        )
    return mean, float(values.min())
