"""Registration, tool calibration and guidance that cannot go wrong silently (issue 10)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.errors import InputError
from guide_helpers import guide_inputs, planned_scene
from navigation.formats.ndi import read_ndi_poses, write_ndi_poses
from navigation.formats.points import write_points
from navigation.formats.registration import registration_to_dict
from navigation.formats.tool import read_tool_file, write_pointer, write_tool
from navigation.registration.paired_points import (
    RegistrationError,
    fre_bound,
    predicted_tre,
    register,
)
from navigation.registration.tool_calibration import pivot_calibration, tube_calibration
from phantoms.error_sources import ErrorSources, TrackerErrorModel
from phantoms.markers import PLATE_FIDUCIALS_MM, ROBOT_MARKERS_MM
from phantoms.tool_sim import POINTER_MARKERS_MM, POINTER_TIP_MM, simulate_pivot
from robot.transforms import pose_to_matrix, transform_points
from workflow.cli import main

FID = np.array(PLATE_FIDUCIALS_MM)
T_REF_CT = pose_to_matrix(np.array([10.0, -20.0, 30.0, 0.3, -0.2, 0.4]))


def sets(rng, fle=0.25, points=FID):
    """Named fiducials in ct and as localised in ref, both with half the FLE's variance."""
    s = fle / np.sqrt(3) / np.sqrt(2)
    fixed = {f"F{k}": p + rng.normal(0, s, 3) for k, p in enumerate(points)}
    moving = {
        f"F{k}": transform_points(T_REF_CT, p[None])[0] + rng.normal(0, s, 3)
        for k, p in enumerate(points)
    }
    return fixed, moving


def test_swapped_names_are_found_and_named(tmp_path, capsys):
    fixed, moving = sets(np.random.default_rng(0))
    moving["F2"], moving["F5"] = moving["F5"], moving["F2"]
    with pytest.raises(RegistrationError, match="F2 and F5 look swapped"):
        register(fixed, moving, 0.25)
    write_points(tmp_path / "ct.csv", fixed)
    write_points(tmp_path / "ref.csv", moving)
    out = tmp_path / "reg.json"
    args = ["register", "--fixed", str(tmp_path / "ct.csv"), "--moving", str(tmp_path / "ref.csv")]
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "F2 and F5" in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_a_coplanar_mirrored_set_is_refused():
    rng = np.random.default_rng(1)
    plate = np.column_stack([rng.uniform(-60, 60, 8), rng.uniform(-40, 40, 8), np.zeros(8)])
    fixed, moving = sets(rng, points=plate)
    # A reversed slice order mirrors the CT; on a plate the mirror fits as well as the truth.
    mirrored = {n: p * np.array([1.0, 1.0, -1.0]) for n, p in fixed.items()}
    for f in (fixed, mirrored):
        with pytest.raises(RegistrationError, match="nearly coplanar"):
            register(f, moving, 0.25)
    # Spread off the plane by 5 mm, the same set registers.
    raised = plate + np.column_stack([np.zeros((8, 2)), rng.choice([-5.0, 5.0], 8)])
    fixed, moving = sets(rng, points=raised)
    assert register(fixed, moving, 0.25).planarity_mm > 4.0


@pytest.mark.parametrize("offset_mm", [2.0, 4.0])
def test_an_outlier_is_excluded_and_named(offset_mm):
    fixed, moving = sets(np.random.default_rng(2))
    moving["F3"] = moving["F3"] + np.array([offset_mm, 0.0, 0.0])
    reg = register(fixed, moving, 0.25, {"t": np.array([0.0, 0.0, 0.0])})
    assert reg.outliers == ["F3"] and "F3" in reg.warnings[0]
    assert reg.fre_mm < fre_bound(0.25, 7)
    data = registration_to_dict(reg)
    assert data["excluded"] == ["F3"]
    # Without F3 the transform is the truth to the FLE's level at the target.
    assert np.linalg.norm(reg.T_moving_fixed[:3, 3] - T_REF_CT[:3, 3]) < 0.5
    # With only four fiducials, excluding one would leave three: refused.
    four = {k: fixed[k] for k in ("F0", "F3", "F6", "F7")}
    # (Three others show their FLE with 3 freedoms only: the F test may not single it out,
    # and then the four together show an FLE no pointer has.)
    with pytest.raises(RegistrationError, match=r"leaves 3 < 4|beyond the 1 mm"):
        register(four, {k: moving[k] for k in four}, 0.25)


def test_residuals_beyond_any_pointers_fle_are_refused():
    fixed, moving = sets(np.random.default_rng(3), fle=2.0)  # 8x the stated FLE
    with pytest.raises(
        RegistrationError, match=r"the stated 0.25 mm is too small, beyond the 1 mm"
    ):
        register(fixed, moving, 0.25)


def test_the_fle_estimate_is_unbiased_and_its_range_covers_the_truth():
    """2000 fits of 8 fiducials with FLE 0.4 mm: the mean of FLE_hat^2 is FLE^2 (to 2 %), the
    99 % range holds the truth 99 % of the time (to 1 point); pooled fits add freedoms."""
    from navigation.registration.fle import PLAUSIBLE, estimate_fle, pool
    from navigation.registration.rigid import rigid_fit

    rng = np.random.default_rng(11)
    est = []
    for _ in range(2000):
        noisy = FID + rng.normal(0, 0.4 / np.sqrt(3), FID.shape)
        est.append(estimate_fle(rigid_fit(FID, noisy).residuals_mm, 0.4))
    assert np.mean([e.fle_mm**2 for e in est]) == pytest.approx(0.16, rel=0.02)
    assert np.mean([e.verdict == PLAUSIBLE for e in est]) == pytest.approx(0.99, abs=0.01)
    assert est[0].dof == 18
    both = pool(est[:2], 0.4)
    assert both.dof == 36 and both.ssr_mm2 == pytest.approx(est[0].ssr_mm2 + est[1].ssr_mm2)
    assert both.high_mm - both.low_mm < est[0].high_mm - est[0].low_mm


@pytest.mark.parametrize(("true_factor", "refused_max", "excluded_max"), [(1.5, 0, 3), (2.0, 0, 3)])
def test_a_misstated_fle_refuses_no_good_set_and_excludes_no_good_fiducial(
    true_factor, refused_max, excluded_max
):
    """The true FLE 1.5x / 2x the stated 0.25 mm, 100 good sets of 8: none refused, at most 3
    with a fiducial excluded (before: 16.5 / 60 % refused, 35 / 86 % excluded); the user is
    told the FLE the data show, and the predicted TRE uses it."""
    rng = np.random.default_rng(12)
    refused = excluded = told = 0
    for _ in range(100):
        fixed, moving = sets(rng, fle=0.25 * true_factor)
        try:
            reg = register(fixed, moving, 0.25, {"t": np.zeros(3)})
        except RegistrationError:
            refused += 1
            continue
        excluded += bool(reg.outliers)
        if reg.fle_estimate.verdict == "too small":
            told += 1
            assert reg.fle_used_mm == pytest.approx(reg.fle_estimate.fle_mm)
            assert "is too small" in reg.warnings[-1] and "--fle-mm" in reg.warnings[-1]
            assert reg.targets["t"] > float(predicted_tre(FID, np.zeros((1, 3)), 0.25)[0])
    assert refused <= refused_max and excluded <= excluded_max
    assert told >= (30 if true_factor == 1.5 else 80)


def test_a_stated_fle_far_above_the_data_is_named_and_kept():
    fixed, moving = sets(np.random.default_rng(13), fle=0.1)
    reg = register(fixed, moving, 0.5, {"t": np.zeros(3)})
    assert reg.fle_estimate.verdict == "too large" and reg.fle_used_mm == 0.5
    assert "is too large" in reg.warnings[0] and "safe side" in reg.warnings[0]


def test_good_sets_are_not_refused():
    rng = np.random.default_rng(4)
    refused = 0
    for _ in range(300):
        fixed, moving = sets(rng)
        try:
            register(fixed, moving, 0.25)
        except RegistrationError:
            refused += 1
    # Each statistical check refuses good data with p < 0.001; a handful of checks in all.
    assert refused <= 3


def test_fre_bound_is_the_chi_square_quantile():
    rng = np.random.default_rng(5)
    from navigation.registration.rigid import rigid_fit

    fres = []
    for _ in range(4000):
        noisy = FID + rng.normal(0, 0.25 / np.sqrt(3), FID.shape)
        fres.append(rigid_fit(FID, noisy).rms_mm)
    # The 99th percentile of simulated FREs matches chi2 at p = 0.01 (to 3 %).
    assert np.percentile(fres, 99) == pytest.approx(fre_bound(0.25, 8, p=0.01), rel=0.03)


def test_paired_point_edges_fle_names_and_counts():
    """The refusals' edges: an FLE that is not a positive number; two adjacent names swapped;
    three fiducials (enough points, always coplanar); a set 0.5 mm from the fixed one is not
    the same file twice; four fiducials get the FLE verdict (too large, too small)."""
    fixed, moving = sets(np.random.default_rng(30))
    plain = register(fixed, moving, 0.25)
    assert plain.fle_estimate.verdict == "plausible" and plain.warnings == []
    for fle in (0.0, -0.25, float("nan"), float("inf")):
        with pytest.raises(InputError, match="a positive localisation error"):
            register(fixed, moving, fle)
    adjacent = dict(moving)
    adjacent["F3"], adjacent["F4"] = moving["F4"], moving["F3"]
    with pytest.raises(RegistrationError, match="F3 and F4 look swapped"):
        register(fixed, adjacent, 0.25)
    three = ("F0", "F3", "F6")
    with pytest.raises(RegistrationError, match="nearly coplanar"):
        register({k: fixed[k] for k in three}, {k: moving[k] for k in three}, 0.25)
    near = {k: v + np.array([0.5, 0.0, 0.0]) for k, v in fixed.items()}
    T = register(fixed, near, 0.25).T_moving_fixed
    np.testing.assert_allclose(T[:3, 3], [0.5, 0.0, 0.0], atol=1e-9)  # mm
    four = ("F0", "F3", "F6", "F7")
    f, m = sets(np.random.default_rng(40), fle=0.05)
    large = register({k: f[k] for k in four}, {k: m[k] for k in four}, 0.5)
    assert large.fle_estimate.verdict == "too large" and "safe side" in large.warnings[0]
    f, m = sets(np.random.default_rng(50), fle=0.6)
    small = register({k: f[k] for k in four}, {k: m[k] for k in four}, 0.1)
    assert small.fle_estimate.verdict == "too small"
    assert small.fle_used_mm == pytest.approx(small.fle_estimate.fle_mm) and small.fle_used_mm > 0.3


def test_outlier_f_test_at_its_quantile():
    """The outlier's F test as documented (``_stands_out``): ``F = loo^2 dof / (3 g SSR)``,
    ``g = 1 + TRE_rest(point)^2 / FLE^2``, against F(3, dof) at p = 0.001. A leave-one-out
    error 1 % under the quantile's does not stand out, 1 % over it does."""
    from scipy.stats import f as f_dist

    from navigation.registration.fle import estimate_fle
    from navigation.registration.paired_points import _stands_out
    from navigation.registration.rigid import rigid_fit

    rng = np.random.default_rng(31)
    rest, point = FID[1:], FID[0] + np.array([40.0, 0.0, 0.0])  # outside the others: g > 1
    noisy = rest + rng.normal(0, 0.25 / np.sqrt(3), rest.shape)
    rest_fle = estimate_fle(rigid_fit(rest, noisy).residuals_mm, 0.25)
    g = 1.0 + float(predicted_tre(rest, point[None], 1.0)[0]) ** 2
    assert g > 1.3 and rest_fle.dof == 3 * 7 - 6
    q = f_dist.ppf(1.0 - 0.001, 3, rest_fle.dof)
    loo_mm = np.sqrt(q * 3.0 * g * rest_fle.ssr_mm2 / rest_fle.dof)
    assert abs(loo_mm - 1.0) > 0.1  # mm: a scale where loo^2 and loo^3 differ
    assert _stands_out(rest, point, 1.01 * loo_mm, rest_fle)
    assert not _stands_out(rest, point, 0.99 * loo_mm, rest_fle)


def test_coplanar_measure_is_the_rms_distance_from_the_plane_anywhere():
    """``planarity_mm``: the RMS distance (mm) from the best-fit plane, wherever the set is."""
    from navigation.registration.paired_points import planarity_mm

    square = np.array([[0.0, 0.0, 0.0], [40.0, 0.0, 0.0], [0.0, 40.0, 0.0], [40.0, 40.0, 0.0]])
    for shift in ([0.0, 0.0, 0.0], [300.0, -200.0, 900.0]):
        assert planarity_mm(square + shift) == pytest.approx(0.0, abs=1e-9)
        raised = square + shift + np.array([[0.0, 0.0, 1.0], [0, 0, -1], [0, 0, -1], [0, 0, 1]])
        assert planarity_mm(raised) == pytest.approx(1.0, abs=1e-9)  # each 1 mm off the plane


def test_an_outlier_among_four_is_refused_and_among_five_excluded():
    """Excluding an outlier must leave 4 fiducials: among four, one 3 mm off (the others
    exact) is refused naming it; among five it is excluded and the four register."""
    names = ("F0", "F1", "F3", "F6", "F7")
    fixed = {k: FID[int(k[1])] for k in names}
    moving = {k: transform_points(T_REF_CT, v[None])[0] for k, v in fixed.items()}
    moving["F3"] = moving["F3"] + np.array([3.0, 0.0, 0.0])
    four = [k for k in names if k != "F1"]
    with pytest.raises(RegistrationError, match=r"fiducial F3 is an outlier .* leaves 3 < 4"):
        register({k: fixed[k] for k in four}, {k: moving[k] for k in four}, 0.25)
    reg = register(fixed, moving, 0.25)
    assert reg.outliers == ["F3"]
    np.testing.assert_allclose(reg.T_moving_fixed, T_REF_CT, atol=1e-9)


def test_icp_acceptance_at_its_limits():
    """A surface refinement replaces the paired points only with an ICP RMSE under 3 FLE +
    0.5 mm (FLE 0.25 mm: 1.25 mm; 0.4 mm: 1.7 mm) and a move of the vertebra under 2 mm
    (literal values: a test reading TOL passes a limit that drifted)."""
    from navigation.registration.paired_points import icp_acceptance

    assert icp_acceptance(1.24, 1.99, 0.25)
    assert not icp_acceptance(1.25, 0.5, 0.25)  # at the RMSE limit: not under it
    assert icp_acceptance(1.69, 0.5, 0.4) and not icp_acceptance(1.71, 0.5, 0.4)
    assert not icp_acceptance(0.3, 2.0, 0.25)  # a 2 mm move: ICP slid to another surface
    assert not icp_acceptance(1.3, 2.5, 0.25)  # both beyond
    assert icp_acceptance(0.3, 2.9, 0.25, max_change_mm=3.0)
    assert not icp_acceptance(0.3, 3.0, 0.25, max_change_mm=3.0)


def _pivot_file(tmp_path, poses, name="pivot.csv"):
    return write_ndi_poses(tmp_path / name, poses)


def test_pivot_calibration_finds_the_tip(tmp_path, capsys):
    rng = np.random.default_rng(6)
    tracker = TrackerErrorModel.sample(rng)
    pivot = simulate_pivot(tracker, rng, np.array([30.0, -20.0, 1300.0]))
    assert np.linalg.norm(pivot.tip_mm - POINTER_TIP_MM) < 0.5  # mm
    assert pivot.rms_mm < 0.3 and pivot.spread_deg[1] > 10.0
    # The same poses through the file and the command.
    poses = []
    for _ in range(40):
        R = pose_to_matrix(np.array([0, 0, 0, *rng.uniform(-0.5, 0.5, 3)]))[:3, :3]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([5.0, 6.0, 900.0]) - R @ POINTER_TIP_MM
        poses.append(T)
    path = _pivot_file(tmp_path, np.array(poses))
    out = tmp_path / "pointer.json"
    assert main(["calibrate-tool", "--pivot", str(path), "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    np.testing.assert_allclose(data["tip_mm"], POINTER_TIP_MM, atol=1e-4)
    np.testing.assert_allclose(data["pivot_mm"], [5.0, 6.0, 900.0], atol=1e-4)
    assert data["rms_mm"] < 1e-4 and data["tool"] == "pointer"


def test_a_pivot_recording_whose_tip_slipped_is_refused(tmp_path, capsys):
    """The tip slid 3 mm in the divot half way: no single pivot fits (RMS ~1.5 mm, beyond
    1.0 mm), and the calibration is refused (exit 2, nothing written) instead of a tip 1.5 mm
    off; a 0.2 mm wobble is kept."""
    rng = np.random.default_rng(8)
    poses = []
    for k in range(40):
        R = pose_to_matrix(np.array([0, 0, 0, *rng.uniform(-0.5, 0.5, 3)]))[:3, :3]
        divot = np.array([5.0, 6.0, 900.0]) + (np.array([3.0, 0.0, 0.0]) if k >= 20 else 0.0)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = divot - R @ POINTER_TIP_MM
        poses.append(T)
    poses = np.array(poses)
    path = _pivot_file(tmp_path, poses, "slipped.csv")
    out = tmp_path / "pointer.json"
    assert main(["calibrate-tool", "--pivot", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "the tip slipped" in err and len(err.strip().splitlines()) == 1 and not out.exists()
    with pytest.raises(InputError, match="slipped"):
        pivot_calibration(poses)
    wobble = poses.copy()
    wobble[20:, 0, 3] -= 3.0  # the same recording without the slip
    wobble[:, :3, 3] += rng.normal(0.0, 0.1, (len(poses), 3))  # 0.2 mm tip noise, kept
    assert pivot_calibration(wobble).rms_mm < 0.5


def test_pivot_bad_inputs(tmp_path, capsys):
    rng = np.random.default_rng(7)
    poses = np.array(
        [pose_to_matrix(np.array([0, 0, 900, *rng.uniform(-0.5, 0.5, 3)])) for _ in range(20)]
    )
    good = _pivot_file(tmp_path, poses).read_text().splitlines()
    cases = {
        "nan": [good[0], good[1].rsplit(",", 1)[0] + ",nan", *good[2:]],
        "few": good[:5],
        "quaternion": [good[0], "1,0.9,0.1,0.0,0.0,1,2,3", *good[2:]],
    }
    words = {"nan": "finite number", "few": "at least 10", "quaternion": "unit quaternion"}
    for name, lines in cases.items():
        path = tmp_path / f"{name}.csv"
        path.write_text("\n".join(lines) + "\n")
        out = tmp_path / f"{name}.json"
        assert main(["calibrate-tool", "--pivot", str(path), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert words[name] in err and len(err.strip().splitlines()) == 1 and not out.exists()
    metres = poses.copy()
    metres[:, :3, 3] /= 1000.0  # the tracker's software set to metres
    out = tmp_path / "metres.json"
    path = _pivot_file(tmp_path, metres, "metres.csv")
    assert main(["calibrate-tool", "--pivot", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "metres.csv:2: tx_mm,ty_mm,tz_mm: expected a marker 20-10000 mm from" in err
    assert "(metres?)" in err and not out.exists()
    still = np.array([pose_to_matrix(np.array([0, 0, 900, 0.01 * k, 0, 0])) for k in range(20)])
    with pytest.raises(InputError, match="pivot it further"):
        pivot_calibration(still)
    assert read_ndi_poses(_pivot_file(tmp_path, poses, "ok.csv"))[2].shape == (20, 4, 4)


def test_tube_calibration_command_and_tool_axis_check(tmp_path, capsys):
    rng = np.random.default_rng(8)
    T_tracker_rm = pose_to_matrix(np.array([20.0, -40.0, 1250.0, 0.2, -0.3, 2.5]))
    T_rm_guide = pose_to_matrix(np.array([-30.0, 15.0, 110.0, 0.1, 0.2, -0.1]))
    tracker = TrackerErrorModel.sample(rng, ErrorSources())
    from phantoms.tool_sim import simulate_tube

    tube = simulate_tube(tracker, rng, T_tracker_rm, T_rm_guide, POINTER_TIP_MM)
    T = tube.T_robot_marker_guide
    assert np.linalg.norm(T[:3, 3] - T_rm_guide[:3, 3]) < 0.5
    assert np.degrees(np.arccos(T[:3, 2] @ T_rm_guide[:3, 2])) < 0.5
    np.testing.assert_allclose(T[:3, 0], T_rm_guide[:3, 0], atol=0.02)  # the design's roll
    # Through files: the pointer slid down the tube, both tools per frame.
    rows, tools, frames = [], [], []
    for k, depth in enumerate(np.linspace(-40.0, 0.0, 8)):
        tip = (T_tracker_rm @ T_rm_guide)[:3, 3] + depth * (T_tracker_rm @ T_rm_guide)[:3, 2]
        R = (T_tracker_rm @ T_rm_guide)[:3, :3] @ pose_to_matrix(
            np.array([0, 0, 0, -np.pi / 2, 0, 0])
        )[:3, :3]
        Tp = np.eye(4)
        Tp[:3, :3] = R
        Tp[:3, 3] = tip - R @ POINTER_TIP_MM
        rows += [Tp, T_tracker_rm]
        tools += ["pointer", "robot_marker"]
        frames += [k + 1, k + 1]
    poses = write_ndi_poses(tmp_path / "tube.csv", np.array(rows), tools, frames)
    write_pointer(tmp_path / "pointer.json", {"tip_mm": POINTER_TIP_MM.tolist()})
    write_tool(tmp_path / "design.json", T_rm_guide)
    out = tmp_path / "tool.json"
    args = ["calibrate-tool", "--tube", str(poses), "--pointer", str(tmp_path / "pointer.json")]
    assert main([*args, "--design", str(tmp_path / "design.json"), "--out", str(out)]) == 0
    T_read, checks, roll_from_design = read_tool_file(out)
    np.testing.assert_allclose(T_read, T_rm_guide, atol=1e-4)
    assert all(c.passed for c in checks) and roll_from_design
    bad = json.loads(out.read_text())
    bad["axis"] = [0.0, 0.0, 2.0]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(InputError, match="axis: expected a unit vector"):
        read_tool_file(tmp_path / "bad.json")
    # Too short a slide along the tube is refused: the same poses squeezed into 3 mm.
    pointers = np.array(rows[0::2])
    squeezed = pointers.copy()
    axis = (T_tracker_rm @ T_rm_guide)[:3, 2]
    depths = np.linspace(-40.0, 0.0, 8)
    squeezed[:, :3, 3] -= (depths - depths / 13.0)[:, None] * axis
    with pytest.raises(InputError, match="slide the pointer further"):
        tube_calibration(POINTER_TIP_MM, squeezed, np.array(rows[1::2]), "t")


@pytest.fixture()
def guide_files(phantom_dir, robot, tmp_path):
    out, _ = phantom_dir
    scene = planned_scene(out, robot, tmp_path, T_REF_CT)
    base = guide_inputs(scene, robot, tmp_path, np.random.default_rng(0))
    # Registration with a bone-fixed check point CP.
    fixed, moving = sets(np.random.default_rng(9))
    cp_ct = np.array([5.0, 10.0, -20.0])
    fixed["CP"], moving["CP"] = cp_ct, transform_points(T_REF_CT, cp_ct[None])[0]
    write_points(tmp_path / "ct.csv", fixed)
    write_points(tmp_path / "ref.csv", moving)
    reg = ["register", "--fixed", str(tmp_path / "ct.csv"), "--moving", str(tmp_path / "ref.csv")]
    assert main([*reg, "--check-point", "CP", "--out", str(tmp_path / "reg.json")]) == 0
    return tmp_path, base, moving["CP"]


def test_a_bumped_reference_stops_guidance(guide_files, capsys):
    tmp_path, base, cp_ref = guide_files
    out = tmp_path / "cmd.json"
    assert main([*base, "--out", str(out)]) == 3  # the check point must be re-measured
    assert "re-measure" in capsys.readouterr().err and not out.exists()
    for shift, code in ((0.4, 0), (2.0, 3)):
        write_points(tmp_path / "cp.csv", {"CP": cp_ref + np.array([shift, 0.0, 0.0])})
        rc = main([*base, "--check-measured", str(tmp_path / "cp.csv"), "--out", str(out)])
        assert rc == code
        if code == 3:
            err = capsys.readouterr().err
            assert "moved 2.00 mm" in err and "re-register" in err and not out.exists()
        else:
            assert json.loads(out.read_text())["reference_check"]["shift_mm"][
                "CP"
            ] == pytest.approx(0.4)
            out.unlink()


def test_guide_refuses_an_input_with_a_failed_check(guide_files, capsys):
    tmp_path, base, cp_ref = guide_files
    tool = json.loads((tmp_path / "tool.json").read_text())
    tool["checks"] = [{"name": "tube axis fit", "passed": False}]
    (tmp_path / "tool.json").write_text(json.dumps(tool))
    write_points(tmp_path / "cp.csv", {"CP": cp_ref})
    out = tmp_path / "cmd.json"
    assert main([*base, "--check-measured", str(tmp_path / "cp.csv"), "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert "tube axis fit" in err and not out.exists()


def test_tracker_model_matches_the_data_sheet():
    rng = np.random.default_rng(10)
    pts = rng.uniform([-400, -300, 900], [400, 300, 2000], (20000, 3))
    errors = []
    for _ in range(5):
        tracker = TrackerErrorModel.sample(rng)
        errors.append(np.linalg.norm(tracker.seen(pts, rng, 1) - pts, axis=1))
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(e**2)) == pytest.approx(0.12, abs=0.015)  # Polaris Vega: 0.12 RMS
    assert np.percentile(e, 95) == pytest.approx(0.20, abs=0.03)  # 0.20 mm at 95 %
    # Averaging removes only the jitter: the systematic part stays.
    tracker = TrackerErrorModel.sample(rng)
    many = np.linalg.norm(tracker.seen(pts, rng, 1000) - pts, axis=1)
    assert np.sqrt(np.mean(many**2)) == pytest.approx(0.10, abs=0.02)
    # A rigid body's pose error is mostly the field's local translation.
    T = pose_to_matrix(np.array([0, 0, 1400, 0.1, 0.2, 0.3]))
    geometry = np.array(ROBOT_MARKERS_MM)
    shifts = [tracker.pose(T, geometry, rng, 10)[:3, 3] - T[:3, 3] for _ in range(20)]
    assert np.std(shifts, axis=0).max() < np.abs(np.mean(shifts, axis=0)).max() + 0.05
    assert POINTER_MARKERS_MM.shape == (4, 3)


def test_guide_rechecks_the_tube_calibration(guide_files, capsys):
    tmp_path, base, cp_ref = guide_files
    T_rmg = read_tool_file(tmp_path / "tool.json")[0]
    T_tracker_rm = np.array(
        json.loads((tmp_path / "now.json").read_text())["T_tracker_robot_marker"]
    )
    T_tg = T_tracker_rm @ T_rmg
    rows, tools, frames = [], [], []
    R = T_tg[:3, :3] @ pose_to_matrix(np.array([0, 0, 0, -np.pi / 2, 0, 0]))[:3, :3]
    for k, depth in enumerate(np.linspace(-30.0, 0.0, 6)):
        Tp = np.eye(4)
        Tp[:3, :3] = R
        Tp[:3, 3] = T_tg[:3, 3] + depth * T_tg[:3, 2] - R @ POINTER_TIP_MM
        rows += [Tp, T_tracker_rm]
        tools += ["pointer", "robot_marker"]
        frames += [k + 1, k + 1]
    write_ndi_poses(tmp_path / "check.csv", np.array(rows), tools, frames)
    write_pointer(tmp_path / "pointer.json", {"tip_mm": POINTER_TIP_MM.tolist()})
    write_points(tmp_path / "cp.csv", {"CP": cp_ref})
    args = [
        *base,
        "--check-measured",
        str(tmp_path / "cp.csv"),
        "--tube-check",
        str(tmp_path / "check.csv"),
        "--pointer",
        str(tmp_path / "pointer.json"),
    ]
    out = tmp_path / "cmd.json"
    assert main([*args, "--out", str(out)]) == 0
    assert (
        json.loads(out.read_text())["tool_check"]["error_mm"] < 1e-4
    )  # mm: the NDI CSV keeps 6 decimals
    out.unlink()
    # A tube calibration 1 mm off is caught before any motion.
    write_tool(tmp_path / "tool.json", T_rmg @ pose_to_matrix(np.array([1.0, 0, 0, 0, 0, 0])))
    assert main([*args, "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert "off by 1.00 mm" in err and "calibrate the tube" in err and not out.exists()


def test_every_fault_table_row_runs_the_products_own_check(monkeypatch):
    """Each registration and surveillance row of the fault table (benchmarks.bench_safety)
    goes through the product's function for it: a row that stopped calling it (an inline
    re-implementation) fails here. The mirror row is refused as a mirror, not as coplanar."""
    from benchmarks import bench_safety

    calls = {"register": 0, "check_reference": 0, "messages": []}

    def counting(name, fn):
        def wrapped(*args, **kwargs):
            calls[name] += 1
            try:
                return fn(*args, **kwargs)
            except Exception as exc:
                calls["messages"].append(str(exc))
                raise

        return wrapped

    monkeypatch.setattr(bench_safety, "register", counting("register", bench_safety.register))
    monkeypatch.setattr(
        bench_safety,
        "check_reference",
        counting("check_reference", bench_safety.check_reference),
    )
    rng = np.random.default_rng(0)
    for name, row in bench_safety.fault_rows().items():
        before = dict(calls)
        calls["messages"] = []
        rate = row(rng, 3)
        used = "check_reference" if name.startswith("bumped") else "register"
        assert calls[used] > before[used], f"row {name!r} did not call {used}"
        assert 0.0 <= rate <= 1.0
        if name.startswith("mirrored"):
            assert rate == 1.0 and all("mirror images" in m for m in calls["messages"])


def test_a_sessions_registrations_pooled_see_a_smaller_misstatement():
    """The true FLE 1.25x the stated: one registration's 18 freedoms name it in about 13 % of
    sets; pooled with five earlier registrations of the session (108 freedoms) far more often;
    the refusal beyond 1 mm stays on this registration's own residuals."""
    rng = np.random.default_rng(21)
    alone = pooled = 0
    for _ in range(60):
        earlier = []
        for _ in range(5):
            f, m = sets(rng, fle=0.3125)
            earlier.append(register(f, m, 0.25).fle_own)
        f, m = sets(rng, fle=0.3125)
        one = register(f, m, 0.25)
        many = register(f, m, 0.25, session=earlier)
        alone += one.fle_estimate.verdict == "too small"
        pooled += many.fle_estimate.verdict == "too small"
        assert many.fle_estimate.registrations == 6 and many.fle_estimate.dof == 6 * 18
        assert many.fle_own == one.fle_own
    assert pooled >= 2 * alone and pooled >= 25


def test_register_session_files_pool_and_bad_ones_are_one_line(tmp_path, capsys):
    rng = np.random.default_rng(22)
    paths = []
    for k in range(3):
        fixed, moving = sets(rng)
        f = write_points(tmp_path / f"f{k}.csv", fixed)
        m = write_points(tmp_path / f"m{k}.csv", moving)
        out = tmp_path / f"r{k}.json"
        args = ["register", "--fixed", str(f), "--moving", str(m), "--out", str(out)]
        assert main([*args, "--session", *map(str, paths)] if paths else args) == 0
        paths.append(out)
    data = json.loads(paths[-1].read_text())
    assert (
        data["fle_estimate"]["registrations"] == 3 and data["fle_own"]["degrees_of_freedom"] == 18
    )
    assert "(over 3 registrations of the session)" in capsys.readouterr().out
    f, m = tmp_path / "f0.csv", tmp_path / "m0.csv"
    base = ["register", "--fixed", str(f), "--moving", str(m), "--out", str(tmp_path / "x.json")]
    # Another pointer's (stated FLE) registration is not this session's.
    assert main([*base, "--fle-mm", "0.3", "--session", str(paths[0])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fle_own.stated_mm" in err[0] and "one pointer" in err[0]
    # A registration without its own residuals recorded (older, or 2D/3D).
    old = json.loads(paths[0].read_text())
    del old["fle_own"]
    (tmp_path / "old.json").write_text(json.dumps(old))
    assert main([*base, "--session", str(tmp_path / "old.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fle_own" in err[0]
    assert not (tmp_path / "x.json").exists()
