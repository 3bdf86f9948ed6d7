"""Measurement scheme, error model, identifiability and identification on simulated data."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib_helpers import load, simulate
from calibration.error_model import (
    analytic_jacobian,
    motion_model,
    numerical_jacobian,
    predicted_fixture_motion,
)
from calibration.identifiability import analyse, gauge_report, identifiable_fraction
from calibration.identify import identify_lm, identify_pso
from calibration.measurement import fixture_frame
from calibration.pipeline import build_data, calibrate
from calibration.poses import cones, optimal_poses, paper_poses, pose_set_quality, union_jack
from calibration.pso import particle_swarm
from robot.limits import limit_state
from robot.transforms import invert_transform, pose_error, pose_to_matrix, transform_points
from robot.workspace import workspace_samples


@pytest.fixture(scope="module")
def paper(robot):
    return paper_poses(robot)


def test_paper_pattern_is_24_translations_and_36_cone_orientations(robot, paper):
    uj, cn = union_jack(robot), cones(robot)
    assert uj.shape == (24, 6) and cn.shape == (36, 6)
    np.testing.assert_allclose(uj[:, 2:], 0.0)  # in the platform plane
    assert len(set(np.round(np.arctan2(uj[:, 1], uj[:, 0]), 6))) == 8
    assert len(set(np.round(np.linalg.norm(uj[:, :2], axis=1), 6))) == 3
    np.testing.assert_allclose(cn[:, :3], 0.0)
    tilt = np.rad2deg(np.arccos(pose_to_matrix(cn)[:, 2, 2]))
    np.testing.assert_allclose(np.unique(np.round(tilt, 6)), [6.0, 12.0, 18.0])
    assert limit_state(robot, pose_to_matrix(paper)).ok.all()


def test_fixture_frame_definition():
    balls = np.array([[10.0, 5.0, 1.0], [90.0, 5.0, 1.0], [40.0, 65.0, 1.0]])
    T = fixture_frame(balls)
    np.testing.assert_allclose(T[:3, 3], balls[0])
    np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-15)


def test_measured_motion_equals_commanded_for_a_perfect_robot(robot, paper, tmp_path):
    """A robot built exactly to its design, noise-free tracker: eqs. 2-10 return the commands."""
    from calibration.formats import write_measurements, write_poses
    from phantoms.as_built import AsBuiltRobot, UnmodeledErrors
    from phantoms.calibration_bench import run_bench
    from phantoms.laser_tracker import LaserTracker, random_placement

    rng = np.random.default_rng(0)
    tracker = LaserTracker(random_placement(rng).T_laser_base, 0.0, 0.0)
    bench = run_bench(robot, AsBuiltRobot(robot, UnmodeledErrors()), tracker, paper, rng)
    write_poses(tmp_path / "p.csv", bench.pose_id, bench.pose)
    write_measurements(tmp_path / "m.csv", bench.rows, decimals=10)
    _, measured, _, _ = build_data(robot, *load(tmp_path / "p.csv", tmp_path / "m.csv"))
    dt, dr = pose_error(measured.Y, pose_to_matrix(paper[1:]))
    assert dt.max() < 1e-8 and dr.max() < 1e-10  # mm, rad (CSV rounding to 1e-10 mm)


def test_scheme_equals_direct_composition(robot):
    """Paper eq. 5 and 10 written out against the 4x4 chain inv(N) inv(A) A' N."""
    rng = np.random.default_rng(4)
    T_laser_fixture = pose_to_matrix(
        np.column_stack([rng.uniform(-500, 500, (2, 3)), rng.uniform(-1, 1, (2, 3))])
    )
    balls = np.stack([transform_points(T, robot.fixture_balls) for T in T_laser_fixture])
    A, A2 = fixture_frame(balls)
    N = robot.params.T_fixture_platform()
    R_AB, P_AB = N[:3, :3], N[:3, 3]
    # eq. 5: R_BB' = R_AB^-1 R_OA^-1 R_OA' R_A'B'
    R = R_AB.T @ A[:3, :3].T @ A2[:3, :3] @ R_AB
    # eq. 10: P_BB' = R_OB^-1 (P_OA' + R_OA' P_A'B' - P_OA - R_OA P_AB)
    R_OB = A[:3, :3] @ R_AB
    P = R_OB.T @ (A2[:3, 3] + A2[:3, :3] @ P_AB - A[:3, 3] - A[:3, :3] @ P_AB)
    Y = invert_transform(N) @ invert_transform(A) @ A2 @ N
    np.testing.assert_allclose(Y[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(Y[:3, 3], P, atol=1e-9)
    np.testing.assert_allclose(T_laser_fixture[0], A, atol=1e-9)


def test_numerical_jacobian_matches_analytic(perturbed_robot, paper, robot):
    model = motion_model(robot, paper[1:])
    for extended in (False, True):
        Jn = numerical_jacobian(perturbed_robot, model, extended)
        Ja = analytic_jacobian(perturbed_robot, model, extended)
        assert Ja.shape == (60, 6, 54 if extended else 48)
        np.testing.assert_allclose(Jn, Ja, rtol=0, atol=1e-6)  # mm/mm, rad/mm, ... per unit


def test_rank_is_36_and_the_12_gauge_directions_are_named(perturbed_robot, paper, robot):
    J = analytic_jacobian(perturbed_robot, motion_model(robot, paper[1:]))
    ident = analyse(J)
    assert ident.rank == 36 and ident.gauge.shape == (48, 12)
    assert ident.singular_values[36] < 1e-9 * ident.singular_values[0]
    report = gauge_report(ident, perturbed_robot.params.to_vector())
    assert len(report) == 12
    assert all(frac > 1 - 1e-6 for _, frac in report)
    assert "base joints" in report[0][0] and "fixture" in report[-1][0]
    fractions = identifiable_fraction(ident, False)
    assert all(fractions[f"l0_{i}_mm"] > 1 - 1e-9 for i in range(1, 7))  # leg offsets alone
    assert fractions["b1_x_mm"] < 0.99  # a base joint trades against the base frame
    ext = analyse(analytic_jacobian(perturbed_robot, motion_model(robot, paper[1:]), True))
    assert ext.rank == 42


def test_optimal_poses_beat_the_paper_pattern_on_o1(robot, paper):
    opt = optimal_poses(robot, 60, candidates=600, seed=1)
    assert opt.shape == (61, 6) and np.allclose(opt[0], 0)
    assert limit_state(robot, pose_to_matrix(opt)).ok.all()
    rank_p, o1_p, cond_p = pose_set_quality(robot, paper)
    rank_o, o1_o, cond_o = pose_set_quality(robot, opt)
    assert rank_p == rank_o == 36
    assert o1_o > 1.5 * o1_p and cond_o < cond_p


def fresh_motions(truth, identified, nominal, n=40):
    pose, _ = workspace_samples(nominal, n, np.random.default_rng(77))
    model = motion_model(nominal, pose)
    return predicted_fixture_motion(truth, model), predicted_fixture_motion(identified, model)


def test_noise_free_recovery_of_gauge_invariant_motions(robot, paper, tmp_path):
    truth, p, m = simulate(robot, paper, tmp_path, seed=12, noise=False)
    data, _, _, _ = build_data(robot, *load(p, m))
    data = dataclasses.replace(data, pose_sigma=np.full(6, 1e-3))
    fit = identify_lm(robot, data, robust=False)
    M_true, M_fit = fresh_motions(truth.truth, fit.robot, robot)
    dt, dr = pose_error(M_true, M_fit)
    assert dt.max() < 1e-6 and dr.max() < 1e-6  # mm, rad on poses never measured
    # The parameters themselves differ from the truth by a gauge motion only.
    diff = fit.robot.params.to_vector() - truth.truth.params.to_vector()
    assert np.abs(diff).max() > 1e-3


def test_noisy_lm_reaches_the_noise_floor(robot, paper, tmp_path):
    _, p, m = simulate(robot, paper, tmp_path, seed=3)
    out = calibrate(robot, *load(p, m), method="lm", folds=4, try_extended=False)
    rms = lambda a: float(np.sqrt(np.mean(a**2)))  # noqa: E731
    assert rms(out.heldout_after_mm) < 0.1 * rms(out.heldout_before_mm)
    assert rms(out.heldout_after_mm) < 3.0 * out.noise_tip_mm


def test_lm_is_robust_to_an_outlier_pose(robot, paper, tmp_path):
    from calibration.formats import read_measurements

    truth, p, m = simulate(robot, paper, tmp_path, seed=8)
    shots = read_measurements(m)
    balls = shots.balls.copy()
    balls[10] += np.array([0.8, -0.5, 0.3])  # the whole fixture bumped: distances unchanged
    shots = dataclasses.replace(shots, balls=balls)
    from calibration.formats import read_poses

    data, _, _, _ = build_data(robot, read_poses(p), shots)
    robust = identify_lm(robot, data, robust=True)
    plain = identify_lm(robot, data, robust=False)
    M_true, M_r = fresh_motions(truth.truth, robust.robot, robot)
    _, M_p = fresh_motions(truth.truth, plain.robot, robot)
    err_r = pose_error(M_true, M_r)[0].max()
    err_p = pose_error(M_true, M_p)[0].max()
    assert err_r < 0.5 * err_p


def test_pso_solves_a_small_convex_problem():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20, 4))
    x_true = np.array([0.5, -1.0, 0.25, 2.0])
    b = A @ x_true
    result = particle_swarm(
        lambda X: np.linalg.norm(b - X @ A.T, axis=1),
        -np.full(4, 3.0),
        np.full(4, 3.0),
        rng,
        particles=40,
        iterations=400,
    )
    np.testing.assert_allclose(result.x, x_true, atol=1e-4)
    assert np.all(np.diff(result.history) <= 0)


def test_pso_loop_reduces_the_error(robot, paper, tmp_path):
    from calibration.validation import model_errors, tool_tip_fixture

    _, p, m = simulate(robot, paper, tmp_path, seed=4)
    data, _, _, _ = build_data(robot, *load(p, m))
    fit = identify_pso(
        robot, data, np.random.default_rng(1), particles=40, iterations=300, max_loops=3
    )
    tip = tool_tip_fixture(robot)
    before = model_errors(robot, data, tip)[0]
    after = model_errors(fit.robot, data, tip)[0]
    assert np.sqrt(np.mean(after**2)) < 0.5 * np.sqrt(np.mean(before**2))
    assert fit.cost_history[-1] < fit.cost_history[0]


def in_fixture_frame(robot, T_A_A2):
    """The same physical robot and fixture, its balls and fixture transform written in another
    frame A2 (given in the ball-ordered frame A), as a CMM report would write them."""
    from robot.transforms import matrix_to_pose

    inv = invert_transform(T_A_A2)
    N2 = inv @ robot.params.T_fixture_platform()
    pose = matrix_to_pose(N2)
    params = dataclasses.replace(robot.params, fixture_euler_zyx=pose[3:], fixture_offset=pose[:3])
    moved = robot.with_params(params)
    return dataclasses.replace(moved, fixture_balls=transform_points(inv, robot.fixture_balls))


@pytest.mark.parametrize("frame", ["ball-ordered", "centroid", "turned 90 deg"])
def test_balls_in_any_frame_give_the_same_accuracy(robot, paper, tmp_path, frame):
    centroid = robot.fixture_balls.mean(axis=0)
    G = {
        "ball-ordered": np.eye(4),
        "centroid": pose_to_matrix(np.array([*centroid, 0.4, -0.2, 0.3])),
        "turned 90 deg": pose_to_matrix(np.array([*centroid, np.pi / 2, 0.0, 0.0])),
    }[frame]
    nominal = in_fixture_frame(robot, G)
    truth, p, m = simulate(nominal, paper, tmp_path, seed=21)
    data, _, _, _ = build_data(nominal, *load(p, m))
    fit = identify_lm(nominal, data)
    M_true, M_fit = fresh_motions(truth.truth, fit.robot, nominal)
    dt, dr = pose_error(M_true, M_fit)
    # Workspace poses never measured: the calibrated accuracy of the ball-ordered frame
    # (about 0.03 mm), whatever frame the balls are written in.
    assert np.sqrt(np.mean(dt**2)) < 0.06 and np.degrees(dr).max() < 0.1


@pytest.mark.slow  # a statistical study of many calibrations (8-15 CPU-s)
def test_uncertainty_matches_a_monte_carlo_of_the_simulator(robot, paper, tmp_path):
    """Parameter SDs and tool-point SDs from one session's noise propagation against the
    spread of 40 calibrations of the same robot with fresh tracker noise: within 20 %; the
    residual-only covariance (which ignores the shared home) is several times too small."""
    from calibration.error_model import full_vector
    from calibration.formats import read_measurements, read_poses, write_measurements, write_poses
    from calibration.uncertainty import propagate
    from phantoms.as_built import make_as_built
    from phantoms.calibration_bench import run_bench
    from phantoms.laser_tracker import random_placement

    as_built = make_as_built(robot, 5)
    tracker = random_placement(np.random.default_rng(105))
    ws, _ = workspace_samples(robot, 40, np.random.default_rng(7))
    wsm = motion_model(robot, ws)
    tip_f = transform_points(robot.params.T_fixture_platform(), robot.guide.tip_platform[None])[0]
    thetas, tips = [], []
    for k in range(40):
        bench = run_bench(robot, as_built, tracker, paper, np.random.default_rng(1000 + k))
        p = write_poses(tmp_path / "p.csv", bench.pose_id, bench.pose)
        m = write_measurements(tmp_path / "m.csv", bench.rows)
        shots = read_measurements(m)
        data, measured, _, _ = build_data(robot, read_poses(p), shots)
        fit = identify_lm(robot, data)
        thetas.append(full_vector(fit.robot, False))
        M = predicted_fixture_motion(fit.robot, wsm)
        tips.append(np.einsum("kij,j->ki", M[:, :3, :3], tip_f) + M[:, :3, 3])
        if k == 0:
            rows = {int(q): i for i, q in enumerate(shots.pose_id)}
            balls = shots.balls[[rows[int(q)] for q in data.pose_id]]
            u = propagate(
                robot, fit.robot, data, shots.balls[rows[0]], balls, measured.ball_sigma_mm, wsm
            )
            old = fit.parameter_sd
    mc = np.array(thetas).std(axis=0)
    used = mc > 1e-6
    assert np.median(u.parameter_sd[used] / mc[used]) == pytest.approx(1.0, abs=0.2)
    mc_tip = np.sqrt(np.sum(np.array(tips).var(axis=0), axis=1))
    assert np.median(u.tip_sd_mm / mc_tip) == pytest.approx(1.0, abs=0.2)
    assert np.median(old[used] / mc[used]) < 0.6  # the residual-only covariance
    assert u.combination_correlation.shape == (36, 36)
    np.testing.assert_allclose(np.diag(u.combination_correlation), 1.0)


def _unc(ws_sd, cal_sd):
    from calibration.uncertainty import Uncertainty

    return Uncertainty(np.zeros(3), np.eye(2), np.asarray(ws_sd), np.asarray(cal_sd), 10)


def test_model_inadequacy_is_the_residuals_excess_over_noise_and_parameters():
    from calibration.uncertainty import (
        INADEQUACY,
        INDEPENDENT,
        KFOLD,
        NOISE,
        tool_point_uncertainty,
    )

    # Residual RMS 0.05 mm, floor 0.03 mm, no parameter spread: inadequacy 0.04 mm exactly.
    u = _unc([0.0, 0.0], [0.0, 0.0])
    r = np.full(40, 0.05)
    tp = tool_point_uncertainty(u, r, 0.03, INDEPENDENT)
    assert tp.inadequacy_mm == pytest.approx(0.04, abs=1e-12)
    assert tp.expected_rms_mm == pytest.approx(0.03) and tp.dominant == INADEQUACY
    # The fitted model's own spread is part of the residual too.
    u = _unc([0.02, 0.02], [0.01, 0.01])
    tp = tool_point_uncertainty(u, r, 0.03, INDEPENDENT)
    assert tp.inadequacy_mm == pytest.approx(np.sqrt(0.05**2 - 0.03**2 - 0.02**2), abs=1e-12)
    np.testing.assert_allclose(tp.total_mm, np.sqrt(0.02**2 + tp.inadequacy_mm**2))
    # k-fold: a fold's model carries k/(k-1) of the full fit's variance at the calibration
    # poses, and the excess grows by the workspace-to-calibration variance ratio (here 4).
    tp = tool_point_uncertainty(u, r, 0.03, KFOLD, folds=5)
    excess = 0.05**2 - 0.03**2 - 0.01**2 * 5 / 4
    assert tp.extrapolation == pytest.approx(4.0)
    assert tp.inadequacy_mm == pytest.approx(np.sqrt(4.0 * excess), abs=1e-12)
    # Residuals at the noise: no inadequacy (never a negative variance), noise dominates.
    tp = tool_point_uncertainty(u, np.full(40, 0.02), 0.03, KFOLD, folds=5)
    assert tp.inadequacy_mm == 0.0 and tp.dominant == NOISE
    np.testing.assert_allclose(tp.total_mm, u.tip_sd_mm)
    # A workspace inside the calibration poses is not scaled down.
    tp = tool_point_uncertainty(_unc([0.01], [0.02]), r, 0.03, KFOLD, folds=5)
    assert tp.extrapolation == 1.0
    with pytest.raises(ValueError, match="folds"):
        tool_point_uncertainty(u, r, 0.03, KFOLD)
    with pytest.raises(ValueError, match="source"):
        tool_point_uncertainty(u, r, 0.03, "guess")


@pytest.mark.slow  # a statistical study of many calibrations (8-15 CPU-s)
def test_reported_uncertainty_matches_the_true_error_with_unmodeled_errors():
    """The typical unmodeled errors, 6 robots calibrated on 40 optimal poses: the reported
    tool-point uncertainty is the RMS of the true error at the report's workspace poses within
    30 % (the propagated noise alone is under a fifth of it); benchmarks.bench_uncertainty
    runs all three regimes and both pose designs."""
    from workflow.study.uncertainty_trial import uncertainty_trial

    rows = [uncertainty_trial(("typical", "optimal", 700 + k)) for k in range(6)]
    true = np.sqrt(np.mean([r["true"] for r in rows]))
    assert 0.05 < true < 0.3  # mm: the regime is the one the issue names
    assert np.sqrt(np.mean([r["kfold"] for r in rows])) / true == pytest.approx(1.0, abs=0.3)
    assert np.sqrt(np.mean([r["validation"] for r in rows])) / true == pytest.approx(1.0, abs=0.3)
    assert np.sqrt(np.mean([r["propagated"] for r in rows])) / true < 0.2


def test_iso9283_accuracy_and_repeatability_formulas():
    from calibration.iso9283 import accuracy_repeatability, cube_points

    pts = cube_points(10.0)
    assert pts.shape == (5, 3) and np.allclose(pts[0], 0)
    np.testing.assert_allclose(np.abs(pts[1:]), 8.0)  # 80 % toward the diagonal plane's corners
    rng = np.random.default_rng(0)
    bias = np.array([0.3, 0.0, -0.4])
    attained = pts[:, None, :] + bias + rng.normal(0, 0.01, (5, 30000, 3))
    ap, rp = accuracy_repeatability(pts, attained)
    np.testing.assert_allclose(ap, 0.5, atol=1e-3)  # |bias|
    # l = |N(0, 0.01^2 I3)|: Maxwell mean 0.01 sqrt(8/pi), SD 0.01 sqrt(3 - 8/pi).
    expected = 0.01 * (np.sqrt(8 / np.pi) + 3 * np.sqrt(3 - 8 / np.pi))
    np.testing.assert_allclose(rp, expected, rtol=0.02)


def test_a_four_ball_fixture_calibrates_like_three(robot, paper, tmp_path):
    """A fixture with a fourth ball (CMM frame): every ball fitted, ball 4 read from the file."""
    fourth = robot.fixture_balls.mean(axis=0) + np.array([5.0, -12.0, 30.0])
    four = dataclasses.replace(robot, fixture_balls=np.vstack([robot.fixture_balls, fourth]))
    truth, p, m = simulate(four, paper, tmp_path, seed=21)
    assert "4," in (tmp_path / "measurements.csv").read_text()
    data, measured, _, _ = build_data(four, *load(p, m))
    assert not measured.excluded
    fit = identify_lm(four, data)
    M_true, M_fit = fresh_motions(truth.truth, fit.robot, four)
    dt, _ = pose_error(M_true, M_fit)
    assert np.sqrt(np.mean(dt**2)) < 0.06  # mm, as with three balls
    # Measurements of a fourth ball against a three-ball fixture are refused.
    from calibration.pipeline import build_data as bd
    from common.errors import InputError

    with pytest.raises(InputError, match="ball numbers 1 to 3"):
        bd(robot, *load(p, m))
    from robot.formats import load_robot, save_robot

    back = load_robot(save_robot(four, tmp_path / "four.json"))
    np.testing.assert_array_equal(back.fixture_balls, four.fixture_balls)


def test_cross_validation_never_trains_on_the_poses_it_holds_out(
    robot, paper, tmp_path, monkeypatch
):
    """Each fold is identified on the other folds only and every pose is held out exactly once:
    a fold that trained on all poses would report in-sample errors as held-out ones (and the
    accuracy figures would still look plausible)."""
    import calibration.pipeline as pipeline

    _, p, m = simulate(robot, paper, tmp_path, seed=4)
    data, _, _, _ = build_data(robot, *load(p, m))
    trained: list[set[int]] = []
    real_fit = pipeline._fit

    def spy(method, nominal, train, *args):
        trained.append(set(train.pose_id.tolist()))
        return real_fit(method, nominal, train, *args)

    monkeypatch.setattr(pipeline, "_fit", spy)
    before, after, _, _ = pipeline.cross_validate("lm", robot, data, 4, False, 0, {})
    poses = set(data.pose_id.tolist())
    held = [poses - t for t in trained]
    assert len(trained) == 4 and all(held)
    assert set().union(*held) == poses and sum(len(h) for h in held) == len(poses)
    assert np.isfinite(after).all() and np.median(after) < 0.2 * np.median(before)
