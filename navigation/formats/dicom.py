"""DICOM CT series (a folder of CT Image Storage slices, pydicom): read into the voxels and the
affine NIfTI's reader gives (voxel indices -> RAS mm), so every command that takes a CT takes
either; and written, one file a slice, as a scanner writes an axial series.

Reading (DICOM PS3.3 C.7.6.2, the image plane): the slices of one series
(``SeriesInstanceUID``) share ``ImageOrientationPatient`` (the row and column directions,
LPS), are ordered along its normal ``n = row x column`` by ``ImagePositionPatient . n``, and
must be evenly spaced along ``n`` with no in-plane drift (a gantry tilt shears the volume) and
no gap (a missing slice); each slice's stored values are taken to HU by its own
``RescaleSlope`` and ``RescaleIntercept``. The volume's voxel (i, j, k) is column i, row j of
the k-th slice along ``n``; its position in the patient (LPS) is
``IPP_0 + i dc row + j dr column + k ds n``, and the affine returned is that in RAS
(``diag(-1, -1, 1)``), as :func:`navigation.formats.nifti.read_nifti` returns a NIfTI's.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from common.errors import InputError
from navigation.tolerances import TOL

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0])
_GEOMETRY = ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns")
_SKIPPED = ("DICOMDIR",)


def is_dicom_series(path: str | Path) -> bool:
    """True when ``path`` names a folder (a DICOM series is read from its folder)."""
    return Path(path).is_dir()


def read_dicom_series(folder: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The voxels (I, J, K) in HU and the affine (4, 4) from voxel indices to RAS world mm of
    the CT series in ``folder``.

    The values are int16 or int32 when every slice's slope and intercept are whole numbers (as
    NIfTI's reader gives a slope-1 CT), float32 otherwise.

    Raises
    ------
    InputError
        A file that is not DICOM, not CT, or lacks its image plane; two series or two
        patients' IDs; a multi-frame file; slices of different orientation or size; fewer than
        two slices; two at one position; uneven spacing or a missing slice; a gantry tilt.
    """
    slices = _read_headers(Path(folder))
    geometry = _check_plane(folder, slices)
    order, spacing = _slice_order(folder, slices, geometry["normal"])
    slices = [slices[k] for k in order]
    volume = _voxels(slices)
    A = np.eye(4)
    A[:3, 0] = geometry["row"] * geometry["dc"]
    A[:3, 1] = geometry["column"] * geometry["dr"]
    A[:3, 2] = geometry["normal"] * spacing
    A[:3, 3] = np.array(slices[0][1].ImagePositionPatient, float)
    A[:3, :] = RAS_FROM_LPS @ A[:3, :]
    return volume, A


def series_patient(folder: str | Path) -> str | None:
    """The ``PatientID`` every slice of the series declares, or None if empty (refused by
    :func:`_read_headers` when the slices disagree: two patients' slices in one folder)."""
    slices = _read_headers(Path(folder))
    patient = str(slices[0][1].get("PatientID", "")).strip()
    return patient or None


def _read_headers(folder: Path) -> list[tuple[Path, object]]:
    """Every slice's header (pixels deferred), checked for one CT series."""
    import pydicom

    if not folder.is_dir():
        raise InputError(str(folder), "folder", "a folder of DICOM CT slices", "no such folder")
    files = sorted(f for f in folder.iterdir() if f.is_file() and not f.name.startswith("."))
    files = [f for f in files if f.name.upper() not in _SKIPPED]
    if not files:
        raise InputError(str(folder), "files", "a folder of DICOM CT slices", "no files")
    slices = []
    for path in files:
        try:
            ds = pydicom.dcmread(path, defer_size="64 KB")
        except Exception as exc:  # pydicom raises several types on foreign files
            raise InputError(str(path), "file", "a DICOM file", type(exc).__name__) from None
        if ds.get("Modality") != "CT":
            raise InputError(str(path), "Modality", "CT", str(ds.get("Modality")))
        missing = [name for name in _GEOMETRY if name not in ds]
        if missing:
            raise InputError(str(path), missing[0], "the image plane of a CT slice", "missing")
        if int(ds.get("NumberOfFrames", 1) or 1) != 1:
            raise InputError(
                str(path), "NumberOfFrames", "one slice a file", str(ds.NumberOfFrames)
            )
        slices.append((path, ds))
    _one_value(
        slices, "SeriesInstanceUID", folder, "the slices of one series", "series",
        lambda s: s[-12:] or "none",
    )  # fmt: skip
    if len(slices) < 2:
        raise InputError(str(folder), "slices", "a series of two or more slices", "one")
    _one_value(slices, "PatientID", folder, "the slices of one patient", "IDs", repr)
    return slices


def _one_value(slices: list, key: str, folder, expected: str, noun: str, show) -> None:
    """Refuse slices that declare different values for ``key`` (missing: empty): the message
    counts them (``noun``) and shows three (``show``: value -> text)."""
    values = sorted({str(ds.get(key, "")).strip() for _, ds in slices})
    if len(values) != 1:
        shown = ", ".join(show(v) for v in values[:3])
        raise InputError(str(folder), key, expected, f"{len(values)} {noun} ({shown})")


def _check_plane(folder, slices) -> dict:
    """The series' shared orientation, normal and in-plane spacing, every slice alike."""
    _, first = slices[0]
    iop = np.array(first.ImageOrientationPatient, float)
    row, column = iop[:3], iop[3:]
    if (
        iop.shape != (6,)
        or abs(np.linalg.norm(row) - 1) > 1e-3
        or abs(np.linalg.norm(column) - 1) > 1e-3
        or abs(row @ column) > 1e-3
    ):
        raise InputError(
            str(slices[0][0]),
            "ImageOrientationPatient",
            "two orthogonal unit vectors",
            str(np.round(iop, 4).tolist()),
        )
    dr, dc = (float(v) for v in first.PixelSpacing)
    for path, ds in slices[1:]:
        same = (
            np.allclose(np.array(ds.ImageOrientationPatient, float), iop, atol=1e-4)
            and np.allclose(np.array(ds.PixelSpacing, float), [dr, dc], atol=1e-4)
            and (ds.Rows, ds.Columns) == (first.Rows, first.Columns)
        )
        if not same:
            raise InputError(
                str(path),
                "ImageOrientationPatient/PixelSpacing/Rows/Columns",
                f"the series' plane ({first.Rows} x {first.Columns} of {dr:g} x {dc:g} mm)",
                "a slice of another plane",
            )
    if dr <= 0 or dc <= 0:
        raise InputError(str(folder), "PixelSpacing", "positive spacings (mm)", f"{dr}, {dc}")
    normal = np.cross(row, column)
    return {
        "row": row,
        "column": column,
        "normal": normal / np.linalg.norm(normal),
        "dr": dr,
        "dc": dc,
    }


def _slice_order(folder, slices, normal: np.ndarray) -> tuple[np.ndarray, float]:
    """The slices' order along ``normal`` and their spacing (mm), refusing two at one position,
    a gap (a missing slice), uneven spacing and a gantry tilt (in-plane drift)."""
    ipp = np.array([np.array(ds.ImagePositionPatient, float) for _, ds in slices])
    along = ipp @ normal
    order = np.argsort(along, kind="stable")
    ipp, along = ipp[order], along[order]
    steps = np.diff(along)
    if np.any(steps < TOL.dicom_position_mm):
        k = int(np.argmin(steps))
        raise InputError(
            str(folder),
            "ImagePositionPatient",
            "one slice at each position",
            f"two at {along[k]:.2f} mm along the normal ({slices[order[k]][0].name}, "
            f"{slices[order[k + 1]][0].name})",
        )
    spacing = float(np.median(steps))
    gaps = np.flatnonzero(steps > 1.5 * spacing)
    if gaps.size:
        k = int(gaps[0])
        raise InputError(
            str(folder),
            "slices",
            f"evenly spaced slices ({spacing:g} mm apart)",
            f"a gap of {steps[k]:.2f} mm between {along[k]:.2f} and {along[k + 1]:.2f} mm along "
            f"the normal (about {round(steps[k] / spacing) - 1} slice(s) missing)",
        )
    spacing = float((along[-1] - along[0]) / (len(along) - 1))
    uneven = float(np.max(np.abs(along - along[0] - spacing * np.arange(len(along)))))
    if uneven > TOL.dicom_position_mm:
        raise InputError(
            str(folder),
            "ImagePositionPatient",
            f"evenly spaced slices (within {TOL.dicom_position_mm:g} mm)",
            f"a slice {uneven:.3f} mm off even spacing of {spacing:.3f} mm",
        )
    drift = ipp - ipp[0] - np.outer(along - along[0], normal)
    shear = float(np.max(np.linalg.norm(drift, axis=1)))
    if shear > TOL.dicom_position_mm:
        tilt = np.degrees(np.arctan2(shear, along[-1] - along[0]))
        raise InputError(
            str(folder),
            "ImagePositionPatient",
            "slices stacked along the normal of ImageOrientationPatient (no gantry tilt)",
            f"the slices drift {shear:.2f} mm in plane ({tilt:.1f} deg gantry tilt); resample it",
        )
    return order, spacing


def _voxels(slices) -> np.ndarray:
    """The slices' values in HU, (columns, rows, slices)."""
    whole = True
    planes = []
    for path, ds in slices:
        try:
            stored = ds.pixel_array
        except Exception as exc:  # no handler for its transfer syntax, truncated pixel data
            raise InputError(
                str(path),
                "PixelData",
                "pixels pydicom decodes (uncompressed or a supported syntax)",
                f"{type(exc).__name__} ({ds.file_meta.get('TransferSyntaxUID', '?')})",
            ) from None
        slope = float(ds.get("RescaleSlope", 1.0))
        intercept = float(ds.get("RescaleIntercept", 0.0))
        whole &= slope.is_integer() and intercept.is_integer()
        planes.append(stored.astype(np.float64) * slope + intercept)
    volume = np.stack(planes, axis=-1).transpose(1, 0, 2)
    if not whole:
        return volume.astype(np.float32)
    lo, hi = volume.min(), volume.max()
    small = np.iinfo(np.int16).min <= lo and hi <= np.iinfo(np.int16).max
    return volume.astype(np.int16 if small else np.int32)


def write_dicom_series(
    hu: np.ndarray,
    affine: np.ndarray,
    folder: str | Path,
    patient_id: str = "PHANTOM",
    patient_name: str = "Phantom^Pig spine",
    description: str = "spine-nav phantom CT",
) -> list[Path]:
    """Write a CT (HU, whole numbers, (I, J, K)) with its affine (voxel -> RAS mm, orthogonal
    voxel axes) as an axial DICOM series: one CT Image Storage file a slice (k), explicit VR
    little endian, stored unsigned with ``RescaleIntercept`` below the lowest value, as
    scanners store HU. UIDs derive from the content (the same CT gives the same files).

    Returns the files written, in slice order.
    """
    import pydicom
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    hu = np.asarray(hu)
    if hu.ndim != 3 or not np.all(np.isfinite(hu)) or not np.array_equal(hu, np.rint(hu)):
        raise ValueError("a 3D CT of whole HU values")
    M = RAS_FROM_LPS @ np.asarray(affine, float)[:3, :]
    steps = np.linalg.norm(M[:, :3], axis=0)
    axes = M[:, :3] / steps
    if not np.allclose(axes.T @ axes, np.eye(3), atol=1e-6):
        raise ValueError("an affine with orthogonal voxel axes")
    intercept = min(-1024, int(np.floor(hu.min())))
    stored = (hu - intercept).astype(np.int64)
    if stored.max() > 65535:
        raise ValueError("HU within 65535 of the lowest value")
    bits = max(12, int(stored.max()).bit_length())
    digest = hashlib.sha256(np.ascontiguousarray(hu).tobytes() + M.tobytes()).hexdigest()
    study, series, frame = (generate_uid(entropy_srcs=[digest, s]) for s in "SRF")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for k in range(hu.shape[2]):
        position = M[:, 3] + k * M[:, 2]
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CT_IMAGE_STORAGE
        meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=[digest, "I", str(k)])
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        path = folder / f"CT{k + 1:06d}.dcm"
        ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
        _patient_study_series(ds, (patient_name, patient_id), description, (study, series, frame))
        ds.SOPClassUID = CT_IMAGE_STORAGE
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.InstanceNumber = k + 1
        _image_plane(ds, position, axes, steps, hu.shape)
        _image_pixels(ds, bits, intercept)
        ds.PixelData = np.ascontiguousarray(stored[:, :, k].T).astype("<u2").tobytes()
        pydicom.dcmwrite(path, ds, enforce_file_format=True)
        written.append(path)
    return written


def _image_plane(ds, position: np.ndarray, axes: np.ndarray, steps: np.ndarray, shape) -> None:
    """The image plane module: the slice's place (LPS mm), its row and column directions
    (``axes``' first two columns) and spacings (``steps``: i, j, k)."""
    ds.ImagePositionPatient = [f"{v:.6f}" for v in position]
    ds.ImageOrientationPatient = [f"{v:.8f}" for v in (*axes[:, 0], *axes[:, 1])]
    ds.PixelSpacing = [f"{steps[1]:.6f}", f"{steps[0]:.6f}"]  # row spacing, column spacing
    ds.SliceThickness = f"{steps[2]:.6f}"
    ds.SliceLocation = f"{position @ np.cross(axes[:, 0], axes[:, 1]):.6f}"
    ds.Rows, ds.Columns = int(shape[1]), int(shape[0])


def _image_pixels(ds, bits: int, intercept: int) -> None:
    """The image pixel module and the CT image's rescale: unsigned, ``bits`` stored."""
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, bits, bits - 1
    ds.PixelRepresentation = 0
    ds.RescaleIntercept, ds.RescaleSlope, ds.RescaleType = str(intercept), "1", "HU"
    ds.WindowCenter, ds.WindowWidth = "400", "2000"


def _patient_study_series(ds, patient: tuple, description: str, uids: tuple) -> None:
    """The patient, study, series, frame-of-reference and equipment modules' attributes."""
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
    ds.PatientName, ds.PatientID = patient
    ds.PatientBirthDate, ds.PatientSex = "", "O"
    ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = uids
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = "20260101"
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = "120000"
    ds.ReferringPhysicianName, ds.StudyID, ds.AccessionNumber = "", "1", ""
    ds.Modality, ds.SeriesNumber, ds.AcquisitionNumber = "CT", 1, 1
    ds.SeriesDescription, ds.BodyPartExamined = description, "LSPINE"  # unpaired: no laterality
    ds.PatientPosition = "HFP"  # head first, prone: the phantom lies as a patient for the screws
    ds.PositionReferenceIndicator = ""
    ds.Manufacturer, ds.ManufacturerModelName = "spine-nav", "phantom CT"
    ds.KVP = "120"
