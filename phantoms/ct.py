"""The phantom's CT and its segmentation, as a scanner and a segmentation tool write them.

The phantom is a pig spine cast in a gel block on an acrylic base plate, the fiducial beads
on posts beside it (issue 22). Every voxel's value is the volume fraction of each material in
it (partial volume: a linear ramp of the signed distance over one voxel, exact distances near
each surface from open3d), weighted by the material's HU; then the scanner's blur (a Gaussian
point-spread function) and its noise (white, seeded), rounded to int16 and clipped to the
scanner's range. The label map marks each vertebra's voxels (centre inside its outer surface)
with its VerSe number (``navigation.planning.labelmap.LABEL_SCHEMES``: L1-L6 20-25, T13 28); where
two
levels' surfaces overlap (the phantom's articular processes touch), the caudal level's label
wins, as a segmentation gives each voxel one label.

Both are written as NIfTI with the real affine: voxel axes along L, P, S as DICOM converters
write them (``phantoms.volumes.voxel_affine(..., "lps")``), so ``plan --seg labels.nii.gz --ct
ct.nii.gz --levels all`` reads them as it reads a patient's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage

from navigation.planning.labelmap import LABEL_SCHEMES
from navigation.planning.raycast import raycasting_scene
from phantoms.volumes import voxel_affine

HU_RANGE = (-1024, 3071)  # a 12-bit scanner's stored range


@dataclass(frozen=True)
class Scanner:
    """The CT's materials (HU) and the scanner's voxel, blur and noise.

    Attributes
    ----------
    voxel_mm : isotropic voxel (0.5-1.0 mm: a thin-slice spine protocol).
    cortical_hu, cancellous_hu : bone between the outer and inner surfaces, and inside the
        inner (porcine cortical 1000-1500, cancellous 200-400 HU).
    gel_hu, plate_hu, fiducial_hu, air_hu : the gel block (soft tissue, ~40), the acrylic
        plate and posts (PMMA ~120), the fiducial beads (ceramic, ~2500) and air.
    psf_mm : the scanner's point-spread function, Gaussian sigma.
    noise_hu : the image noise, SD (a thin-slice spine protocol: 15-30 HU in soft tissue).
    gel_margin_mm : the gel's extent beyond the vertebrae, laterally and posteriorly.
    """

    voxel_mm: float = 0.8
    cortical_hu: float = 1300.0
    cancellous_hu: float = 300.0
    gel_hu: float = 40.0
    plate_hu: float = 120.0
    fiducial_hu: float = 2500.0
    air_hu: float = -1000.0
    psf_mm: float = 0.4
    noise_hu: float = 20.0
    gel_margin_mm: float = 12.0


@dataclass(frozen=True)
class PhantomCT:
    """The CT (HU, int16), its label map (int16) and the affine (voxel -> RAS mm)."""

    hu: np.ndarray
    labels: np.ndarray
    affine: np.ndarray

    def voxel_centres_lps(self, ijk: np.ndarray) -> np.ndarray:
        """LPS positions (N, 3) of voxel indices (N, 3)."""
        ras = np.asarray(ijk, float) @ self.affine[:3, :3].T + self.affine[:3, 3]
        return ras * np.array([-1.0, -1.0, 1.0])


def _ramp(signed_mm: np.ndarray, voxel: float) -> np.ndarray:
    """Volume fraction inside a surface from the signed distance of the voxel centre
    (negative inside): 1 deep inside, 0 outside, linear across one voxel."""
    return np.clip(0.5 - signed_mm / voxel, 0.0, 1.0)


def _box_fraction(lo_lps: np.ndarray, shape: tuple[int, ...], voxel: float, lo, hi) -> np.ndarray:
    """Volume fraction of each voxel inside an axis-aligned box ``[lo, hi]`` (LPS mm), exact
    per axis for a box (the product of the three 1-D overlaps)."""
    out = np.ones(shape, np.float32)
    for axis in range(3):
        centres = lo_lps[axis] + voxel * np.arange(shape[axis])
        overlap = np.clip(
            np.minimum(centres + voxel / 2, hi[axis]) - np.maximum(centres - voxel / 2, lo[axis]),
            0.0,
            voxel,
        )
        view = [1, 1, 1]
        view[axis] = shape[axis]
        out *= (overlap / voxel).astype(np.float32).reshape(view)
    return out


def _mesh_fraction(
    mesh: trimesh.Trimesh, lo_lps: np.ndarray, shape: tuple[int, ...], voxel: float
) -> tuple[tuple[slice, ...], np.ndarray]:
    """The volume fraction inside a closed mesh over the voxels of its bounding box (padded
    by two voxels): occupancy by ray parity (majority of three rays), exact distances for the
    voxels at the surface. Returns the box (slices into the volume) and the fractions."""
    b = np.asarray(mesh.bounds)
    i0 = np.maximum(np.floor((b[0] - lo_lps) / voxel).astype(int) - 2, 0)
    i1 = np.minimum(np.ceil((b[1] - lo_lps) / voxel).astype(int) + 3, shape)
    box = tuple(slice(int(a), int(z)) for a, z in zip(i0, i1, strict=True))
    axes = [lo_lps[k] + voxel * np.arange(i0[k], i1[k]) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)
    scene = raycasting_scene(mesh)
    inside = scene.compute_occupancy(o3d.core.Tensor(grid), nsamples=3).numpy() > 0.5
    edge = ndimage.binary_dilation(inside) & ~ndimage.binary_erosion(inside)
    frac = inside.astype(np.float32)
    d = scene.compute_distance(o3d.core.Tensor(grid[edge])).numpy()
    frac[edge] = _ramp(np.where(inside[edge], -d, d), voxel)
    return box, frac


def bone_fractions(
    outer: trimesh.Trimesh,
    inner: trimesh.Trimesh,
    lo_lps: np.ndarray,
    shape: tuple[int, ...],
    voxel: float,
) -> tuple[tuple[slice, ...], np.ndarray, np.ndarray]:
    """A vertebra's volume fractions over the voxels of its outer surface's box: ``(box,
    inside the outer surface, inside the inner (cancellous) one)``, the second never above the
    first; the cortex is their difference. An empty box when the vertebra is outside the grid."""
    box_o, f_o = _mesh_fraction(outer, lo_lps, shape, voxel)
    if any(s.stop <= s.start for s in box_o):
        return box_o, f_o, f_o
    box_i, f_i = _mesh_fraction(inner, lo_lps, shape, voxel)
    within = np.zeros_like(f_o)
    sub = tuple(
        slice(bi.start - bo.start, bi.stop - bo.start) for bi, bo in zip(box_i, box_o, strict=True)
    )
    within[sub] = f_i
    return box_o, f_o, np.minimum(within, f_o)


def phantom_ct(
    levels: list[tuple[str, trimesh.Trimesh, trimesh.Trimesh]],
    fiducials: dict[str, np.ndarray],
    plate_top_y_mm: float,
    rng: np.random.Generator,
    scanner: Scanner | None = None,
    fiducial_radius_mm: float = 2.0,
) -> PhantomCT:
    """Scan the phantom.

    Parameters
    ----------
    levels : list of (name, outer, inner)
        Each vertebra's outer (periosteal) and inner (endosteal) surfaces, ct frame (LPS, mm).
    fiducials : dict of name -> (3,) ndarray
        Bead centres, ct (the beads stand on posts from the plate, as in ``_base_plate``).
    plate_top_y_mm : float
        The plate's top face (ct y); the plate is 8 mm thick below it.
    rng : numpy Generator
        The scanner's noise.
    """
    s = scanner or Scanner()
    v = s.voxel_mm
    outers = [o for _, o, _ in levels]
    beads = np.array(list(fiducials.values())) if fiducials else np.zeros((0, 3))
    lo_b = np.min([o.bounds[0] for o in outers], axis=0)
    hi_b = np.max([o.bounds[1] for o in outers], axis=0)
    z_lo = min(lo_b[2], beads[:, 2].min() if len(beads) else lo_b[2]) - 20.0
    z_hi = max(hi_b[2], beads[:, 2].max() if len(beads) else hi_b[2]) + 20.0
    x_half = max(np.abs([lo_b[0], hi_b[0]]).max(), np.abs(beads[:, 0]).max() if len(beads) else 0)
    lo = np.array([-x_half - 15.0, plate_top_y_mm - 18.0, z_lo])
    hi = np.array([x_half + 15.0, hi_b[1] + s.gel_margin_mm + 10.0, z_hi])
    shape = tuple(int(n) for n in np.ceil((hi - lo) / v) + 1)
    # Materials as volume fractions, laid in order: gel, plate, posts, beads, bone.
    gel_lo = [lo_b[0] - s.gel_margin_mm, plate_top_y_mm, lo_b[2] - 5.0]
    gel_hi = [hi_b[0] + s.gel_margin_mm, hi_b[1] + s.gel_margin_mm, hi_b[2] + 5.0]
    plate_z = (z_lo + 10.0, z_hi - 10.0)
    plate = _box_fraction(
        lo, shape, v, [-75.0, plate_top_y_mm - 8.0, plate_z[0]], [75.0, plate_top_y_mm, plate_z[1]]
    )
    gel = _box_fraction(lo, shape, v, gel_lo, gel_hi) * (1.0 - plate)
    hu = np.full(shape, s.air_hu, np.float32)
    hu += gel * (s.gel_hu - s.air_hu) + plate * (s.plate_hu - s.air_hu)
    labels = np.zeros(shape, np.int16)
    axes = [lo[k] + v * np.arange(shape[k]) for k in range(3)]
    for p in beads:  # the post (radius 2.5 mm, from the plate up to the bead) and the bead
        box = tuple(
            slice(
                max(int((p[k] - 6.0 - lo[k]) / v), 0),
                min(int((p[k] + 6.0 - lo[k]) / v) + 2, shape[k]),
            )
            for k in range(3)
        )
        x, y, z = np.meshgrid(*[axes[k][box[k]] for k in range(3)], indexing="ij")
        r_post = np.hypot(x - p[0], z - p[2])
        post = _ramp(r_post - 2.5, v) * ((y > plate_top_y_mm) & (y < p[1])).astype(float)
        bead = _ramp(np.sqrt((x - p[0]) ** 2 + (y - p[1]) ** 2 + (z - p[2]) ** 2) - 2.0, v)
        region = hu[box]
        region += post * (1 - bead) * (s.plate_hu - region)
        region += bead * (s.fiducial_hu - region)
        hu[box] = region
    scheme = LABEL_SCHEMES["verse"]
    for name, outer, inner in levels:
        box_o, f_o, inner_in_outer = bone_fractions(outer, inner, lo, shape, v)
        region = hu[box_o]
        bone = (f_o - inner_in_outer) * s.cortical_hu + inner_in_outer * s.cancellous_hu
        hu[box_o] = region * (1.0 - f_o) + bone
        labels[box_o][f_o >= 0.5] = scheme[name]
    if s.psf_mm > 0:
        hu = ndimage.gaussian_filter(hu, s.psf_mm / v)
    hu += rng.normal(0.0, s.noise_hu, shape).astype(np.float32)
    hu_i16 = np.clip(np.rint(hu), *HU_RANGE).astype(np.int16)
    affine = voxel_affine(lo, lo + v * (np.array(shape) - 1), v, "lps")
    return PhantomCT(hu_i16, labels, affine)


def write_ct(ct: PhantomCT, folder: str | Path) -> list[Path]:
    """Write ``ct.nii.gz`` (HU, int16, slope 1) and ``labels.nii.gz`` (VerSe numbering) into
    ``folder`` (the phantom's output folder, being built)."""
    import nibabel as nib

    folder = Path(folder)
    out = []
    for name, data in (("ct.nii.gz", ct.hu), ("labels.nii.gz", ct.labels)):
        img = nib.Nifti1Image(data, ct.affine)
        img.header.set_qform(ct.affine, 1)  # scanner coordinates
        img.header.set_sform(ct.affine, 1)
        img.header.set_xyzt_units("mm", "sec")
        path = folder / name
        nib.save(img, str(path))
        out.append(path)
    return out
