"""``spine-nav simulate-calibration`` and ``spine-nav calibrate``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from calibration.formats import read_measurements, read_poses, write_measurements, write_poses
from calibration.pipeline import calibrate, independent_validation, sha256_files
from calibration.poses import optimal_poses, paper_poses, pose_set_quality, validation_poses
from calibration.report import write_calibrated_robot
from calibration.tolerances import TOL
from common.errors import InputError
from common.files import write_json
from robot.formats import STEWART_ROBOT, robot_to_dict
from workflow.cli.options import (
    both_or_neither,
    integer,
    number,
    only_with,
    robot_from_option,
    seed_option,
)
from workflow.cli.registry import add_command
from workflow.outputs import check_file_output, check_output_folder, output_folder

UNMODELED_LEVELS = ("none", "typical", "paper-like")
POSE_SETS = ("paper", "optimal")
PSO_PARTICLES = 150
PSO_ITERATIONS = 3000


def unmodeled_errors(level: str):
    """The unmodeled-error preset of ``--unmodeled``."""
    from phantoms.as_built import UnmodeledErrors

    return UnmodeledErrors.preset(level)


def choose_poses(robot, spec: str, count: int, seed: int) -> np.ndarray:
    """Poses of ``--poses paper|optimal|FILE`` (home first)."""
    if spec == POSE_SETS[0]:
        return paper_poses(robot)
    if spec == POSE_SETS[1]:
        return optimal_poses(robot, count, seed=seed)
    table = read_poses(spec)
    return table.pose


def cmd_simulate(args: argparse.Namespace) -> int:
    from phantoms.calibration_bench import run_bench
    from phantoms.laser_tracker import random_placement

    robot = robot_from_option(args.robot)
    inputs = {"--robot": args.robot, "--poses": _poses_file(args.poses)}
    check_output_folder(args.out, "simulate-calibration", inputs, args.overwrite)
    poses = choose_poses(robot, args.poses, args.count, args.seed)
    rank, o1, cond = pose_set_quality(robot, poses)
    as_built = _as_built(robot, args)
    rng = np.random.default_rng(args.seed + 1)
    tracker = random_placement(rng)
    bench = run_bench(robot, as_built, tracker, poses, rng, shots=args.shots)
    truth = robot_to_dict(as_built.truth)
    truth["simulation"] = {
        "seed": args.seed,
        "unmodeled": args.unmodeled,
        "poses": args.poses,
        "shots": args.shots,
        "tracker_distance_mm": float(np.linalg.norm(tracker.T_laser_base[:3, 3])),
    }
    # An independent validation session: other poses (workspace and guide-style), same bench.
    check = validation_poses(robot, args.count, args.seed + 1000)
    val = run_bench(robot, as_built, tracker, check, rng, shots=args.shots)
    with output_folder(args.out, "simulate-calibration", inputs, args.overwrite) as work:
        write_poses(work / "poses.csv", bench.pose_id, bench.pose)
        write_measurements(work / "measurements.csv", bench.rows)
        write_poses(work / "validation_poses.csv", val.pose_id, val.pose)
        write_measurements(work / "validation_measurements.csv", val.rows)
        write_json(work / "truth.json", truth)
    out = str(args.out).rstrip("/") or "/"  # sim/ and sim name one folder
    print(
        f"wrote {len(bench.pose_id)} poses ({args.poses}; rank {rank}, O1 {o1:.4g}, "
        f"condition {cond:.4g}) and {len(bench.rows)} shots to {out}/poses.csv, "
        f"{out}/measurements.csv; an independent validation set of {len(val.pose_id)} poses "
        f"in {out}/validation_poses.csv, {out}/validation_measurements.csv; hidden truth in "
        f"{out}/truth.json"
    )
    return 0


def _as_built(robot, args: argparse.Namespace):
    """The simulated robot as built: the nominal ``robot`` with the options' manufacturing
    errors (joints, leg offsets and fixture offsets ``--joint-error-mm``; fixture angles
    ``--fixture-error-deg``) and ``--unmodeled`` errors, drawn with ``--seed``."""
    from phantoms.as_built import ManufacturingErrors, make_as_built

    errors = ManufacturingErrors(
        joint_mm=args.joint_error_mm,
        leg_offset_mm=args.joint_error_mm,
        fixture_offset_mm=args.joint_error_mm,
        fixture_deg=args.fixture_error_deg,
    )
    return make_as_built(robot, args.seed, errors, unmodeled_errors(args.unmodeled))


def _poses_file(spec: str) -> str | None:
    """The file of ``--poses paper|optimal|FILE`` (None for the built-in pose sets)."""
    return None if spec in POSE_SETS else spec


def cmd_calibrate(args: argparse.Namespace) -> int:
    inputs, out = _calibrate_outputs(args)
    robot = robot_from_option(args.robot)
    outcome = _identify(args, robot, read_poses(args.poses), read_measurements(args.measurements))
    if both_or_neither(
        args.validate,
        args.validate_measurements,
        "--validate/--validate-measurements",
        "both the validation poses and their measurements",
    ):
        outcome.independent = independent_validation(
            robot,
            outcome.robot,
            read_poses(args.validate),
            read_measurements(args.validate_measurements),
        )
    for w in outcome.measured.warnings:
        print(f"warning: {w}", file=sys.stderr)
    for e in outcome.measured.excluded:
        print(f"excluded pose {e.pose_id}: {e.reason}", file=sys.stderr)
    recorded = {
        "poses": str(args.poses),
        "measurements": str(args.measurements),
        "robot": str(args.robot or "default"),
    }
    sha = sha256_files(args.poses, args.measurements)
    if args.report:
        with output_folder(args.report, "calibrate", inputs, args.overwrite, "--report") as work:
            block = write_calibrated_robot(outcome, out, sha, recorded, work)
        print(f"report: {Path(args.report) / 'report.md'}")
    else:
        block = write_calibrated_robot(outcome, out, sha, recorded)
    _print_calibration(args.method, block)
    print(f"wrote {out}")
    return 0


def _calibrate_outputs(args: argparse.Namespace) -> tuple[dict, Path]:
    """The options checked and the outputs refused before anything is read: the inputs by
    option, the robot file to write."""
    pso = args.method == "pso"
    only_with(args.pso_particles, "--pso-particles", "--method pso", pso)
    only_with(args.pso_iterations, "--pso-iterations", "--method pso", pso)
    only_with(args.overwrite or None, "--overwrite", "--report", args.report is not None)
    inputs = {
        "--robot": args.robot,
        "--poses": args.poses,
        "--measurements": args.measurements,
        "--validate": args.validate,
        "--validate-measurements": args.validate_measurements,
    }
    out = check_file_output(args.out, "--out", STEWART_ROBOT, inputs)
    if not out.parent.is_dir():
        raise InputError(str(out), "--out", "a file in an existing folder", "no such folder")
    if args.report:
        check_output_folder(args.report, "calibrate", inputs, args.overwrite, "--report")
    return inputs, out


def _identify(args: argparse.Namespace, robot, poses, shots):
    """The calibration (identification and its k-fold validation), with a progress bar."""
    from tqdm import tqdm

    steps = args.folds * (2 if args.method == "lm" else 1) + 2
    bar = tqdm(
        total=steps, desc=f"calibrate ({args.method})", file=sys.stderr, disable=None, leave=False
    )

    def progress(message: str) -> None:
        bar.set_postfix_str(message[:40])
        bar.update(1)

    pso_options = {
        "particles": args.pso_particles or PSO_PARTICLES,
        "iterations": args.pso_iterations or PSO_ITERATIONS,
    }
    try:
        return calibrate(
            robot,
            poses,
            shots,
            method=args.method,
            folds=args.folds,
            seed=args.seed,
            pso_options=pso_options,
            progress=progress,
        )
    finally:
        bar.close()


def _print_calibration(method: str, block: dict) -> None:
    """The calibration's summary lines (the held-out errors, the uncertainty, convergence)."""
    t = block["heldout_tip_error_mm"]
    r = block["heldout_orientation_error_deg"]
    print(
        f"calibrated with {method}: {len(block['poses_used'])} poses "
        f"({len(block['poses_excluded'])} excluded), rank {block['rank']}/"
        f"{block['parameters']}, model {block['model']}"
    )
    print(
        f"held-out tool-tip error RMS {t['before']['rms']:.4f} -> {t['after']['rms']:.4f} mm "
        f"({100 * (1 - t['after']['rms'] / t['before']['rms']):.1f} % lower; noise floor "
        f"{block['noise_floor']['tip_mm']:.4f} mm), orientation {r['before']['rms']:.4f} -> "
        f"{r['after']['rms']:.4f} deg"
    )
    v = block["validation"]
    if "independent" in v:
        iv = v["independent"]["tip_mm"]
        print(
            f"independent validation ({v['independent']['poses']} poses; the headline): tool-tip "
            f"error RMS {iv['before']['rms']:.4f} -> {iv['after']['rms']:.4f} mm, max "
            f"{iv['after']['max']:.4f} mm"
        )
    _print_uncertainty(block["uncertainty"])
    conv = block["convergence"]
    if conv["converged"]:
        print(f"{method} converged in {conv['evaluations']} evaluations: {conv['termination']}")
    else:
        print(
            f"warning: {method} stopped before converging ({conv['termination']}); the "
            "held-out check passed",
            file=sys.stderr,
        )


def _print_uncertainty(u: dict) -> None:
    """The tool-point uncertainty line (nothing when none was computed)."""
    if u:
        print(
            f"tool-point uncertainty over the workspace: mean {u['tool_point_sd_mm']['mean']:.4f}"
            f" mm, max {u['tool_point_sd_mm']['max']:.4f} mm (propagated noise "
            f"{u['propagated_sd_mm']['mean']:.4f} mm, model inadequacy "
            f"{u['model_inadequacy_mm']:.4f} mm from the {u['inadequacy_source']}; "
            f"{u['dominant']} dominates)"
        )


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``simulate-calibration`` and ``calibrate``."""
    _simulate_parser(add_command(sub, "simulate-calibration"))
    _calibrate_parser(add_command(sub, "calibrate"))


def _simulate_parser(sim: argparse.ArgumentParser) -> None:
    """``simulate-calibration``'s options: the robot, the poses, the errors, the session."""
    sim.add_argument("--robot", help="nominal stewart-robot/1 JSON (default: the shipped robot)")
    sim.add_argument("--out", required=True, help="output folder (new, or empty)")
    sim.add_argument(
        "--overwrite", action="store_true", help="replace a previous simulated session in --out"
    )
    seed_option(sim, 1)
    sim.add_argument("--poses", default="paper", help="paper | optimal | a poses.csv file")
    sim.add_argument(
        "--count",
        type=integer(*TOL.pose_count_range),
        default=60,
        help="optimal poses, and validation poses (default 60)",
    )
    sim.add_argument(
        "--shots",
        type=integer(*TOL.shots_range),
        default=3,
        help="repeated shots per ball (default 3)",
    )
    sim.add_argument(
        "--unmodeled",
        choices=UNMODELED_LEVELS,
        default="none",
        help="errors outside the 48-parameter model",
    )
    sim.add_argument(
        "--joint-error-mm",
        type=number(0.0, 10.0, unit="mm"),
        default=0.5,
        help="as-built joint, leg-offset and fixture errors, mm (default 0.5)",
    )
    sim.add_argument(
        "--fixture-error-deg",
        type=number(0.0, 10.0, unit="deg"),
        default=0.3,
        help="as-built fixture angle errors, deg (default 0.3)",
    )
    sim.set_defaults(handler=cmd_simulate)


def _calibrate_parser(cal: argparse.ArgumentParser) -> None:
    """``calibrate``'s options: the session's files, the method, the validation, the outputs."""
    cal.add_argument("--robot", help="nominal stewart-robot/1 JSON (default: the shipped robot)")
    cal.add_argument("--poses", required=True, help="poses.csv")
    cal.add_argument("--measurements", required=True, help="measurements.csv")
    cal.add_argument("--out", required=True, help="calibrated stewart-robot/1 JSON")
    cal.add_argument(
        "--method",
        choices=("lm", "pso"),
        default="lm",
        help="the identification: Levenberg-Marquardt least squares (lm, default) or particle "
        "swarm (pso, the paper's; slower)",
    )
    cal.add_argument("--report", help="folder for the Markdown report and plots (new, or empty)")
    cal.add_argument(
        "--overwrite", action="store_true", help="replace a previous calibration report"
    )
    cal.add_argument(
        "--folds",
        type=integer(*TOL.folds_range),
        default=5,
        help="k-fold validation folds (default 5)",
    )
    seed_option(cal, 0)
    cal.add_argument(
        "--pso-particles",
        type=integer(*TOL.pso_particles_range),
        help=f"with --method pso: particles (default {PSO_PARTICLES})",
    )
    cal.add_argument(
        "--pso-iterations",
        type=integer(*TOL.pso_iterations_range),
        help=f"with --method pso: iterations per loop (default {PSO_ITERATIONS})",
    )
    cal.add_argument("--validate", help="independent validation poses CSV (not identified on)")
    cal.add_argument("--validate-measurements", help="their laser-tracker measurements CSV")
    cal.set_defaults(handler=cmd_calibrate)
