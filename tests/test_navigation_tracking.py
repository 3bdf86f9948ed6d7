"""Tracking from simulated stereo images; registration; guidance through the transform chain."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.pipeline import tool_fixed
from common.errors import InputError
from navigation.formats.stereo import load_rig, save_rig
from navigation.live.guidance import command_for, goal_guide_ct, measure_alignment
from navigation.registration.paired_points import (
    RegistrationError,
    predicted_tre,
    refine_with_surface,
    register,
)
from navigation.registration.rigid import rigid_fit
from navigation.registration.stereo import default_rig
from navigation.registration.tracking import (
    check_geometries,
    detect_blobs,
    identify,
    track_frame,
    triangulate,
)
from navigation.screws import Screw, Trajectory
from phantoms.as_built import make_as_built
from phantoms.markers import (
    PLATE_FIDUCIALS_MM,
    REF_MARKERS_MM,
    ROBOT_MARKERS_MM,
    SPHERE_DIAMETER_MM,
)
from phantoms.optical_tracker import ImageFaults, render_stereo
from phantoms.surgical_scene import place_robot_over
from robot.errors import UnreachableError
from robot.transforms import pose_error, pose_to_matrix, transform_points

RIG = default_rig()
GEOMS = {
    "ref": np.array(REF_MARKERS_MM),
    "robot": np.array(ROBOT_MARKERS_MM),
    "probe": np.array([[0.0, 0.0, 0.0], [0.0, 40.0, 0.0], [0.0, 10.0, 70.0]]),
}
# Marker planes (the arrays' y-z planes) turned toward the cameras, as a user mounts them.
POSES = {
    "ref": pose_to_matrix(np.array([-60, 40, 1500, 0.3, 1.25, -0.1])),
    "robot": pose_to_matrix(np.array([90, -30, 1400, 0.4, 1.2, 0.6])),
    "probe": pose_to_matrix(np.array([0, 110, 1600, 0.1, 1.3, 0.2])),
}


def frame(seed: int = 0, faults: ImageFaults | None = None, bodies=("ref", "robot", "probe")):
    pts = np.vstack([transform_points(POSES[b], GEOMS[b]) for b in bodies])
    return render_stereo(RIG, pts, SPHERE_DIAMETER_MM / 2, np.random.default_rng(seed), faults)


def test_three_bodies_are_tracked_accurately_despite_spurious_reflections():
    left, right = frame(faults=ImageFaults(spurious=4))
    result = track_frame(RIG, left, right, GEOMS)
    assert set(result.bodies) == {"ref", "robot", "probe"} and not result.not_tracked
    for name, body in result.bodies.items():
        dt, dr = pose_error(body.T_tracker_body, POSES[name])
        assert dt < 0.25 and np.rad2deg(dr) < 0.25  # mm, deg: Polaris class
        assert body.rms_mm < 0.2 and np.linalg.det(body.T_tracker_body[:3, :3]) > 0


def test_occlusion_three_markers_still_track_two_do_not():
    # Marker indices: ref 0-3, robot 4-7, probe 8-10.
    one = ImageFaults(hidden={(0, 1)})
    result = track_frame(RIG, *frame(faults=one), GEOMS)
    assert result.bodies["ref"].markers == (0, 2, 3)
    two = ImageFaults(hidden={(0, 1), (1, 2)})
    result = track_frame(RIG, *frame(faults=two), GEOMS)
    assert "ref" not in result.bodies and "fewer than 3" in result.not_tracked["ref"]
    assert {"robot", "probe"} <= set(result.bodies)


def test_a_half_covered_marker_is_rejected_not_biased():
    result = track_frame(RIG, *frame(faults=ImageFaults(half_hidden={(0, 5)})), GEOMS)
    body = result.bodies["robot"]
    assert 1 not in body.markers  # the covered marker is dropped
    dt, _ = pose_error(body.T_tracker_body, POSES["robot"])
    assert dt < 0.3


def test_ambiguous_bodies_are_not_guessed():
    # Two copies of the 3-marker probe in view: which is "the" probe cannot be told.
    twin = pose_to_matrix(np.array([-70, -60, 1450, 0.2, 1.2, 0.1]))
    pts = np.vstack(
        [transform_points(POSES["probe"], GEOMS["probe"]), transform_points(twin, GEOMS["probe"])]
    )
    left, right = render_stereo(RIG, pts, SPHERE_DIAMETER_MM / 2, np.random.default_rng(1))
    result = track_frame(RIG, left, right, {"probe": GEOMS["probe"]})
    assert "probe" not in result.bodies and "ambiguous" in result.not_tracked["probe"]


def test_two_bodies_with_the_same_geometry_are_refused():
    with pytest.raises(InputError, match="same distance signature"):
        check_geometries({"a": GEOMS["ref"], "b": GEOMS["ref"] + 5.0})
    with pytest.raises(InputError, match="at least 3 markers"):
        check_geometries({"a": GEOMS["ref"][:2]})


def test_bad_images():
    with pytest.raises(InputError, match="NaN"):
        detect_blobs(np.full((10, 10), np.nan))
    with pytest.raises(InputError, match="2D grayscale"):
        detect_blobs(np.zeros((0, 0), np.uint8))
    empty = np.zeros((1024, 1280), np.uint8)
    assert detect_blobs(empty).shape == (0, 2)
    result = track_frame(RIG, empty, empty, GEOMS)
    assert not result.bodies and set(result.not_tracked) == set(GEOMS)


def test_triangulation_error_grows_with_distance():
    rng = np.random.default_rng(3)
    rms = []
    # A staggered layout: no two markers share an epipolar line (rows along the baseline
    # would be ambiguous for any stereo matcher).
    gx = np.tile(np.linspace(-150, 150, 8), 5) + np.repeat(np.linspace(0, 30, 5), 8)
    gy = np.linspace(-110, 110, 40)
    for z in (1000.0, 2000.0):
        pts = np.column_stack([gx, gy, np.full(40, z)])
        pts[:, :2] += rng.normal(0, 3.0, (40, 2))
        left, right = render_stereo(RIG, pts, SPHERE_DIAMETER_MM / 2, rng)
        from navigation.registration.tracking import match_stereo

        bl, br = detect_blobs(left), detect_blobs(right)
        ul, ur = RIG.left.undistort(bl), RIG.right.undistort(br)
        pairs = match_stereo(RIG, ul, ur)
        tri, _ = triangulate(RIG, ul[[i for i, _ in pairs]], ur[[j for _, j in pairs]])
        d = np.linalg.norm(tri[:, None] - pts[None], axis=2).min(axis=1)
        assert len(tri) >= 35
        rms.append(np.sqrt(np.mean(d**2)))
    assert rms[0] < 0.2 and rms[1] > rms[0]


def test_rig_file_round_trip(tmp_path):
    back = load_rig(save_rig(RIG, tmp_path / "rig.json"))
    np.testing.assert_allclose(back.fundamental(), RIG.fundamental())


def test_mirrored_points_never_give_a_reflection():
    rng = np.random.default_rng(2)
    a = rng.normal(0, 50, (6, 3))
    mirrored = a * np.array([-1.0, 1.0, 1.0])
    fit = rigid_fit(a, mirrored)
    assert np.linalg.det(fit.T[:3, :3]) == pytest.approx(1.0)
    assert fit.reflection_better
    with pytest.raises(RegistrationError, match="mirror"):
        register(
            {f"F{k}": p for k, p in enumerate(a)},
            {f"F{k}": p for k, p in enumerate(mirrored)},
            0.25,
        )


FID = np.array(PLATE_FIDUCIALS_MM)


def test_registration_residuals_tre_and_monte_carlo():
    rng = np.random.default_rng(4)
    T = pose_to_matrix(np.array([10, 20, 30, 0.3, 0.2, 0.1]))
    moving = transform_points(T, FID)
    targets = np.array([[12.0, 5.0, 0.0], [-12.0, 5.0, 40.0]])
    fle = 0.3
    sq = np.zeros(len(targets))
    trials = 600
    for _ in range(trials):
        noisy = FID + rng.normal(0, fle / np.sqrt(3), FID.shape)
        Tf = rigid_fit(noisy, moving).T
        sq += np.sum((transform_points(Tf, targets) - transform_points(T, targets)) ** 2, axis=1)
    mc = np.sqrt(sq / trials)
    np.testing.assert_allclose(predicted_tre(FID, targets, fle), mc, rtol=0.1)
    reg = register(
        {f"F{k}": p for k, p in enumerate(FID)},
        {f"F{k}": p for k, p in enumerate(moving)},
        fle,
        {"t1": targets[0], "t2": targets[1]},
    )
    np.testing.assert_allclose(reg.T_moving_fixed, T, atol=1e-9)
    assert reg.fre_mm < 1e-9 and not reg.outliers and set(reg.targets) == {"t1", "t2"}


def test_registration_refusals_and_outliers():
    fixed = {f"F{k}": p for k, p in enumerate(FID)}
    with pytest.raises(InputError, match="unmatched F7"):
        register(fixed, {k: v for k, v in fixed.items() if k != "F7"}, 0.25)
    line = {f"F{k}": np.array([k * 10.0, 0.01 * k, 0.0]) for k in range(5)}
    with pytest.raises(InputError, match="collinear"):
        register(line, line, 0.25)
    dup = dict(fixed) | {"F8": FID[0] + 0.1}
    with pytest.raises(InputError, match="distinct fiducials"):
        register(dup, dup, 0.25)
    with pytest.raises(InputError, match="at least 3"):
        register({"a": FID[0], "b": FID[1]}, {"a": FID[0], "b": FID[1]}, 0.25)
    metres = {k: v / 1000.0 for k, v in fixed.items()}  # the pointer's software wrote metres
    with pytest.raises(InputError, match=r"moving: points: expected fiducials in mm.*metres\?"):
        register(fixed, metres, 0.25)
    moved = {k: v + np.array([10.0, -20.0, 30.0]) for k, v in fixed.items()}
    with pytest.raises(RegistrationError, match="predicted TRE"):
        register(fixed, moved, 0.25, {"far": np.array([0.0, 0.0, 900.0])}, max_tre_mm=0.5)
    with pytest.raises(InputError, match="the same file given twice"):
        register(fixed, fixed, 0.25)
    bumped = dict(fixed)
    bumped["F3"] = FID[3] + np.array([3.0, 0.0, 0.0])
    reg = register(fixed, bumped, 0.25)
    assert reg.outliers == ["F3"] and "re-localise" in reg.warnings[0]


def test_icp_refinement_recovers_a_perturbed_registration(phantom_dir):
    import trimesh

    out, _ = phantom_dir
    mesh = trimesh.load(out / "L3_outer.stl")
    T_ref_ct = pose_to_matrix(np.array([5, -10, 40, 0.2, -0.1, 0.3]))
    rng = np.random.default_rng(5)
    surface = mesh.sample(400, seed=1)
    posterior = surface[surface[:, 1] > np.percentile(surface[:, 1], 60)]  # what a probe reaches
    points_ref = transform_points(T_ref_ct, posterior) + rng.normal(0, 0.1, posterior.shape)
    start = T_ref_ct @ pose_to_matrix(np.array([1.0, -0.8, 0.6, 0.02, -0.015, 0.01]))
    refined, rmse = refine_with_surface(start, points_ref, mesh.vertices, mesh.faces)
    before = pose_error(start, T_ref_ct)
    after = pose_error(refined, T_ref_ct)
    assert after[0] < 0.3 * before[0] and rmse < 0.5  # mm: 0.1 mm point noise + sampling


@pytest.fixture(scope="module")
def scene_and_plan(robot):
    as_built = make_as_built(robot, 5)
    T_tracker_ref = pose_to_matrix(np.array([0, 50, 1500, 0.2, 0.1, 3.0]))
    T_ref_ct = pose_to_matrix(np.array([10, -20, -100, 0.1, -0.2, 0.3]))
    traj = Trajectory("L3 left", np.array([13.0, 20, 0]), np.array([9, -5, 0.0]), Screw(6.0, 25.0))
    start = goal_guide_ct(traj, 20.0) @ pose_to_matrix(np.array([5, -4, -8, 0.05, 0.06, 0.1]))
    scene = place_robot_over(robot, as_built, start, T_tracker_ref, T_ref_ct)
    return scene, traj


def test_guidance_with_an_exact_model_is_exact(scene_and_plan):
    scene, traj = scene_and_plan
    truth = scene.as_built.truth
    model = tool_fixed(scene.nominal, truth)
    rng = np.random.default_rng(0)
    q0 = np.zeros(6)
    cmd = command_for(
        model, q0, scene.tracked(q0, rng), scene.T_ref_ct, scene.T_robot_marker_guide, traj
    )
    after = measure_alignment(
        scene.tracked(cmd.q_mm, rng), scene.T_ref_ct, scene.T_robot_marker_guide, traj
    )
    assert after.entry_error_mm < 1e-6 and after.angle_error_deg < 1e-6
    # The tracker's view agrees with the room's truth.
    true = scene.true_guide_ct(cmd.q_mm, rng)
    np.testing.assert_allclose(true[:3, 3], after.tip_ct, atol=1e-9)


def test_nominal_model_errs_and_one_tracked_correction_fixes_most(scene_and_plan):
    scene, traj = scene_and_plan
    rng = np.random.default_rng(0)
    q0 = np.zeros(6)
    T_rmg = scene.T_robot_marker_guide
    cmd = command_for(scene.nominal, q0, scene.tracked(q0, rng), scene.T_ref_ct, T_rmg, traj)
    first = measure_alignment(scene.tracked(cmd.q_mm, rng), scene.T_ref_ct, T_rmg, traj)
    fix = command_for(
        scene.nominal, cmd.q_mm, scene.tracked(cmd.q_mm, rng), scene.T_ref_ct, T_rmg, traj
    )
    second = measure_alignment(scene.tracked(fix.q_mm, rng), scene.T_ref_ct, T_rmg, traj)
    assert first.entry_error_mm > 0.1
    assert second.entry_error_mm < 0.25 * first.entry_error_mm
    assert second.angle_error_deg < 0.25 * first.angle_error_deg


def test_unreachable_trajectory_is_refused(scene_and_plan):
    scene, traj = scene_and_plan
    steep = Trajectory(
        "steep", traj.entry_ct, traj.entry_ct + 25 * np.array([0.8, -0.6, 0.0]), traj.screw
    )
    rng = np.random.default_rng(0)
    with pytest.raises(UnreachableError, match="unreachable"):
        command_for(
            scene.nominal,
            np.zeros(6),
            scene.tracked(np.zeros(6), rng),
            scene.T_ref_ct,
            scene.T_robot_marker_guide,
            steep,
        )


def test_identify_uses_each_point_once():
    pts = np.vstack(
        [
            transform_points(POSES["ref"], GEOMS["ref"]),
            transform_points(POSES["robot"], GEOMS["robot"]),
        ]
    )
    bodies, missing = identify(pts, {"ref": GEOMS["ref"], "robot": GEOMS["robot"]})
    assert not missing and len(set(bodies["ref"].markers)) == 4


def test_roundness_filter_keeps_discs_and_drops_streaks():
    """A marker seen whole is a disc; an elongated blob (a smeared or partly covered sphere,
    a reflection off an instrument) is dropped, not given a biased centre."""
    import cv2

    from navigation.registration.tracking import MIN_ROUNDNESS, detect_blobs

    img = np.full((200, 300), 10, np.uint8)
    cv2.circle(img, (60, 100), 12, 230, -1)
    cv2.ellipse(img, (200, 100), (20, 8), 30.0, 0, 360, 230, -1)  # axis ratio 0.4
    cv2.ellipse(img, (250, 40), (12, 11), 0.0, 0, 360, 230, -1)  # ratio 0.92: round enough
    found = detect_blobs(img)
    assert len(found) == 2
    np.testing.assert_allclose(found[np.argmin(found[:, 0])], [60, 100], atol=0.05)  # px
    assert not np.any(np.linalg.norm(found - [200, 100], axis=1) < 5.0)
    assert 0.4 < MIN_ROUNDNESS < 0.92


def test_the_one_rigid_fit_batched_is_each_sets_fit_and_never_a_reflection():
    """Issue 24: calibration's fixture fit and navigation's paired-point fit are one function
    (common.geometry.kabsch); a batch gives each set's own fit, a mirror set a proper
    rotation with sign -1."""
    from scipy.spatial.transform import Rotation

    from calibration.measurement import fit_fixture_pose
    from common.geometry import kabsch

    rng = np.random.default_rng(4)
    design = rng.normal(size=(4, 3)) * 40.0
    R_true = Rotation.random(6, random_state=5).as_matrix()
    t_true = rng.normal(size=(6, 3)) * 100.0
    measured = np.einsum("nij,bj->nbi", R_true, design) + t_true[:, None]
    measured += rng.normal(size=measured.shape) * 0.01
    R, t, _, sign = kabsch(np.broadcast_to(design, measured.shape), measured)
    np.testing.assert_allclose(R, R_true, atol=1e-3)
    np.testing.assert_allclose(t, t_true, atol=0.05)
    assert np.all(sign == 1.0)
    for k in range(6):
        one = rigid_fit(design, measured[k])
        np.testing.assert_allclose(one.T[:3, :3], R[k], atol=1e-12)
        np.testing.assert_allclose(fit_fixture_pose(design, measured)[k], one.T, atol=1e-9)
    mirror = design * np.array([1.0, 1.0, -1.0])
    R_m, _, _, sign_m = kabsch(mirror, measured[0])
    assert sign_m == -1.0 and np.isclose(np.linalg.det(R_m), 1.0)
    assert rigid_fit(mirror, measured[0]).reflection_better
