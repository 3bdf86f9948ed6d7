"""Issue 35 item 6, end to end: ``phantom --ct --dicom`` writes the CT as a series, and every
command that takes ``--ct`` gives the same plan, shots, registration and post-operative check
from the series as from the NIfTI."""

from __future__ import annotations

import json

import numpy as np
import pydicom
import pytest

from navigation.formats.carm import read_shot, write_shot
from navigation.formats.ct import read_ct
from navigation.formats.plan import load_plan
from navigation.formats.registration import read_registration_file
from navigation.imaging.carm import CArm, attenuation, fluoroscope, render_drr, shot_at
from robot.transforms import invert_transform, make_transform, transform_points
from workflow.cli import main

CTS = ("ct.nii.gz", "ct_dicom")


@pytest.fixture(scope="module")
def scanned(tmp_path_factory):
    """A one-level phantom (L3, seed 2, 1 mm voxels) with its CT as NIfTI and as DICOM."""
    out = tmp_path_factory.mktemp("dicom") / "phantom"
    args = ["phantom", "--out", str(out), "--levels", "L3", "--ct", "--dicom", "--seed", "2"]
    assert main([*args, "--ct-voxel-mm", "1.0"]) == 0
    return out


def test_the_phantoms_series_is_its_nifti(scanned, capsys):
    a, A = read_ct(scanned / "ct.nii.gz")
    b, B = read_ct(scanned / "ct_dicom")
    assert a.dtype == b.dtype and np.array_equal(a, b)
    np.testing.assert_allclose(B, A, atol=1e-5)  # mm: NIfTI keeps its affine in float32
    files = sorted((scanned / "ct_dicom").iterdir())
    assert len(files) == a.shape[2]
    ds = pydicom.dcmread(files[0])
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.2" and ds.Modality == "CT"
    assert ds.file_meta.TransferSyntaxUID == pydicom.uid.ExplicitVRLittleEndian
    assert main(["check", str(scanned)]) == 0, capsys.readouterr()


def test_plan_and_shots_are_the_same_from_either(scanned, tmp_path, capsys):
    plans, shots = {}, {}
    for ct in CTS:
        out = tmp_path / f"plan_{ct}.json"
        args = ["plan", "--seg", str(scanned / "labels.nii.gz"), "--levels", "L3", "--auto"]
        assert main([*args, "--ct", str(scanned / ct), "--out", str(out)]) == 0
        plans[ct] = json.loads(out.read_text())
        shot = tmp_path / f"ap_{ct}.png"
        args = ["carm", "--ct", str(scanned / ct), "--screws", str(out), "--view", "ap"]
        assert main([*args, "--pixels", "128", "--out", str(shot)]) == 0
        shots[ct] = read_shot(shot)
    capsys.readouterr()
    a, b = (plans[ct]["trajectories"] for ct in CTS)
    assert len(a) == len(b) == 2
    for ta, tb in zip(a, b, strict=True):
        for key in ("entry_mm", "target_mm"):
            np.testing.assert_allclose(ta[key], tb[key], atol=1e-6)  # mm
        assert ta["info"]["wall_hu_mean"] == pytest.approx(tb["info"]["wall_hu_mean"], abs=1e-3)
    (La, ga), (Lb, gb) = (shots[ct] for ct in CTS)
    # The isocentre (the bone's centre) differs by the NIfTI affine's float32 rounding, 1e-8.
    np.testing.assert_allclose(gb["P"], ga["P"], rtol=1e-7)
    np.testing.assert_allclose(Lb, La, atol=1e-4)  # line integral, of ~5 through the spine


@pytest.mark.slow  # two 2D/3D registrations
def test_registration_is_the_same_from_either(scanned, tmp_path, capsys):
    plan = tmp_path / "plan.json"
    args = ["plan", "--seg", str(scanned / "labels.nii.gz"), "--levels", "L3", "--auto"]
    assert main([*args, "--out", str(plan)]) == 0
    targets = np.array([p for t in load_plan(plan) for p in (t.entry_ct, t.tip_ct)])
    truth = json.loads((scanned / "truth.json").read_text())
    T_ct_ref = np.array(truth["ref"]["T_ct_ref"])
    hu, affine = read_ct(scanned / "ct.nii.gz")
    rng = np.random.default_rng(5)
    shots = []
    for view in ("ap", "lateral"):
        s = shot_at(CArm(pixels=128), view, targets.mean(axis=0))  # small: two registrations
        L = fluoroscope(render_drr(attenuation(hu), affine, s, pixels=128), 20000, rng)
        source_ref = transform_points(invert_transform(T_ct_ref), s.source_ct[None])[0]
        png = tmp_path / f"{view}.png"
        window = (float(L.min()), float(L.max()))
        write_shot(png, L, s.P @ T_ct_ref, source_ref, view, 1000.0, 300.0 / 128, window, "ref")
        shots.append(str(png))
    T_ref_ct = invert_transform(T_ct_ref)
    init = tmp_path / "init.json"
    start = T_ref_ct @ make_transform(np.eye(3), [4.0, -3.0, 2.0])
    init.write_text(json.dumps({"format": "registration/1", "T_moving_fixed": start.tolist()}))
    found = {}
    for ct in CTS:
        out = tmp_path / f"reg_{ct}.json"
        args = ["register", "--ct", str(scanned / ct), "--fluoro", *shots, "--init", str(init)]
        assert main([*args, "--targets", str(plan), "--out", str(out)]) == 0, capsys.readouterr()
        found[ct] = read_registration_file(out)[0]
    a, b = (transform_points(found[ct], targets) for ct in CTS)
    assert np.abs(a - b).max() < 1e-3  # mm at the pedicles: one CT, two files
    assert np.linalg.norm(a - transform_points(T_ref_ct, targets), axis=1).max() < 1.5  # 2.3 mm px
