"""Label maps (and a plain CT) voxelised from meshes, laid out as segmentation tools and
DICOM converters write them: for the examples, the tests and the benchmarks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from navigation.planning.raycast import raycasting_scene


def voxel_affine(lo_lps: np.ndarray, hi_lps: np.ndarray, voxel: float, style: str) -> np.ndarray:
    """A NIfTI affine (voxel -> RAS) covering an LPS box: voxel axes along R, A, S (``ras``)
    or along L, P, S (``lps``, as DICOM-converted volumes often are)."""
    A = np.eye(4)
    if style == "ras":
        A[:3, :3] = np.diag([voxel, voxel, voxel])
        A[:3, 3] = [-hi_lps[0], -hi_lps[1], lo_lps[2]]
    else:
        A[:3, :3] = np.diag([-voxel, -voxel, voxel])
        A[:3, 3] = [-lo_lps[0], -lo_lps[1], lo_lps[2]]
    return A


def write_label_map(
    meshes: list[tuple[object, int]],
    path: Path,
    voxel: float = 0.8,
    style: str = "ras",
    ct_path: Path | None = None,
    with_affine: bool = True,
) -> np.ndarray:
    """Voxelise meshes (LPS) into a label map as a segmentation tool writes one; optionally a
    matching CT (bone 700 HU, soft tissue -50 HU). Returns the affine."""
    import nibabel as nib

    allv = np.vstack([np.asarray(m.vertices) for m, _ in meshes])
    lo, hi = allv.min(axis=0) - 5.0, allv.max(axis=0) + 5.0
    n = np.ceil((hi - lo) / voxel).astype(int)
    A = voxel_affine(lo, hi, voxel, style)
    ijk = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    lps = (ijk @ A[:3, :3].T + A[:3, 3]) * np.array([-1.0, -1.0, 1.0])
    labels = np.zeros(len(ijk), np.int16)
    for mesh, value in meshes:
        occ = raycasting_scene(mesh).compute_occupancy(
            o3d.core.Tensor(lps.astype(np.float32)), nsamples=3
        )
        labels[occ.numpy() > 0.5] = value
    if with_affine:
        img = nib.Nifti1Image(labels.reshape(n), A)
        img.header.set_qform(A, 1)
    else:  # as some converters write: voxel sizes only, no position in the patient
        img = nib.Nifti1Image(labels.reshape(n), None)
        img.header.set_zooms((voxel, voxel, voxel))
    nib.save(img, str(path))
    if ct_path is not None:
        hu = np.where(labels > 0, 700.0, -50.0).reshape(n).astype(np.float32)
        nib.save(nib.Nifti1Image(hu, A), str(ct_path))
    return A
