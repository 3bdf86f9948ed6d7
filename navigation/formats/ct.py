"""A CT wherever a command takes one (``--ct``): a NIfTI file (:mod:`.nifti`) or a DICOM
series' folder (:mod:`.dicom`), read into the same voxels (I, J, K, HU) and affine (voxel
indices -> RAS mm); the product's ``ct`` frame is that world in LPS."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from navigation.tolerances import TOL


def read_ct(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The CT's voxels and its affine (4, 4, voxel -> RAS mm): a folder is read as a DICOM
    series, a file as NIfTI.

    Raises
    ------
    InputError
        What :func:`.nifti.read_nifti` or :func:`.dicom.read_dicom_series` refuses.
    """
    from navigation.formats.dicom import is_dicom_series, read_dicom_series
    from navigation.formats.nifti import read_nifti

    return read_dicom_series(path) if is_dicom_series(path) else read_nifti(path)


def ct_patient(path: str | Path) -> str | None:
    """The patient the CT declares it is of (a DICOM series' ``PatientID``), or None (a NIfTI
    holds no patient; a series whose ID is empty)."""
    from navigation.formats.dicom import is_dicom_series, series_patient

    return series_patient(path) if is_dicom_series(path) else None


def check_ct_finite(hu: np.ndarray, source: str) -> None:
    """Refuse a volume with a voxel that is not a number (NaN, infinite): no comparison with a
    threshold refuses it, and every ray through it renders NaN."""
    bad = int(np.count_nonzero(~np.isfinite(hu))) if hu.dtype.kind == "f" else 0
    if bad:
        raise InputError(
            source, "values", "a CT in HU (finite numbers)", f"{bad} of {hu.size} NaN or inf"
        )


def check_ct_hu(hu: np.ndarray, source: str) -> None:
    """Refuse a volume that is not a CT in HU (a label map, a CT stored without its slope, a
    constant volume): it must hold air below ``TOL.ct_air_hu`` and bone above
    ``TOL.ct_bone_hu``, and only finite values (:func:`check_ct_finite`)."""
    check_ct_finite(hu, source)
    lo, hi = float(hu.min()), float(hu.max())
    if hi < TOL.ct_bone_hu or lo > TOL.ct_air_hu:
        raise InputError(
            source,
            "values",
            f"a CT in HU (air below {TOL.ct_air_hu:g}, bone above {TOL.ct_bone_hu:g})",
            f"every voxel {lo:g} (a constant volume)"
            if lo == hi
            else f"values {lo:g}..{hi:g} (a label map?)",
        )
