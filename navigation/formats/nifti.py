"""NIfTI volumes (``.nii``, ``.nii.gz``, nibabel): CT images and label maps, with the affine
from voxel indices to world coordinates in RAS (NIfTI's convention, whatever the voxel axes'
order); :mod:`navigation.planning.labelmap` takes them to the product's LPS."""

from __future__ import annotations

import gzip
import zlib
from pathlib import Path

import numpy as np

from common.errors import InputError


def read_nifti(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The voxels (I, J, K) and the affine (4, 4) from voxel indices to RAS world mm.

    Raises
    ------
    InputError
        Not a readable NIfTI file, a header declaring more voxels than the file holds (refused
        from the header, before any allocation), not a 3D volume, no world coordinates (sform
        and qform codes both 0), a singular affine.
    """
    import nibabel as nib

    path = Path(path)
    if not path.is_file():
        raise InputError(
            str(path), "file", "a readable NIfTI file (.nii or .nii.gz)", "no such file"
        )
    if path.stat().st_size == 0:
        raise InputError(str(path), "file", "a NIfTI file (.nii or .nii.gz)", "an empty file")
    try:
        img = nib.load(str(path))
    except Exception as exc:  # nibabel raises many types on corrupt or foreign files
        raise InputError(
            str(path),
            "file",
            "a readable NIfTI file (.nii or .nii.gz)",
            f"no NIfTI header ({type(exc).__name__}: cut short, or another format)",
        ) from None
    img = _checked_size(path, img)  # before nibabel allocates what the header declares
    try:
        data = np.asanyarray(img.dataobj)
    except Exception as exc:
        raise InputError(
            str(path), "file", "a readable NIfTI file (.nii or .nii.gz)", type(exc).__name__
        ) from None
    data = np.squeeze(data)
    if data.ndim != 3:
        raise InputError(str(path), "dimensions", "a 3D volume", f"shape {data.shape}")
    header = img.header
    codes = (int(header["sform_code"]), int(header["qform_code"]))
    if codes == (0, 0):
        raise InputError(
            str(path),
            "affine",
            "a NIfTI with its world coordinates (sform_code or qform_code > 0)",
            "no affine (both codes 0): the voxels' position in the patient is unknown",
        )
    affine = np.asarray(img.affine, float)
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise InputError(str(path), "affine", "an invertible affine", "a singular one")
    return data, affine


def _checked_size(path: Path, img):
    """The image, refused when its header declares more voxel bytes than its file holds (a
    truncated file, or a corrupt or hostile header: nibabel would allocate the declared volume
    first). A gzipped file is decompressed once, in chunks, only as far as the header needs
    (what it holds, never more than declared), and the image returned is read from those bytes
    (nibabel's own reader would decompress it a second time)."""
    header = img.header
    declared = int(np.prod(header.get_data_shape(), dtype=np.int64))
    declared *= header.get_data_dtype().itemsize
    # The voxels' offset as nibabel reads them (a header may say 0 where a single file's
    # voxels follow its 352-byte header and extensions).
    offset = max(int(header.get_data_offset()), int(getattr(img.dataobj, "offset", 0)))
    need = offset + declared
    image = Path(img.file_map["image"].filename)
    raw, cut = None, False
    if image.suffix == ".gz":
        chunks, have = [], 0
        try:
            with gzip.open(image, "rb") as f:
                while have < need and (chunk := f.read(min(1 << 22, need - have))):
                    chunks.append(chunk)
                    have += len(chunk)
        except (OSError, EOFError, zlib.error):
            cut = True  # a truncated stream: what was read is what it holds
        raw = b"".join(chunks) if have >= need else None
    else:
        have = image.stat().st_size
    if have < need:
        raise InputError(
            str(path),
            "dim",
            f"a file holding the voxels its header declares ({need:,} bytes)",
            "a gzip stream cut short (a truncated file)"
            if cut
            else f"{have:,} bytes (truncated, or a corrupt header)",
        )
    return img if raw is None else type(img).from_bytes(raw)
