"""Issue 35: a tracked C-arm calibrated from shots of a bead phantom (``carm-phantom``,
``carm --phantom``, ``carm-calibrate``), checked against OpenCV's own calibration on the same
bead correspondences, and its shots' ``P`` from the calibration and the tracker."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from benchmarks.bench_carm_calibration import opencv_calibration
from common.errors import InputError
from navigation.formats.carm import read_calibration, read_phantom, read_shot
from navigation.imaging.carm import CArm, project
from navigation.imaging.carm_calibration import (
    CalibrationShot,
    calibrate_carm,
    decompose,
    dlt,
    tracked_projection,
)
from navigation.imaging.carm_calibration import _find as find_beads
from navigation.tolerances import TOL
from phantoms.carm_phantom import (
    as_built_carm,
    as_machined,
    bead_phantom,
    nominal_carm,
    phantom_shot,
)
from robot.transforms import invert_transform, make_transform
from workflow.cli import main


def _shots(unit, phantom, rng, n=2, made=None):
    design = nominal_carm().P_marker()
    return [
        CalibrationShot(phantom_shot(unit, made or phantom, rng), design, unit.pixel_mm, f"s{k}")
        for k in range(n)
    ]


@pytest.fixture(scope="module")
def calibrated():
    """An as-built C-arm (seed 7), its phantom as machined, two shots and the calibration."""
    rng = np.random.default_rng(7)
    unit, phantom = as_built_carm(rng), bead_phantom()
    shots = _shots(unit, phantom, rng, made=as_machined(phantom, rng))
    return unit, phantom, shots, calibrate_carm(shots, phantom)


def test_the_calibration_finds_the_c_arm_as_built(calibrated):
    unit, _, _, cal = calibrated
    assert cal.rms_px < 0.15  # noise and the beads' machining alone
    # The beads' 0.05 mm machining, extrapolated from planes 30-180 mm before the detector to
    # the source 1 m away: over seeds 7 and 100-102, SID within 1.6 mm, the principal point
    # 2.4 px, the source 1.6 mm, P at the patient 0.23 px (bench_carm_calibration).
    assert cal.sid_mm == pytest.approx(unit.sid_mm, abs=2.5)  # mm
    assert np.linalg.norm(cal.principal_px - unit.principal_px) < 3.0  # px
    true_source = invert_transform(unit.T_carm_marker)[:3, 3]
    assert np.linalg.norm(cal.source_marker() - true_source) < 2.5  # mm
    # What matters: P at the patient (600 mm from the source, 80 mm about the principal ray).
    T = invert_transform(unit.T_carm_marker)
    grid = np.array([[x, y, 600.0] for x in (-40, 0, 40) for y in (-40, 0, 40)])
    patient = grid @ T[:3, :3].T + T[:3, 3]
    error = project(cal.P_marker(), patient) - project(unit.P_marker(), patient)
    assert np.abs(error).max() < 0.4  # px
    # The design's P is off there by far more: calibration is what makes P right.
    design = project(nominal_carm().P_marker(), patient) - project(unit.P_marker(), patient)
    assert np.abs(design).max() > 3.0  # px


def test_opencv_calibrate_camera_agrees_on_the_same_beads(calibrated):
    """The check that shares no code: OpenCV's calibrateCamera (its own DLT-free start from
    the design's K, its own Levenberg-Marquardt) on the very bead centres calibration used."""
    unit, phantom, shots, cal = calibrated
    found = [find_beads(s, phantom)[0] for s in shots]
    K0, _ = decompose(nominal_carm().P_marker())
    rms, K, rvecs, tvecs = opencv_calibration(found, phantom.centres_marker, K0, unit.pixels)
    assert rms == pytest.approx(cal.rms_px, abs=0.01)
    assert K[0, 0] == pytest.approx(cal.focal_px, rel=1e-4)
    np.testing.assert_allclose(K[:2, 2], cal.principal_px, atol=0.2)  # px
    for rvec, tvec in zip(rvecs, tvecs, strict=True):
        R = cv2.Rodrigues(rvec)[0]
        source = -R.T @ tvec.ravel()
        assert np.linalg.norm(source - cal.source_marker()) < 0.2  # mm
        angle = Rotation.from_matrix(R @ cal.T_carm_marker[:3, :3].T).magnitude()
        assert np.degrees(angle) < 0.02


@settings(max_examples=25, deadline=None)
@given(
    st.floats(1500, 2500),
    st.floats(200, 300),
    st.floats(200, 300),
    st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3),
    st.lists(st.floats(-50, 50), min_size=3, max_size=3),
)
def test_dlt_and_decomposition_round_trip(f, u0, v0, rotvec, t):
    K = np.array([[f, 0, u0], [0, f, v0], [0, 0, 1.0]])
    T = make_transform(Rotation.from_rotvec(rotvec).as_matrix(), np.r_[t[:2], 900.0 + t[2]])
    X = bead_phantom().centres_marker
    # Points in front of the camera: the phantom in the design's C-arm frame, moved by T.
    X = (X - X.mean(axis=0)) * 0.5
    P = K @ T[:3]
    P_hat = dlt(X, project(P, X))
    K_hat, T_hat = decompose(P_hat)
    np.testing.assert_allclose(K_hat, K, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(T_hat, T, atol=1e-6)


def test_a_tracked_shot_takes_p_from_the_calibration_and_the_tracked_poses(calibrated):
    """Exact poses: the calibration's P of the ref frame is the C-arm's to within its
    calibration error; a 1 mm error in the tracked marker moves P's image by about a 1 mm
    shift at the marker."""
    unit, _, _, cal = calibrated
    T_tracker_ref = make_transform(np.eye(3), [0.0, 0.0, 1400.0])
    T_ref_carm = make_transform(Rotation.from_rotvec([0.2, 0.1, -0.3]).as_matrix(), [10, 20, -600])
    T_tracker_marker = T_tracker_ref @ T_ref_carm @ unit.T_carm_marker
    P = tracked_projection(cal, T_tracker_marker, T_tracker_ref)
    truth = unit.P_marker() @ invert_transform(T_tracker_marker) @ T_tracker_ref
    pedicles = (T_ref_carm[:3, :3] @ np.array([[0, 0, 600.0], [30, -20, 620]]).T).T
    pedicles += T_ref_carm[:3, 3]
    assert np.abs(project(P, pedicles) - project(truth, pedicles)).max() < 0.4  # px
    moved = T_tracker_marker @ make_transform(np.eye(3), [1.0, 0.0, 0.0])
    shift = project(tracked_projection(cal, moved, T_tracker_ref), pedicles) - project(P, pedicles)
    assert 0.5 < np.linalg.norm(shift, axis=1).max() * unit.pixel_mm < 3.0  # mm on the detector


def test_shots_of_a_phantom_that_moved_are_refused_on_the_rms():
    rng = np.random.default_rng(11)
    unit, phantom = as_built_carm(rng), bead_phantom()
    moved = bead_phantom()
    moved = type(moved)(moved.centres_marker + [1.5, 0.0, 0.0], moved.diameters_mm, moved.names)
    shots = _shots(unit, phantom, rng, n=1) + _shots(unit, phantom, rng, n=1, made=moved)
    with pytest.raises(InputError, match=r"reprojection RMS of at most 0\.5 px"):
        calibrate_carm(shots, phantom)


def _calibration_files(folder, hidden=()):
    beads = folder / "beads.json"
    assert main(["carm-phantom", "--out", str(beads)]) == 0
    shots = []
    source = beads
    if hidden:  # a phantom with beads covered: its shots lack them
        from navigation.formats.carm import write_phantom

        source = write_phantom(folder / "covered.json", bead_phantom(hidden))
    for k in (1, 2):
        png = folder / f"cal_{k}.png"
        assert main(["carm", "--phantom", str(source), "--seed", str(k), "--out", str(png)]) == 0
        shots.append(str(png))
    return beads, shots


def test_carm_calibrate_from_the_command_line(tmp_path, capsys):
    from phantoms.carm_phantom import simulated_unit

    beads, shots = _calibration_files(tmp_path)
    out = tmp_path / "carm_calibration.json"
    assert (
        main(["carm-calibrate", "--shots", *shots, "--phantom", str(beads), "--out", str(out)]) == 0
    )
    text = capsys.readouterr().out
    assert "reprojection RMS" in text and f"wrote {out}" in text
    cal, unit = read_calibration(out), simulated_unit()
    assert cal.sid_mm == pytest.approx(unit.sid_mm, abs=2.5)
    assert cal.shots == 2 and cal.beads == len(read_phantom(beads).names)
    data = json.loads(out.read_text())
    assert data["rms_bound_px"] == TOL.max_carm_rms_px and data["phantom"] == str(beads)
    _, g = read_shot(shots[0], ("marker",))
    assert g["frame"] == "marker" and g["view"] == "phantom"
    assert main(["check", str(out), str(beads), shots[0].replace(".png", ".json")]) == 0


def test_a_calibration_shot_with_a_bead_hidden_is_refused(tmp_path, capsys):
    beads, shots = _calibration_files(tmp_path, hidden=("A5-5",))
    out = tmp_path / "carm_calibration.json"
    capsys.readouterr()
    assert (
        main(["carm-calibrate", "--shots", *shots, "--phantom", str(beads), "--out", str(out)]) == 2
    )
    err = capsys.readouterr().err
    assert "1 not found (A5-5)" in err and err.count("\n") == 1, err
    assert not out.exists()


def test_a_bead_painted_out_of_a_shot_is_refused(tmp_path, capsys):
    """A shot from elsewhere with a bead covered (the PNG edited: the bead's pixels set to the
    plate around it)."""
    beads, shots = _calibration_files(tmp_path)
    _, g = read_shot(shots[0], ("marker",))
    uv = project(g["P"], read_phantom(beads).centres_marker[:1])[0]
    image = cv2.imread(shots[0], cv2.IMREAD_UNCHANGED)
    u, v = np.rint(uv).astype(int)
    image[v - 9 : v + 10, u - 9 : u + 10] = np.median(image)
    cv2.imwrite(shots[0], image)
    out = tmp_path / "cal.json"
    capsys.readouterr()
    assert (
        main(["carm-calibrate", "--shots", *shots, "--phantom", str(beads), "--out", str(out)]) == 2
    )
    err = capsys.readouterr().err
    assert "not found (A1-1)" in err and err.count("\n") == 1, err
    assert not out.exists()


def test_calibration_bad_inputs(tmp_path, capsys):
    beads, shots = _calibration_files(tmp_path)
    flat = json.loads(beads.read_text())
    for b in flat["beads"]:
        b["center_mm"][2] = 0.0  # every bead in one plane, in the marker's frame
    (tmp_path / "flat.json").write_text(json.dumps(flat))
    ct_shot = tmp_path / "ct_shot.png"
    from navigation.formats.carm import write_shot

    s = CArm()
    P = np.hstack([s.intrinsics(), np.zeros((3, 1))])
    write_shot(ct_shot, np.ones((512, 512)), P, np.zeros(3), "ap", 1000.0, s.pixel_mm, (0, 2))
    out = str(tmp_path / "cal.json")
    cases = [
        (["--shots", *shots, "--phantom", str(tmp_path / "flat.json")], "two planes"),
        (["--shots", str(ct_shot), "--phantom", str(beads)], "frame"),
        (["--shots", *shots, "--phantom", str(beads), "--out", str(beads)], "input"),
    ]
    capsys.readouterr()
    for extra, message in cases:
        argv = ["carm-calibrate", *extra] + ([] if "--out" in extra else ["--out", out])
        assert main(argv) == 2, extra
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert not (tmp_path / "cal.json").exists()
    # A calibration shot is no patient's: register --fluoro and postop refuse its frame.
    with pytest.raises(InputError, match="frame"):
        read_shot(shots[0])
    # A calibration file recording a fit over the bound is refused when read.
    good = tmp_path / "good.json"
    assert (
        main(["carm-calibrate", "--shots", *shots, "--phantom", str(beads), "--out", str(good)])
        == 0
    )
    data = json.loads(good.read_text())
    data["rms_px"] = 0.8
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="rms_px"):
        read_calibration(tmp_path / "bad.json")


def test_carm_tracked_options_are_checked(tmp_path, capsys):
    beads = tmp_path / "beads.json"
    assert main(["carm-phantom", "--out", str(beads)]) == 0
    out = str(tmp_path / "s.png")
    cases = [
        (["--ct", "ct.nii.gz", "--view", "ap", "--frame", "ref"], "--registration"),
        (["--ct", "ct.nii.gz", "--view", "ap", "--calibration", "c.json"], "--frame ref"),
        (["--phantom", str(beads), "--view", "ap"], "--phantom alone"),
        (["--phantom", str(beads), "--frame", "ct"], "--frame: options: expected --phantom alone"),
        (["--phantom", str(beads), "--pixels", "256"], "--pixels: options: expected --phantom"),
        (
            ["--ct", "c.nii.gz", "--view", "ap", "--frame", "ref", "--registration", "r.json"]
            + ["--calibration", "c.json", "--pixels", "256"],
            "no --pixels with --calibration",
        ),
        (["--view", "ap"], "--ct and --view"),
    ]
    capsys.readouterr()
    for extra, message in cases:
        assert main(["carm", *extra, "--out", out]) == 2, extra
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert not (tmp_path / "s.png").exists()


def _bead_ct(folder, bead):
    """A CT of a 40 mm cube of soft tissue holding a dense 2 mm bead at ``bead`` (ct)."""
    import nibabel as nib

    from phantoms.volumes import voxel_affine

    n, lo = 101, np.full(3, -50.0)
    affine = voxel_affine(lo, lo + (n - 1.0), 1.0, "lps")
    x, y, z = np.meshgrid(*[lo[k] + np.arange(n) for k in range(3)], indexing="ij")
    hu = np.full((n, n, n), -1000.0, np.float32)
    hu[(np.abs(x) <= 20) & (np.abs(y) <= 20) & (np.abs(z) <= 20)] = 300.0
    hu[(x - bead[0]) ** 2 + (y - bead[1]) ** 2 + (z - bead[2]) ** 2 <= 4.0] = 3000.0
    path = folder / "ct.nii.gz"
    nib.save(nib.Nifti1Image(hu, affine), str(path))
    return path


def test_a_tracked_shot_shows_the_patient_where_its_p_says(tmp_path, capsys):
    """``carm --frame ref --registration``: the bead's shadow lies where the recorded P (from
    ref) puts the bead the registration places; exactly with the ideal C-arm, within the
    calibration's and the tracker's error with the calibrated one (0.3 mm at the patient is
    ~0.9 px)."""
    from navigation.formats import REGISTRATION

    bead = np.array([6.0, -4.0, 9.0])
    ct = _bead_ct(tmp_path, bead)
    T_ref_ct = make_transform(Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix(), [30, -50, 20])
    reg = tmp_path / "reg.json"
    reg.write_text(json.dumps({"format": REGISTRATION, "T_moving_fixed": T_ref_ct.tolist()}))
    beads, shots = _calibration_files(tmp_path)
    cal = tmp_path / "carm_calibration.json"
    assert (
        main(["carm-calibrate", "--shots", *shots, "--phantom", str(beads), "--out", str(cal)]) == 0
    )
    bead_ref = T_ref_ct[:3, :3] @ bead + T_ref_ct[:3, 3]
    base = ["carm", "--ct", str(ct), "--view", "lateral", "--frame", "ref"]
    base += ["--registration", str(reg), "--photons", "0", "--isocentre", "0,0,0"]
    for extra, within_px in ((["--pixels", "128"], 0.5), (["--calibration", str(cal)], 1.5)):
        out = tmp_path / "shot.png"
        assert main([*base, *extra, "--out", str(out)]) == 0
        L, g = read_shot(out)
        assert g["frame"] == "ref"
        uv = project(g["P"], bead_ref[None])[0]
        # The shadow's centre: the attenuation-weighted centroid above the cube's level.
        u0, v0 = np.rint(uv).astype(int)
        win = L[v0 - 8 : v0 + 9, u0 - 8 : u0 + 9]
        w = np.clip(win - np.percentile(win, 60), 0, None)
        vv, uu = np.mgrid[v0 - 8 : v0 + 9, u0 - 8 : u0 + 9]
        seen = np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()
        assert np.linalg.norm(seen - uv) < within_px, (extra, seen, uv)


def test_the_acceptance_refuses_a_far_sid_and_a_principal_point_off_the_detector(calibrated):
    """The acceptance alone: the fit's SID 6 % from the design's, its principal point off
    the detector, its RMS over the bound; the calibration itself passes."""
    from dataclasses import replace

    from navigation.imaging.carm_calibration import check_calibration

    _, _, shots, cal = calibrated
    check_calibration(cal, shots[0].P_nominal, "s")  # accepted: returns
    cases = [
        (replace(cal, focal_px=cal.focal_px * 1.06), "design"),
        (replace(cal, principal_px=np.array([-3.0, 250.0])), "on the detector"),
        (replace(cal, rms_px=TOL.max_carm_rms_px + 0.01), "reprojection RMS"),
    ]
    for bad, message in cases:
        with pytest.raises(InputError, match=message):
            check_calibration(bad, shots[0].P_nominal, "s")


def _blob(image: np.ndarray, uv: np.ndarray, sigma_px: float, peak: float) -> np.ndarray:
    """``image`` with a Gaussian blob (a bead's size) added at ``uv`` (px)."""
    v, u = np.mgrid[: image.shape[0], : image.shape[1]]
    r2 = (u - uv[0]) ** 2 + (v - uv[1]) ** 2
    return image + peak * np.exp(-r2 / (2 * sigma_px**2))


def test_a_blob_that_is_no_bead_is_ignored_and_one_in_a_hidden_beads_place_refused():
    """Something bead-like in view (a clip, a marker) between the beads' shadows does not
    change the calibration; the same blob 4 px from where a hidden bead would fall is taken
    for it and refused by that bead's residual (the RMS over all beads stays under its bound:
    it was accepted)."""
    rng = np.random.default_rng(21)
    unit, phantom = as_built_carm(rng), bead_phantom()
    design = nominal_carm().P_marker()
    images = [phantom_shot(unit, phantom, rng) for _ in range(2)]
    shots = [CalibrationShot(im, design, unit.pixel_mm, f"s{k}") for k, im in enumerate(images)]
    base = calibrate_carm(shots, phantom)
    true_uv = project(unit.P_marker(), phantom.centres_marker)
    between = 0.5 * (true_uv[0] + true_uv[1]) + [0.0, 9.0]  # off every bead's shadow
    stray = [CalibrationShot(_blob(images[0], between, 1.5, 0.4), design, unit.pixel_mm, "s0")]
    again = calibrate_carm(stray + shots[1:], phantom)
    assert again.focal_px == pytest.approx(base.focal_px, rel=1e-4)
    np.testing.assert_allclose(again.principal_px, base.principal_px, atol=0.05)
    k = phantom.names.index("A5-5")
    covered = bead_phantom(("A5-5",))
    hidden = phantom_shot(unit, covered, np.random.default_rng(3))
    fake = _blob(hidden, true_uv[k] + [4.0, 0.0], 1.5, 0.4)
    mixed = [CalibrationShot(fake, design, unit.pixel_mm, "hidden.png"), shots[1]]
    with pytest.raises(InputError, match=r"hidden\.png: bead A5-5: expected its shadow within"):
        calibrate_carm(mixed, phantom)


def test_a_calibration_shot_that_is_not_square_is_refused():
    rng = np.random.default_rng(22)
    unit, phantom = as_built_carm(rng), bead_phantom()
    image = phantom_shot(unit, phantom, rng)[:, :500]
    shot = CalibrationShot(image, nominal_carm().P_marker(), unit.pixel_mm, "cut.png")
    with pytest.raises(InputError, match=r"cut\.png: size_px: expected a square detector's shot"):
        calibrate_carm([shot, shot], phantom)
