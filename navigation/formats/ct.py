"""A CT wherever a command takes one (``--ct``): a NIfTI file (:mod:`.nifti`) or a DICOM
series' folder (:mod:`.dicom`), read into the same voxels (I, J, K, HU) and affine (voxel
indices -> RAS mm); the product's ``ct`` frame is that world in LPS."""

from __future__ import annotations

from pathlib import Path

import numpy as np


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
