"""Issue 35: a shot's projection ``P`` is its geometry. A calibrated C-arm's principal point
and SID are ``P``'s; every reader renders from ``P`` (decomposed ``K [R | t]``), never from the
file's ``sid_mm`` and a centred principal point, and refuses a ``P`` that is not a flat
detector's."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.errors import InputError
from navigation.formats.carm import read_shot, write_shot
from navigation.imaging.carm import (
    CArm,
    Shot,
    carm_of_projection,
    check_intrinsics,
    decompose,
    projection,
    render_drr,
    shot_at,
)
from robot.transforms import make_transform


def _K(fu, fv, u0, v0, skew=0.0):
    return np.array([[fu, skew, u0], [0.0, fv, v0], [0.0, 0.0, 1.0]])


def test_a_projection_is_taken_apart_into_its_intrinsics_and_pose():
    """P = K [R | t] in any scale and sign: K (positive focal, principal point) and the pose
    come back (RQ), and the C-arm built from them reprojects as P does."""
    K = _K(1740.0, 1740.0, 270.5, 241.0)
    T = make_transform(Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix(), [12.0, -40.0, 610.0])
    P = K @ T[:3]
    for scale in (1.0, -3.7, 0.01):
        K2, T2 = decompose(scale * P)
        np.testing.assert_allclose(K2, K, atol=1e-7)
        np.testing.assert_allclose(T2, T, atol=1e-9)
    carm, T_frame_carm = carm_of_projection(-2.0 * P, 512, 300.0 / 512, "shot")
    assert carm.principal_px == pytest.approx((270.5, 241.0))
    assert carm.sid_mm == pytest.approx(1740.0 * 300.0 / 512)
    P_again = projection(carm, T_frame_carm)
    np.testing.assert_allclose(P_again / P_again[2, 3], P / P[2, 3], rtol=1e-9)


@pytest.mark.parametrize(
    ("K", "message"),
    [
        (_K(1700.0, 1700.0, 255.5, 255.5, skew=5.0), "no skew"),
        (_K(1700.0, 1690.0, 255.5, 255.5), "square pixels"),
        (_K(1700.0, 1700.0, 600.0, 255.5), "principal point on the detector"),
        (_K(1700.0, 1700.0, 255.5, -3.0), "principal point on the detector"),
    ],
)
def test_intrinsics_the_projector_cannot_render_are_refused(K, message):
    with pytest.raises(InputError, match=message):
        check_intrinsics(K, (512, 512), "a.json")
    check_intrinsics(_K(1700.0, 1700.0 * (1 + 5e-4), 300.0, 200.0, skew=1.0), (512, 512), "ok")


def test_a_shot_file_whose_projection_is_not_a_flat_detectors_is_refused(tmp_path):
    """Read (``register --fluoro``, ``postop``, ``check``): refused with the file named."""
    T = make_transform(np.eye(3), [0.0, 0.0, 600.0])
    L = np.full((64, 64), 0.5)
    for name, K in (
        ("skew", _K(200.0, 200.0, 31.5, 31.5, 2.0)),
        ("aspect", _K(200, 180, 31.5, 31.5)),
    ):
        P = K @ T[:3]
        png = tmp_path / f"{name}.png"
        write_shot(png, L, P, [0.0, 0.0, -600.0], "ap", 1000.0, 1.0, (0.0, 1.0), "ref")
        with pytest.raises(InputError, match=f"{name}.json.*P"):
            read_shot(png)


@pytest.mark.parametrize("offset_px", [(15, 0), (-7, 12)])
def test_the_drr_of_a_shifted_principal_point_is_the_centred_drr_shifted(offset_px):
    """A geometric check sharing no code with the kernel's pixel arithmetic: moving the
    principal point by whole pixels relabels the same rays, so the DRR is the centred one
    shifted by that many pixels (and at half the pixels, by half as many)."""
    rng = np.random.default_rng(3)
    mu = (0.02 * rng.random((40, 36, 44))).astype(np.float32)
    affine = np.diag([-1.0, -1.0, 1.0, 1.0])
    centred = shot_at(CArm(pixels=128, detector_mm=120.0), "oblique:20", np.array([18, 17, 21.0]))
    du, dv = offset_px
    c = (128 - 1) / 2.0
    moved_carm = CArm(pixels=128, detector_mm=120.0, principal_px=(c + du, c + dv))
    moved = Shot(moved_carm, projection(moved_carm, centred.T_ct_carm), centred.T_ct_carm, "")
    a = render_drr(mu, affine, centred)
    b = render_drr(mu, affine, moved)
    assert a.max() > 0.1
    # b[r, col] is the ray a met at (col - du, r - dv).
    np.testing.assert_allclose(
        b[max(dv, 0) : 128 + min(dv, 0), max(du, 0) : 128 + min(du, 0)],
        a[max(-dv, 0) : 128 + min(-dv, 0), max(-du, 0) : 128 + min(-du, 0)],
        atol=1e-5,
    )


def _unit_and_calibration(pixels: int):
    """A C-arm built 20 mm longer than its design, its principal point 15 px off the centre
    (12 px across), and a calibration that found it exactly (0.1 px RMS)."""
    from navigation.imaging.carm_calibration import CArmCalibration
    from phantoms.carm_phantom import NOMINAL_T_CARM_MARKER, AsBuiltCArm

    pixel_mm = 300.0 / pixels
    c = (pixels - 1) / 2.0
    unit = AsBuiltCArm(
        1020.0 / pixel_mm, np.array([c + 15.0, c - 12.0]), NOMINAL_T_CARM_MARKER, pixel_mm, pixels
    )
    cal = CArmCalibration(
        unit.focal_px, unit.principal_px, pixel_mm, pixels, unit.T_carm_marker, 0.1, 0.2, 145, 3
    )
    return unit, cal


@pytest.mark.slow
def test_a_calibrated_carm_off_centre_registers_from_its_projection(
    scanned_phantom, tmp_path, capsys, monkeypatch
):
    """``carm --frame ref --calibration`` of a C-arm whose principal point is 15 px off and
    SID 20 mm longer than its design, its files' ``sid_mm`` the design's, then ``register
    --fluoro`` from 8 mm / 4 deg off: within 1 mm at the screws of the truth. Rendering from
    the file's ``sid_mm`` and a centred principal point (the old reader) failed this."""
    import navigation.imaging.fluoro_registration as fr
    import phantoms.carm_phantom as cp
    from common.files import write_json
    from navigation.formats import REGISTRATION
    from navigation.formats.carm import write_calibration
    from navigation.formats.plan import load_plan
    from navigation.formats.registration import read_registration_file
    from robot.transforms import invert_transform, transform_points
    from workflow.cli import main

    monkeypatch.setattr(fr, "LEVELS", fr.LEVELS[:3])  # the benchmark runs the full schedule
    unit, cal = _unit_and_calibration(256)
    monkeypatch.setattr(cp, "simulated_unit", lambda: unit)
    ph = scanned_phantom
    cal_path = tmp_path / "cal.json"
    write_calibration(cal_path, cal, {"shot_files": ["x.png"], "phantom": "beads.json"})
    plan = tmp_path / "plan.json"
    args = ["plan", "--seg", str(ph / "labels.nii.gz"), "--levels", "L3", "--auto"]
    assert main([*args, "--out", str(plan)]) == 0
    truth = json.loads((ph / "truth.json").read_text())
    T_ref_ct = invert_transform(np.array(truth["ref"]["T_ct_ref"]))
    true_reg = tmp_path / "true.json"
    write_json(true_reg, {"format": REGISTRATION, "T_moving_fixed": T_ref_ct.tolist()})
    targets = np.array([p for t in load_plan(plan) for p in (t.entry_ct, t.tip_ct)])
    iso = ",".join(f"{v:.3f}" for v in targets.mean(axis=0))
    shots = []
    for view in ("ap", "lateral"):
        out = tmp_path / f"{view}.png"
        args = ["carm", "--ct", str(ph / "ct.nii.gz"), "--view", view, "--frame", "ref"]
        args += ["--registration", str(true_reg), "--calibration", str(cal_path)]
        assert main([*args, "--isocentre", iso, "--out", str(out)]) == 0, capsys.readouterr()
        g = json.loads(out.with_suffix(".json").read_text())
        K, _ = decompose(np.array(g["P"]))
        assert g["sid_mm"] == pytest.approx(K[0, 0] * g["pixel_mm"], rel=1e-9)  # P's, no truth
        assert np.linalg.norm(K[:2, 2] - (255 / 2.0)) > 15.0  # the principal point off centre
        # The file's SID set to the design's (as a C-arm's header states it, nominal): P alone
        # is read.
        g["sid_mm"] = 1000.0
        out.with_suffix(".json").write_text(json.dumps(g))
        shots.append(str(out))
    rng = np.random.default_rng(4)
    r = rng.normal(size=3)
    start = T_ref_ct @ make_transform(
        Rotation.from_rotvec(np.radians(4.0) * r / np.linalg.norm(r)).as_matrix(), [5.0, -6.0, 2.5]
    )
    init = tmp_path / "init.json"
    write_json(init, {"format": REGISTRATION, "T_moving_fixed": start.tolist()})
    reg = tmp_path / "reg.json"
    args = ["register", "--ct", str(ph / "ct.nii.gz"), "--fluoro", *shots, "--init", str(init)]
    args += ["--carm-tracking-error", "0.1,0.025"]  # the budget's refusal is not tested here
    assert main([*args, "--targets", str(plan), "--out", str(reg)]) == 0, capsys.readouterr().err
    T, _, _ = read_registration_file(reg)
    tre = np.linalg.norm(transform_points(T, targets) - transform_points(T_ref_ct, targets), axis=1)
    assert tre.max() < 1.0, tre
