"""Issue 35 item 6: a DICOM CT series wherever a NIfTI CT is taken (``--ct FOLDER``), read and
written with pydicom, cross-checked against a writer and a reader that are not ours (SimpleITK's
GDCM, pydicom's own scanner slice ``CT_small.dcm``); and the bad series it refuses."""

from __future__ import annotations

import shutil
from pathlib import Path

import nibabel as nib
import numpy as np
import pydicom
import pytest
import SimpleITK as sitk  # noqa: N813 (the name its documentation uses)
from pydicom.data import get_testdata_file
from scipy.spatial.transform import Rotation

from common.errors import InputError
from navigation.formats.ct import read_ct
from navigation.formats.dicom import read_dicom_series, write_dicom_series
from phantoms.volumes import voxel_affine
from workflow.cli import main

LPS = np.array([-1.0, -1.0, 1.0])


def _lps(affine: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    return (np.asarray(ijk, float) @ affine[:3, :3].T + affine[:3, 3]) * LPS


def _oblique_affine(seed: int, spacing=(0.7, 0.9, 1.25)) -> np.ndarray:
    """A voxel -> RAS affine with turned, anisotropic voxel axes (right-handed)."""
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.4).as_matrix()
    A = np.eye(4)
    A[:3, :3] = np.diag(LPS) @ R @ np.diag(spacing)
    A[:3, 3] = rng.uniform(-100, 100, 3)
    return A


def _phantom_like(shape=(30, 20, 9), seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hu = rng.integers(-1024, 3071, size=shape).astype(np.int16)
    hu[5:10, 5:10, :] = 1500
    return hu


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_series_written_reads_back_voxel_for_voxel(tmp_path, seed):
    hu, A = _phantom_like(seed=seed), _oblique_affine(seed)
    files = write_dicom_series(hu, A, tmp_path / "s")
    assert len(files) == hu.shape[2]
    back, B = read_dicom_series(tmp_path / "s")
    assert back.dtype == np.int16 and np.array_equal(back, hu)
    ijk = np.array([[0, 0, 0], [29, 19, 8], [3, 7, 4]])
    np.testing.assert_allclose(_lps(B, ijk), _lps(A, ijk), atol=1e-4)  # mm, the DS digits


def test_slices_written_against_the_normal_are_put_in_order(tmp_path):
    """Voxel k running against the orientation's normal: the series is the same CT, read
    back with k along the normal (every voxel at its place in the patient)."""
    hu = _phantom_like()
    A = voxel_affine(np.zeros(3), np.ones(3), 0.8, "lps")
    A[:3, 2] *= -1.0  # k toward inferior
    write_dicom_series(hu, A, tmp_path / "s")
    back, B = read_dicom_series(tmp_path / "s")
    assert np.array_equal(back, hu[:, :, ::-1])
    ijk = np.array([[1, 2, 0], [4, 5, 8]])
    np.testing.assert_allclose(
        _lps(B, ijk), _lps(A, ijk * [1, 1, -1] + [0, 0, hu.shape[2] - 1]), atol=1e-4
    )


def _sitk_series(folder: Path, hu_zyx: np.ndarray, A_ras: np.ndarray, slope=0.5) -> sitk.Image:
    """A CT series written by SimpleITK's GDCM (its documented slice-by-slice recipe), values
    stored with ``slope`` and intercept -1024."""
    img = sitk.GetImageFromArray(hu_zyx.astype(np.float32))
    M = np.diag(LPS) @ A_ras[:3, :3]
    spacing = np.linalg.norm(M, axis=0)
    img.SetSpacing(spacing.tolist())
    img.SetDirection((M / spacing).flatten().tolist())
    img.SetOrigin((A_ras[:3, 3] * LPS).tolist())
    d = img.GetDirection()
    tags = [
        ("0008|0060", "CT"),
        ("0020|000d", "1.2.826.0.1.3680043.2.1125.1.1"),
        ("0020|000e", "1.2.826.0.1.3680043.2.1125.1.2"),
        ("0020|0037", "\\".join(str(v) for v in (d[0], d[3], d[6], d[1], d[4], d[7]))),
        ("0028|1053", str(slope)),
        ("0028|1052", "-1024"),
        ("0028|0100", "16"),
        ("0028|0101", "16"),
        ("0028|0102", "15"),
        ("0028|0103", "1"),
    ]
    folder.mkdir()
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(img.GetDepth()):
        s = img[:, :, k]
        for tag, value in tags:
            s.SetMetaData(tag, value)
        s.SetMetaData(
            "0020|0032", "\\".join(map(str, img.TransformIndexToPhysicalPoint((0, 0, k))))
        )
        s.SetMetaData("0020|0013", str(k + 1))
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        writer.Execute(s)
    return img


def test_a_series_simpleitk_wrote_is_read_where_simpleitk_puts_it(tmp_path):
    """Another writer (GDCM, implicit VR, signed, slope 0.5): every voxel's value and place."""
    rng = np.random.default_rng(4)
    hu_zyx = rng.integers(-2000, 4000, size=(7, 20, 30)) * 0.5
    img = _sitk_series(tmp_path / "s", hu_zyx, _oblique_affine(3))
    assert pydicom.dcmread(tmp_path / "s" / "slice003.dcm").RescaleSlope == 0.5
    hu, A = read_ct(tmp_path / "s")
    assert hu.dtype == np.float32
    np.testing.assert_array_equal(hu, hu_zyx.transpose(2, 1, 0))
    ijk = np.array([[0, 0, 0], [29, 19, 6], [3, 5, 2.5]])
    ref = np.array([img.TransformContinuousIndexToPhysicalPoint(p.tolist()) for p in ijk])
    np.testing.assert_allclose(_lps(A, ijk), ref, atol=1e-6)  # mm


def test_simpleitk_reads_our_series_as_we_wrote_it(tmp_path):
    """Our writer's files through another reader (ITK's GDCM series reader)."""
    hu, A = _phantom_like(seed=5), _oblique_affine(5)
    write_dicom_series(hu, A, tmp_path / "s")
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(tmp_path / "s")))
    img = reader.Execute()
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img).transpose(2, 1, 0), hu)
    ijk = np.array([[0, 0, 0], [29, 19, 8]])
    ref = np.array([img.TransformIndexToPhysicalPoint(p) for p in ijk.tolist()])
    np.testing.assert_allclose(ref, _lps(A, ijk), atol=1e-4)


def test_a_scanners_slice_is_taken_to_hu_by_its_rescale(tmp_path):
    """pydicom's CT_small.dcm (a scanner's CT slice, stored with intercept -1024), restacked
    as three slices at its slice spacing: HU and geometry from its own header."""
    original = pydicom.dcmread(get_testdata_file("CT_small.dcm"))
    folder = tmp_path / "s"
    folder.mkdir()
    ipp = np.array(original.ImagePositionPatient, float)
    for k in range(3):
        ds = pydicom.dcmread(get_testdata_file("CT_small.dcm"))
        ds.ImagePositionPatient = (ipp + [0, 0, 5.0 * k]).tolist()
        ds.SOPInstanceUID = pydicom.uid.generate_uid(entropy_srcs=["ct_small", str(k)])
        ds.save_as(folder / f"{k}.dcm")
    hu, A = read_ct(folder)
    stored = original.pixel_array
    assert hu.shape == (stored.shape[1], stored.shape[0], 3)
    np.testing.assert_array_equal(hu[:, :, 1], stored.T.astype(np.int32) - 1024)
    np.testing.assert_allclose(A[:3, 3] * LPS, ipp, atol=1e-6)
    dr, dc = (float(v) for v in original.PixelSpacing)
    np.testing.assert_allclose(np.abs(np.diag(A[:3, :3])), [dc, dr, 5.0], atol=1e-9)


# -- bad series: one line, exit 2, nothing written -------------------------------------------


def _series(tmp_path, n=6) -> Path:
    hu = _phantom_like(shape=(16, 12, n))
    A = voxel_affine(np.zeros(3), np.ones(3), 1.0, "lps")
    folder = tmp_path / "series"
    write_dicom_series(hu, A, folder)
    return folder


def _edit(path: Path, **values) -> None:
    ds = pydicom.dcmread(path)
    for name, value in values.items():
        setattr(ds, name, value)
    ds.save_as(path)


def _two_series(folder):
    _edit(folder / "CT000003.dcm", SeriesInstanceUID="1.2.3.4")


def _two_patients(folder):
    """One slice of another patient's (the series otherwise sound): the ID was read from the
    first slice alone."""
    _edit(folder / "CT000005.dcm", PatientID="SOMEONE-ELSE")


def _missing_slice(folder):
    (folder / "CT000004.dcm").unlink()


def _tilt(folder):
    for k, path in enumerate(sorted(folder.iterdir())):
        ipp = pydicom.dcmread(path).ImagePositionPatient
        _edit(path, ImagePositionPatient=[ipp[0], ipp[1] + 0.3 * k, ipp[2]])  # 17 deg


def _uneven(folder):
    ipp = pydicom.dcmread(folder / "CT000003.dcm").ImagePositionPatient
    _edit(folder / "CT000003.dcm", ImagePositionPatient=[ipp[0], ipp[1], ipp[2] + 0.3])


def _duplicate(folder):
    shutil.copy(folder / "CT000002.dcm", folder / "copy.dcm")
    _edit(folder / "copy.dcm", SOPInstanceUID="1.2.3.5")


def _foreign(folder):
    (folder / "notes.txt").write_text("not a slice")


def _not_ct(folder):
    _edit(folder / "CT000001.dcm", Modality="MR")


def _one_slice(folder):
    for path in sorted(folder.iterdir())[1:]:
        path.unlink()


def _turned_slice(folder):
    _edit(folder / "CT000002.dcm", ImageOrientationPatient=[0, 1, 0, 1, 0, 0])


BAD_SERIES = [
    (_two_series, "SeriesInstanceUID: expected the slices of one series, got 2 series"),
    (_missing_slice, "1 slice(s) missing"),
    (_two_patients, "PatientID: expected the slices of one patient, got 2 IDs"),
    (_tilt, "gantry tilt"),
    (_uneven, "off even spacing"),
    (_duplicate, "one slice at each position"),
    (_foreign, "notes.txt: file: expected a DICOM file"),
    (_not_ct, "Modality: expected CT, got MR"),
    (_one_slice, "two or more slices"),
    (_turned_slice, "a slice of another plane"),
]


@pytest.mark.parametrize("spoil, message", BAD_SERIES, ids=lambda v: getattr(v, "__name__", ""))
def test_a_bad_series_is_refused_by_the_reader(tmp_path, spoil, message):
    folder = _series(tmp_path)
    read_dicom_series(folder)  # sound before it is spoilt
    spoil(folder)
    with pytest.raises(InputError, match=None) as refused:
        read_dicom_series(folder)
    assert message in str(refused.value), str(refused.value)


@pytest.mark.parametrize("spoil, message", BAD_SERIES[:4], ids=lambda v: getattr(v, "__name__", ""))
def test_carm_refuses_a_bad_series_and_writes_nothing(tmp_path, capsys, spoil, message):
    folder = _series(tmp_path)
    spoil(folder)
    out = tmp_path / "shot.png"
    assert main(["carm", "--ct", str(folder), "--view", "ap", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_a_nifti_header_declaring_more_than_its_file_is_refused_before_allocating(tmp_path):
    """A header claiming 512 x 512 x 400 int16 (200 MB) over a file of a few kB: refused from
    the header; what Python allocated on the way stays under 20 MB."""
    import tracemalloc

    small = nib.Nifti1Image(np.zeros((8, 8, 8), np.int16), np.eye(4))
    small.header.set_qform(np.eye(4), 1)
    for name in ("big.nii", "big.nii.gz"):
        path = tmp_path / name
        nib.save(small, str(path))
        header = nib.load(str(path)).header.copy()
        header.set_data_shape((512, 512, 400))
        raw = header.binaryblock + b"\0" * 4 + np.zeros(512, np.int16).tobytes()
        if name.endswith(".gz"):
            import gzip

            raw = gzip.compress(raw)
        path.write_bytes(raw)
        tracemalloc.start()
        try:
            with pytest.raises(InputError, match="dim: expected a file holding the voxels"):
                read_ct(path)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 20e6, peak


@pytest.mark.parametrize("fill", [np.nan, 40.0, 1500.0])
def test_a_ct_all_nan_or_constant_gives_no_shot(tmp_path, capsys, fill):
    A = voxel_affine(np.zeros(3), np.ones(3), 1.0, "lps")
    hu = np.full((40, 40, 40), fill, np.float32)
    ct = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(hu, A), str(ct))
    out = tmp_path / "shot.png"
    assert main(["carm", "--ct", str(ct), "--view", "ap", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "NaN" in err if np.isnan(fill) else "a constant volume" in err, err
    assert err.count("\n") == 1 and not out.exists() and not out.with_suffix(".json").exists()


def test_a_ct_with_some_nan_voxels_is_refused(tmp_path, capsys):
    """One NaN voxel in a CT that has air and bone: min and max alone would pass it."""
    hu = _phantom_like(shape=(40, 40, 40)).astype(np.float32)
    hu[20, 20, 20] = np.nan
    ct = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(hu, voxel_affine(np.zeros(3), np.ones(3), 1.0, "lps")), str(ct))
    out = tmp_path / "shot.png"
    assert main(["carm", "--ct", str(ct), "--view", "ap", "--out", str(out)]) == 2
    assert "1 of 64000 NaN or inf" in capsys.readouterr().err
    assert not out.exists()


def test_shots_of_another_patient_are_refused(tmp_path, capsys):
    """A shot of the CT's patient (``carm`` writes the series' PatientID into it) checked
    against a CT of another patient: register and postop refuse it, write nothing."""
    import json

    from navigation.formats.plan import save_plan
    from navigation.screws import Screw, Trajectory

    hu = np.full((60, 60, 60), -1000, np.int16)
    hu[20:40, 20:40, 20:40] = 1200
    A = voxel_affine(np.full(3, -30.0), np.full(3, 29.0), 1.0, "lps")
    write_dicom_series(hu, A, tmp_path / "pig1", patient_id="PIG-1")
    write_dicom_series(hu, A, tmp_path / "pig2", patient_id="PIG-2")
    shots = []
    for view in ("ap", "lateral"):
        shot = tmp_path / f"{view}.png"
        args = ["carm", "--ct", str(tmp_path / "pig1"), "--view", view, "--pixels", "64"]
        assert main([*args, "--out", str(shot)]) == 0
        assert json.loads(shot.with_suffix(".json").read_text())["patient"] == "PIG-1"
        shots.append(str(shot))
    capsys.readouterr()
    plan = tmp_path / "plan.json"
    save_plan(
        [Trajectory("L3 left", np.zeros(3), np.array([0.0, 20.0, 0.0]), Screw(5.0, 20))], plan
    )
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"format": "registration/1", "T_moving_fixed": np.eye(4).tolist()}))
    out = tmp_path / "out.json"
    runs = [
        ["postop", "--plan", str(plan), "--shots", *shots, "--out", str(out)],
        ["register", "--fluoro", *shots, "--init", str(init), "--targets", str(plan)],
    ]
    for run in runs:
        args = [*run, "--ct", str(tmp_path / "pig2")]
        assert main([*args, "--out", str(out)] if run[0] == "register" else args) == 2
        err = capsys.readouterr().err
        assert "patient: expected a shot of the CT's patient (PIG-2), got PIG-1" in err, err
        assert err.count("\n") == 1 and not out.exists()


def test_a_shots_patient_must_be_a_text(tmp_path):
    from navigation.formats.carm import read_shot, write_shot

    png, meta = write_shot(
        tmp_path / "s.png",
        np.ones((16, 16)),
        np.hstack([np.eye(3), [[0], [0], [1]]]),
        np.array([0.0, 0.0, -1.0]),
        "ap",
        1000.0,
        1.0,
        (0.0, 2.0),
        patient="PIG-1",
    )
    assert read_shot(png)[1]["patient"] == "PIG-1"
    import json

    data = json.loads(meta.read_text()) | {"patient": 7}
    meta.write_text(json.dumps(data))
    with pytest.raises(InputError, match="patient: expected the patient's ID"):
        read_shot(png)


def test_dicom_needs_ct_and_outputs_stay_out_of_a_series(tmp_path, capsys):
    """``phantom --dicom`` without ``--ct`` is refused before any work; an output inside the
    series' folder given as ``--ct`` would mix into the series: refused, nothing written."""
    out = tmp_path / "phantom"
    assert main(["phantom", "--out", str(out), "--levels", "L3", "--dicom"]) == 2
    assert "--dicom only with --ct" in capsys.readouterr().err and not out.exists()
    folder = _series(tmp_path)
    before = sorted(p.name for p in folder.iterdir())
    shot = folder / "ap.png"
    assert main(["carm", "--ct", str(folder), "--view", "ap", "--out", str(shot)]) == 2
    err = capsys.readouterr().err
    assert "a file outside the --ct folder" in err and err.count("\n") == 1, err
    assert sorted(p.name for p in folder.iterdir()) == before


def test_a_gzipped_nifti_is_decompressed_once(tmp_path, monkeypatch):
    """The size check reads the stream once and the voxels come from those bytes: the bytes
    decompressed are the file's once (they were twice: the check, then nibabel), and the voxels
    and affine are nibabel's own."""
    import gzip

    hu = _phantom_like(shape=(40, 36, 30)).astype(np.int16)
    A = voxel_affine(np.zeros(3), np.ones(3), 1.0, "lps")
    path = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(hu, A), str(path))
    size = len(gzip.decompress(path.read_bytes()))
    read = []
    original = gzip.GzipFile.read

    def counted(self, *args):
        out = original(self, *args)
        read.append(len(out))
        return out

    monkeypatch.setattr(gzip.GzipFile, "read", counted)
    data, affine = read_ct(path)
    monkeypatch.undo()
    assert size <= sum(read) <= size + 4096  # the voxels once, the header's few kB again
    np.testing.assert_array_equal(data, np.asanyarray(nib.load(str(path)).dataobj))
    np.testing.assert_allclose(affine, nib.load(str(path)).affine)
