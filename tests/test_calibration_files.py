"""The calibration CSVs and commands: every bad input the issue names, and the end-to-end run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib_helpers import load, simulate
from calibration.formats import read_measurements, read_poses
from calibration.identify import identify_lm
from calibration.pipeline import build_data
from calibration.poses import paper_poses
from common.errors import InputError
from robot.formats import load_robot
from workflow.cli import main


@pytest.fixture(scope="module")
def bench(robot, tmp_path_factory):
    folder = tmp_path_factory.mktemp("bench")
    truth, p, m = simulate(robot, paper_poses(robot), folder, seed=21)
    return truth, p, m


def lines(path):
    return path.read_text().splitlines()


def write(tmp_path, name, text_lines):
    path = tmp_path / name
    path.write_text("\n".join(text_lines) + "\n")
    return path


def test_missing_home_pose(tmp_path, bench):
    _, p, _ = bench
    rows = [line for line in lines(p) if not line.startswith("0,")]
    with pytest.raises(InputError, match="home pose with pose_id 0"):
        read_poses(write(tmp_path, "p.csv", rows))


def test_missing_balls_exclude_the_pose(robot, tmp_path, bench):
    _, p, m = bench
    rows = [
        ln
        for ln in lines(m)
        if not (ln.startswith("5,2,") or ln.startswith("7,1,") or ln.startswith("7,3,"))
    ]
    _, measured, _, _ = build_data(
        robot, read_poses(p), read_measurements(write(tmp_path, "m.csv", rows))
    )
    reasons = {e.pose_id: e.reason for e in measured.excluded}
    assert reasons[5] == "ball 2 missing" and reasons[7] == "ball 1 and 3 missing"
    assert 5 not in measured.pose_id and 6 in measured.pose_id


@pytest.mark.parametrize(
    ("bad", "needle"),
    [("abc", "x_mm: expected a number, got 'abc'"), ("nan", "x_mm: expected a finite number")],
)
def test_text_or_nan_in_a_number_column(tmp_path, bench, bad, needle):
    _, _, m = bench
    rows = lines(m)
    parts = rows[4].split(",")
    parts[2] = bad
    rows[4] = ",".join(parts)
    path = write(tmp_path, "m.csv", rows)
    with pytest.raises(InputError) as err:
        read_measurements(path)
    assert f"{path}:5" in str(err.value) and needle in str(err.value)


def test_text_in_a_pose_column(tmp_path, bench):
    _, p, _ = bench
    rows = lines(p)
    parts = rows[3].split(",")
    parts[4] = "ten"
    rows[3] = ",".join(parts)
    with pytest.raises(InputError, match=r"p.csv:4: alpha_deg: expected a number"):
        read_poses(write(tmp_path, "p.csv", rows))


def test_duplicates_are_repeated_shots_only_for_the_same_pose_and_ball(tmp_path, bench):
    _, p, m = bench
    shots = read_measurements(m)
    assert np.all(shots.shots == 3)  # three shots per (pose, ball) averaged
    rows = lines(m)
    pid, ball, *xyz = rows[1].split(",")
    another = ",".join([pid, ball, *(f"{float(v) + 0.002:.6f}" for v in xyz)])  # a fourth shot
    more = read_measurements(write(tmp_path, "m.csv", [*rows, another]))
    assert more.shots[0, 0] == 4 and more.shots[0, 1] == 3 and more.shots[1, 0] == 3
    prow = lines(p)
    with pytest.raises(InputError, match="unique pose ids"):
        read_poses(write(tmp_path, "p.csv", [*prow, prow[2]]))


def test_a_row_pasted_twice_counts_once_and_does_not_lower_the_noise_floor(tmp_path, bench):
    _, _, m = bench
    shots = read_measurements(m)
    rows = lines(m)
    once = read_measurements(write(tmp_path, "m1.csv", [*rows, rows[1]]))
    assert (
        once.shots[0, 0] == 3 and "line 2" in once.dropped[0] and "pasted twice" in once.dropped[0]
    )
    # The whole file pasted twice: the same table as the file (and one note, not hundreds).
    twice = read_measurements(write(tmp_path, "m2.csv", rows + rows[1:]))
    assert np.array_equal(twice.balls, shots.balls, equal_nan=True)
    assert np.array_equal(twice.shots, shots.shots)
    assert len(twice.dropped) == 4 and "more repeated rows" in twice.dropped[-1]
    from calibration.data import repeatability

    def grouped(table_rows):
        out = {}
        for r in table_rows[1:]:
            pid, ball, *xyz = r.split(",")
            out.setdefault((int(pid), int(ball)), []).append([float(v) for v in xyz])
        return out

    # Counted twice, identical shots would make the tracker look more repeatable than it is.
    assert repeatability(grouped(rows + rows[1:])) < 0.9 * repeatability(grouped(rows))


def test_metres_given_as_mm(robot, tmp_path, bench):
    _, p, m = bench
    rows = lines(m)
    scaled = [rows[0]] + [
        ",".join(r.split(",")[:2] + [f"{float(v) / 1000:.9f}" for v in r.split(",")[2:]])
        for r in rows[1:]
    ]
    with pytest.raises(InputError, match=r"metres given as mm"):
        build_data(robot, read_poses(p), read_measurements(write(tmp_path, "m.csv", scaled)))


def test_mis_seated_ball_is_flagged_and_excluded(robot, tmp_path, bench):
    _, p, m = bench
    shots = read_measurements(m)
    balls = shots.balls.copy()
    balls[12, 2] += np.array([1.0, 0.0, 0.0])  # ball 3 of pose 12 sits 1 mm off
    import dataclasses

    shots = dataclasses.replace(shots, balls=balls)
    _, measured, _, _ = build_data(robot, read_poses(p), shots)
    reason = {e.pose_id: e.reason for e in measured.excluded}[12]
    assert "mis-seated" in reason and 12 not in measured.pose_id


def test_swapped_balls_are_named(robot, tmp_path, bench):
    import dataclasses

    _, p, m = bench
    shots = read_measurements(m)
    balls = shots.balls.copy()
    balls[9, [1, 2]] = balls[9, [2, 1]]
    _, measured, _, _ = build_data(robot, read_poses(p), dataclasses.replace(shots, balls=balls))
    assert "balls 2 and 3 look swapped" in {e.pose_id: e.reason for e in measured.excluded}[9]


def test_too_few_poses_is_refused_with_the_number_needed(robot, tmp_path, bench):
    _, p, m = bench
    data, _, _, _ = build_data(robot, *load(p, m))
    with pytest.raises(InputError, match=r"identifiable rank 36 \(at least 7"):
        identify_lm(robot, data.subset(np.arange(4)))


def test_measured_pose_outside_limits_is_kept_with_a_warning(robot, tmp_path, bench):
    _, p, m = bench
    rows = lines(p)
    parts = rows[5].split(",")
    parts[4] = "25.0"  # the file claims alpha 25 deg was commanded
    rows[5] = ",".join(parts)
    _, measured, _, _ = build_data(
        robot, read_poses(write(tmp_path, "p.csv", rows)), read_measurements(m)
    )
    assert 4 in measured.pose_id
    assert any("pose_id 4 is outside the robot's limits" in w for w in measured.warnings)


def test_unknown_robot_format_is_refused(tmp_path, bench, capsys):
    _, p, m = bench
    bad = tmp_path / "r.json"
    bad.write_text(json.dumps({"format": "stewart-robot/2"}))
    code = main(
        [
            "calibrate",
            "--robot",
            str(bad),
            "--poses",
            str(p),
            "--measurements",
            str(m),
            "--out",
            str(tmp_path / "c.json"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "format: expected 'stewart-robot/1'" in err
    assert not (tmp_path / "c.json").exists()


def test_simulate_and_calibrate_commands_end_to_end(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate-calibration", "--out", str(out), "--seed", "4"]) == 0
    for name in ("poses.csv", "measurements.csv", "truth.json"):
        assert (out / name).exists()
    assert len(lines(out / "poses.csv")) == 62  # header + home + 24 + 36
    truth = load_robot(out / "truth.json")
    code = main(
        [
            "calibrate",
            "--poses",
            str(out / "poses.csv"),
            "--measurements",
            str(out / "measurements.csv"),
            "--out",
            str(tmp_path / "C.json"),
            "--report",
            str(tmp_path / "report"),
            "--folds",
            "3",
        ]
    )
    stdout = capsys.readouterr().out
    assert code == 0 and "held-out tool-tip error" in stdout
    calibrated = load_robot(tmp_path / "C.json")
    block = json.loads((tmp_path / "C.json").read_text())["calibration"]
    assert block["rank"] == 36 and len(block["poses_used"]) == 60
    assert block["convergence"]["converged"] and block["convergence"]["evaluations"] > 1
    assert block["fit_check"]["passed"] and block["fit_check"]["noise_ratio"] < 100
    assert len(block["data_sha256"]) == 64
    after, before = (block["heldout_tip_error_mm"][k]["rms"] for k in ("after", "before"))
    assert after < 0.1 * before
    assert set(block["parameter_sd"]) >= {"l0_1_mm", "fixture_n3_mm"}
    assert (tmp_path / "report" / "report.md").exists()
    assert (tmp_path / "report" / "translation_error.png").stat().st_size > 10_000
    # A robot with no unmodeled errors: the propagated noise is the uncertainty, and the
    # report says so (the other case: test_independent_validation_beside_the_kfold).
    u = block["uncertainty"]
    assert u["dominant"] == "measurement noise" and u["inadequacy_source"].startswith("k-fold")
    assert u["model_inadequacy_mm"] < u["propagated_sd_mm"]["mean"]
    assert u["tool_point_sd_mm"]["mean"] >= u["propagated_sd_mm"]["mean"]
    assert "**measurement noise dominates.**" in (tmp_path / "report" / "report.md").read_text()
    assert "measurement noise dominates" in stdout
    # The calibrated guide tube stays on the tool interface (the gauge-invariant definition):
    # in the calibrated fixture frame it sits where the design put it.
    from calibration.validation import tool_tip_fixture
    from robot.default import default_robot
    from robot.transforms import transform_points

    tip_cal = transform_points(
        calibrated.params.T_fixture_platform(), calibrated.guide.tip_platform[None]
    )[0]
    np.testing.assert_allclose(tip_cal, tool_tip_fixture(default_robot()), atol=1e-9)
    assert np.abs(calibrated.params.to_vector() - truth.params.to_vector()).max() > 0


def _edit_poses(path, out, column_fn):
    """A copy of poses.csv with some columns rewritten (the ways files get wrong)."""
    rows = lines(path)
    header = rows[0].split(",")
    fixed = [rows[0]]
    for row in rows[1:]:
        cells = row.split(",")
        for c, fn in column_fn.items():
            k = header.index(c)
            cells[k] = repr(float(fn(float(cells[k]))))
        fixed.append(",".join(cells))
    out.write_text("\n".join(fixed) + "\n")
    return out


@pytest.mark.parametrize(
    ("case", "words"),
    [
        ("radians", "angles in radians"),
        ("metres", "poses in metres"),
        ("mislabelled", "mislabelled"),
    ],
)
def test_a_model_that_does_not_fit_is_refused_with_its_cause(tmp_path, bench, capsys, case, words):
    _, p, m = bench
    if case == "radians":
        poses = _edit_poses(
            p, tmp_path / "p.csv", dict.fromkeys(("alpha_deg", "beta_deg", "gamma_deg"), np.deg2rad)
        )
    elif case == "metres":
        poses = _edit_poses(
            p, tmp_path / "p.csv", dict.fromkeys(("x_mm", "y_mm", "z_mm"), lambda v: v / 1000.0)
        )
    else:  # two poses' commands exchanged
        rows = lines(p)
        a, b = rows[6].split(",", 1), rows[12].split(",", 1)
        rows[6], rows[12] = f"{a[0]},{b[1]}", f"{b[0]},{a[1]}"
        poses = write(tmp_path, "p.csv", rows)
    out = tmp_path / "C.json"
    args = ["calibrate", "--poses", str(poses), "--measurements", str(m), "--out", str(out)]
    assert main([*args, "--folds", "3"]) == 2
    err = capsys.readouterr().err
    assert "does not fit" in err and words in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_a_swarm_that_makes_no_progress_is_not_written_as_calibrated(tmp_path, bench, capsys):
    """Issue 19: ``--pso-iterations 0`` "converged" on the nominal robot and wrote it as the
    calibrated one. Now 0 is refused at the parser, and a swarm that leaves the held-out
    error where the nominal model had it (far above the noise) is refused, not written."""
    _, p, m = bench
    out = tmp_path / "c.json"
    args = ["calibrate", "--poses", str(p), "--measurements", str(m), "--out", str(out)]
    capsys.readouterr()
    assert main([*args, "--method", "pso", "--pso-iterations", "0"]) == 2
    assert "--pso-iterations" in capsys.readouterr().err
    tiny = ["--method", "pso", "--pso-particles", "2", "--pso-iterations", "1", "--folds", "2"]
    assert main([*args, *tiny]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "made no progress" in err[0] and not out.exists()


def test_balls_closer_than_10_mm_are_refused(tmp_path, capsys):
    from robot.default import default_robot
    from robot.formats import save_robot

    save_robot(default_robot(), tmp_path / "r.json")
    data = json.loads((tmp_path / "r.json").read_text())
    balls = data["fixture"]["balls_mm"]
    balls[1] = [balls[0][0] + 6.0, balls[0][1], balls[0][2]]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="at least 10 mm apart"):
        load_robot(tmp_path / "bad.json")


def test_shots_are_checked_before_they_are_averaged(robot, tmp_path, bench):
    _, p, m = bench
    rows = lines(m)
    header = rows[0].split(",")
    col = {c: header.index(c) for c in header}
    # One shot of pose 7, ball 2 is 0.5 mm off: dropped, the pose kept.
    off = []
    for r in rows[1:]:
        c = r.split(",")
        if c[col["pose_id"]] == "7" and c[col["ball"]] == "2" and not off:
            c[col["x_mm"]] = repr(float(c[col["x_mm"]]) + 0.5)
            off.append(True)
        off_row = ",".join(c)
        rows[rows.index(r)] = off_row
    one_off = write(tmp_path, "m1.csv", rows)
    table = read_measurements(one_off)
    assert any("pose_id 7 ball 2" in d and "dropped" in d for d in table.dropped)
    assert table.shots[list(table.pose_id).index(7), 1] == 2
    _, measured, _, _ = build_data(robot, read_poses(p), table)
    assert 7 in measured.pose_id  # kept, from its two good shots
    assert any("dropped" in w for w in measured.warnings)
    # The shots of pose 9 come from pose 10: filed under one id, they disagree.
    rows = lines(m)
    moved = [r.replace("10,", "9,", 1) for r in rows[1:] if r.split(",")[col["pose_id"]] == "10"]
    mixed = write(tmp_path, "m2.csv", [*rows, *moved[:2]])
    table = read_measurements(mixed)
    assert 9 in table.disagree and "another pose" in table.disagree[9]
    _, measured, _, _ = build_data(robot, read_poses(p), table)
    assert 9 not in measured.pose_id
    assert any(e.pose_id == 9 and "disagree" in e.reason for e in measured.excluded)


def test_noise_floor_sigma_matches_the_tracker(robot, tmp_path):
    """The averaged ball's per-axis sigma from the shots' spread against the simulated
    tracker's own noise (repeated shots of fixed balls), within 15 %."""
    from phantoms.laser_tracker import random_placement

    rng = np.random.default_rng(3)
    tracker = random_placement(rng)
    balls = np.array([[0.0, 0.0, 1500.0], [80.0, 0.0, 1500.0], [0.0, 70.0, 1500.0]])
    shots = np.stack([tracker.shoot(balls, 3, rng) for _ in range(400)])  # (400, 3, 3, 3)
    true_sigma = np.std(shots.mean(axis=2) - shots.mean(axis=(0, 2)), axis=0).mean()
    lines_out = ["pose_id,ball,x_mm,y_mm,z_mm"]
    for k in range(400):
        for b in range(3):
            for s in range(3):
                lines_out.append(f"{k},{b + 1}," + ",".join(f"{v:.6f}" for v in shots[k, b, s]))
    table = read_measurements(write(tmp_path, "m.csv", lines_out))
    from calibration.measurement import _ball_sigma

    design = np.array([80.0, 70.0, np.hypot(80.0, 70.0)])
    estimate = _ball_sigma(table, list(range(400)), design)
    assert estimate == pytest.approx(true_sigma, rel=0.15)


TYPICAL = ["--unmodeled", "typical"]


def test_independent_validation_beside_the_kfold(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate-calibration", "--out", str(out), "--seed", "6"] + TYPICAL) == 0
    for name in ("validation_poses.csv", "validation_measurements.csv"):
        assert (out / name).exists()
    val = read_poses(out / "validation_poses.csv")
    assert len(val.pose_id) == 61 and np.abs(np.rad2deg(val.pose[:, 3:])).max() > 8.0
    args = [
        "calibrate",
        "--poses",
        str(out / "poses.csv"),
        "--measurements",
        str(out / "measurements.csv"),
        "--folds",
        "3",
        "--out",
        str(tmp_path / "C.json"),
    ]
    assert main([*args, "--validate", str(out / "validation_poses.csv")]) == 2
    assert "one missing" in capsys.readouterr().err
    code = main(
        [
            *args,
            "--validate",
            str(out / "validation_poses.csv"),
            "--validate-measurements",
            str(out / "validation_measurements.csv"),
        ]
    )
    assert code == 0 and "independent validation" in capsys.readouterr().out
    v = json.loads((tmp_path / "C.json").read_text())["calibration"]["validation"]
    assert v["headline"] == "independent" and v["independent"]["poses"] == 60
    tip = v["independent"]["tip_mm"]
    assert tip["after"]["rms"] < 0.1 * tip["before"]["rms"]
    assert "kfold_tip_mm" in v
    # With the typical unmodeled errors the uncertainty a user sees is the model's
    # inadequacy, estimated on the validation poses (they sample the workspace).
    u = json.loads((tmp_path / "C.json").read_text())["calibration"]["uncertainty"]
    assert u["inadequacy_source"] == "independent validation"
    assert u["inadequacy_extrapolation"] == 1.0 and u["dominant"] == "model inadequacy"
    assert u["model_inadequacy_mm"] > 3 * u["propagated_sd_mm"]["mean"]


def test_a_spreadsheets_export_reads_the_same_and_a_regional_one_is_named(tmp_path, bench):
    """Excel's "CSV UTF-8" (a byte-order mark, CRLF) reads as the plain file; a regional
    export (';' with decimal commas, or tabs) is refused naming the separator."""
    _, p, m = bench
    for path, read in ((p, read_poses), (m, read_measurements)):
        excel = tmp_path / f"excel_{path.name}"
        excel.write_bytes(b"\xef\xbb\xbf" + "\r\n".join(lines(path)).encode() + b"\r\n")
        a, b = read(path), read(excel)
        for field in ("pose_id", "pose", "balls"):
            if hasattr(a, field):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        for sep, name in ((";", "semicolons"), ("\t", "tabs")):
            regional = tmp_path / f"regional_{path.name}"
            rows = [r.replace(",", sep) for r in lines(path)]
            regional.write_text("\n".join(r.replace(".", ",") if sep == ";" else r for r in rows))
            with pytest.raises(InputError, match=f"header: .* got columns separated by {name}"):
                read(regional)


@pytest.mark.parametrize(
    ("header", "hint"),
    [
        ("Pose_ID,Ball,X_mm,Y_mm,Z_mm", "there is 'Pose_ID' (names are lower case)"),
        ("pose_id,ball,x_m,y_m,z_m", "there is 'x_m' (another unit? the file must give mm)"),
        ("pose_id,ball,x_in,y_in,z_in", "there is 'x_in' (another unit?"),
    ],
)
def test_a_header_in_other_letters_or_units_says_so(tmp_path, header, hint):
    path = write(tmp_path, "m.csv", [header, "0,1,1,2,3"])
    with pytest.raises(InputError, match="header: expected columns pose_id,ball") as err:
        read_measurements(path)
    assert hint in str(err.value)
