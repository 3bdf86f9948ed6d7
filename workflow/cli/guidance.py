"""``spine-nav register`` and ``spine-nav guide``."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import write_json
from navigation.formats import REGISTRATION
from navigation.formats.mesh import load_mesh
from navigation.formats.plan import load_plan
from navigation.formats.points import read_points
from navigation.formats.registration import (
    check_point_records,
    read_fle_estimate,
    read_registration_file,
    registration_to_dict,
)
from navigation.formats.tool import read_pointer_file, read_tool_file
from navigation.formats.tracked import read_tracked_file
from navigation.interlocks import (
    check_calibrated,
    check_plan,
    check_recorded,
    check_reference,
    check_tube,
    tube_roll,
)
from navigation.live.guidance import (
    DEFAULT_STANDOFF_MM,
    TrackedScene,
    command_for,
    measure_alignment,
)
from navigation.registration.paired_points import DEFAULT_FLE_MM
from navigation.registration.paired_points import register as register_points
from navigation.registration.tool_calibration import tube_check_error
from navigation.tolerances import TOL
from robot.formats import load_robot
from robot.transforms import transform_points
from workflow.cli.options import both_or_neither, number, only_with, or_default, parse_numbers
from workflow.cli.registry import add_command
from workflow.cli.tools import tube_poses
from workflow.formats import ROBOT_COMMAND, robot_command_dict, write_robot_command
from workflow.outputs import check_file_output


def cmd_register(args: argparse.Namespace) -> int:
    if args.fluoro or args.ct or args.init:
        from workflow.cli.fluoro import cmd_register_fluoro

        return cmd_register_fluoro(args)
    _check_register_options(args)
    fixed, moving = read_points(args.fixed), read_points(args.moving)
    targets = _targets(args.targets)
    checks = _check_points(args.check_point or [], fixed, moving)
    session = [read_fle_estimate(path, args.fle_mm) for path in args.session or []]
    reg = register_points(
        fixed,
        moving,
        args.fle_mm,
        targets,
        or_default(args.max_tre_mm, TOL.max_tre_mm),
        (str(args.fixed), str(args.moving)),
        session,
    )
    refinement = None
    if both_or_neither(
        args.surface,
        args.mesh,
        "--surface/--mesh",
        "both tracked surface points and the mesh they lie on",
    ):
        refinement = _refine(reg, args)
    data = registration_to_dict(reg)
    if refinement is not None:
        data["surface_refinement"] = refinement
        if refinement["applied"]:
            data["T_moving_fixed"] = refinement["T_moving_fixed"]
    # The check points' errors under the transform the file holds (the refined one if applied).
    data["check_points"] = check_point_records(np.asarray(data["T_moving_fixed"], float), checks)
    write_json(args.out, data)
    _print_registration(reg, data, refinement is not None and refinement["applied"])
    print(f"wrote {args.out}")
    return 0


def _check_points(names: list[str], fixed: dict, moving: dict) -> dict:
    """The named bone-fixed check points taken out of both point sets (not fitted): name ->
    (fixed point, moving point); a name not in both is refused."""
    checks = {}
    for name in names:
        if name not in fixed or name not in moving:
            raise InputError(
                "--check-point", "name", "a point in both the fixed and moving files", repr(name)
            )
        checks[name] = (fixed.pop(name), moving.pop(name))
    return checks


def _check_register_options(args: argparse.Namespace) -> None:
    """Both point files given and not the same file, the output refused before reading."""
    if not (args.fixed and args.moving):
        raise InputError(
            "register", "options", "--fixed and --moving (or --ct and --fluoro)", "none"
        )
    inputs = {
        "--fixed": args.fixed,
        "--moving": args.moving,
        "--targets": args.targets,
        "--surface": args.surface,
        "--mesh": args.mesh,
    }
    check_file_output(args.out, "--out", REGISTRATION, inputs)
    only_with(
        args.max_tre_mm,
        "--max-tre-mm",
        "--targets (the TRE is predicted there)",
        bool(args.targets),
    )
    fixed_file, moving_file = Path(args.fixed), Path(args.moving)
    if fixed_file.exists() and moving_file.exists() and os.path.samefile(fixed_file, moving_file):
        raise InputError(
            str(args.moving), "--moving", "the fiducials in ref, not the --fixed file", "the same"
        )


def _targets(path) -> dict[str, np.ndarray]:
    """The points where the TRE is predicted (ct, mm): a plan's entries and targets, or a
    point list; none without ``--targets``."""
    if not path:
        return {}
    if not str(path).endswith(".json"):
        return read_points(path)
    targets = {}
    for t in load_plan(path):
        targets[f"{t.name} entry"] = t.entry_ct
        targets[f"{t.name} target"] = t.target_ct
    return targets


def _print_registration(reg, data: dict, refined: bool) -> None:
    """The registration's lines: FRE, the FLE verdict, each fiducial, each target's predicted
    TRE, the warnings and the transform the file holds."""
    print(f"FRE {reg.fre_mm:.3f} mm over {len(reg.names)} fiducials (FLE {reg.fle_mm} mm)")
    fle = reg.fle_estimate
    if fle is not None:
        over = (
            f" (over {fle.registrations} registrations of the session)"
            if fle.registrations > 1
            else ""
        )
        print(
            f"the FLE the residuals show{over}: {fle.fle_mm:.2f} mm (plausible {fle.low_mm:.2f}-"
            f"{fle.high_mm:.2f} mm): the stated FLE is {fle.verdict}"
        )
    for n, r, e in zip(reg.names, reg.residuals_mm, reg.loo_errors_mm, strict=True):
        flag = "  EXCLUDED" if n in reg.outliers else ""
        print(f"  {n}: residual {r:.3f} mm, leave-one-out {e:.3f} mm{flag}")
    for n, t in reg.targets.items():
        print(f"  predicted TRE at {n}: {t:.3f} mm")
    for w in reg.warnings:
        print(f"warning: {w}")
    print("T_moving_fixed" + (" (after the surface refinement) =" if refined else " ="))
    for row in np.asarray(data["T_moving_fixed"]):
        print("  " + "  ".join(f"{v:10.4f}" for v in row))


def _refine(reg, args: argparse.Namespace) -> dict:
    """Surface refinement (open3d ICP) of the paired-point registration, applied only when
    :func:`navigation.registration.paired_points.icp_acceptance` accepts it (else reported, not
    applied)."""
    from navigation.registration.paired_points import icp_acceptance, refine_with_surface

    mesh = load_mesh(args.mesh)
    pts = np.array(list(read_points(args.surface).values()))
    if len(pts) < 20:
        raise InputError(str(args.surface), "points", "at least 20 surface points", str(len(pts)))
    refined, rmse = refine_with_surface(reg.T_moving_fixed, pts, mesh.vertices, mesh.faces)
    centre = mesh.centroid[None]
    moved = float(
        np.linalg.norm(
            transform_points(refined, centre) - transform_points(reg.T_moving_fixed, centre)
        )
    )
    applied = icp_acceptance(rmse, moved, reg.fle_mm)
    print(
        f"surface refinement: ICP RMSE {rmse:.3f} mm, moves the vertebra {moved:.3f} mm: "
        + ("applied" if applied else "NOT applied (poor fit or too large a change)")
    )
    return {
        "icp_rmse_mm": rmse,
        "change_at_mesh_centre_mm": moved,
        "applied": applied,
        "points": len(pts),
        "T_moving_fixed": refined.tolist(),
    }


def cmd_guide(args: argparse.Namespace) -> int:
    _check_guide_options(args)
    robot = load_robot(args.robot)
    plan = load_plan(args.plan)
    traj = _trajectory(plan, args.trajectory, args.plan)
    read = _guide_inputs(args)
    # The interlocks, each a pure function with its threshold from the tolerances.
    interlocks = [
        check_calibrated(
            robot.metadata.get("calibration"), args.allow_uncalibrated, str(args.robot)
        ),
        check_recorded(read.checks),
        check_plan(plan, or_default(args.margin_mm, TOL.margin_mm)),
    ]
    surveillance = check_reference(
        read.check_points,
        read.measured,
        or_default(args.max_reference_shift_mm, TOL.max_reference_shift_mm),
    )
    tool_check = (
        check_tube(read.tube, or_default(args.max_tool_error_mm, TOL.max_tool_error_mm))
        if read.tube is not None
        else {"checked": False}
    )
    roll = tube_roll(robot.marker is not None, read.roll_from_design, str(args.tool))
    out, cmd = _guide_command(robot, traj, read, args.standoff_mm, surveillance, tool_check)
    out["interlocks"] = interlocks
    out["tube_roll_from"] = roll
    write_robot_command(args.out, out)
    _print_guide(traj.name, out, cmd.solution)
    print(f"wrote {args.out}")
    return 0


def _check_guide_options(args: argparse.Namespace) -> None:
    """The output refused before anything is read, and options given without their partner."""
    inputs = {
        "--robot": args.robot,
        "--plan": args.plan,
        "--registration": args.registration,
        "--tracking": args.tracking,
        "--tool": args.tool,
        "--after": args.after,
        "--check-measured": args.check_measured,
        "--tube-check": args.tube_check,
        "--pointer": args.pointer,
    }
    check_file_output(args.out, "--out", ROBOT_COMMAND, inputs)
    both_or_neither(
        args.tube_check, args.pointer, "--tube-check/--pointer", "the tube re-check and the pointer"
    )
    only_with(args.max_tool_error_mm, "--max-tool-error-mm", "--tube-check", bool(args.tube_check))


def _trajectory(plan: list, name: str | None, path) -> object:
    """The plan's trajectory called ``name`` (its first without a name)."""
    names = [t.name for t in plan]
    if not name:
        return plan[0]
    if name not in names:
        raise InputError(str(path), "trajectory", f"one of {names}", repr(name))
    return plan[names.index(name)]


@dataclass(frozen=True)
class _GuideInputs:
    """What ``guide`` reads besides the robot and the plan (ct, ref, tracker frames; mm)."""

    T_ref_ct: np.ndarray
    check_points: list
    checks: list
    scene: TrackedScene
    T_robot_marker_guide: np.ndarray
    roll_from_design: bool
    after: TrackedScene | None
    q_now: np.ndarray
    measured: dict | None
    tube: object


def _guide_inputs(args: argparse.Namespace) -> _GuideInputs:
    """The registration, the tracked poses (now and after the move), the tool, the legs, the
    re-measured check points and the tube re-check, read in that order."""
    T_ref_ct, check_points, checks = read_registration_file(args.registration)
    T_tracker_ref, T_tracker_robot_marker, tracking_checks = read_tracked_file(args.tracking)
    T_robot_marker_guide, tool_checks, roll_from_design = read_tool_file(args.tool)
    checks += tracking_checks + tool_checks
    after = None
    if args.after:
        T_ref_after, T_marker_after, after_checks = read_tracked_file(args.after)
        after = TrackedScene(T_ref_after, T_marker_after)
        checks += after_checks
    q_now = parse_numbers(args.legs, 6, "--legs")
    only_with(
        args.max_reference_shift_mm,
        "--max-reference-shift-mm",
        "a registration with check points",
        bool(check_points),
    )
    measured = read_points(args.check_measured) if args.check_measured else None
    tube = None
    if args.tube_check:
        tip, pointer_checks = read_pointer_file(args.pointer)
        checks += pointer_checks
        tube = tube_check_error(tip, *tube_poses(args.tube_check), T_robot_marker_guide)
    return _GuideInputs(
        T_ref_ct,
        check_points,
        checks,
        TrackedScene(T_tracker_ref, T_tracker_robot_marker),
        T_robot_marker_guide,
        roll_from_design,
        after,
        q_now,
        measured,
        tube,
    )


def _guide_command(
    robot, traj, read: _GuideInputs, standoff_mm, surveillance, tool_check
) -> tuple[dict, object]:
    """The command file's content (legs, pose, limits; after a move the alignment and the
    correction) and the command."""
    T_ref_ct, T_rmg = read.T_ref_ct, read.T_robot_marker_guide
    cmd = command_for(robot, read.q_now, read.scene, T_ref_ct, T_rmg, traj, standoff_mm)
    alignment = correction = None
    if read.after is not None:
        alignment = measure_alignment(read.after, T_ref_ct, T_rmg, traj, standoff_mm)
        correction = command_for(robot, cmd.q_mm, read.after, T_ref_ct, T_rmg, traj, standoff_mm)
    out = robot_command_dict(
        traj.name,
        cmd,
        standoff_mm,
        surveillance,
        tool_check,
        alignment.to_dict() if alignment is not None else None,
        correction.q_mm if correction is not None else None,
    )
    return out, cmd


def _print_guide(name: str, out: dict, solution) -> None:
    """The command's line, and after a move the alignment's and the correction's."""
    print(
        f"{name}: legs {np.round(out['legs_mm'], 3).tolist()} mm, roll "
        f"{out['roll_deg']:.1f} deg, smallest limit margin {solution.min_margin:.2f} "
        f"({solution.limiting})"
    )
    if out.get("alignment_after_move") is not None:
        a = out["alignment_after_move"]
        print(
            f"after the move: entry error {a['entry_error_mm']:.3f} mm, angle "
            f"{a['angle_error_deg']:.3f} deg; correction legs "
            f"{np.round(out['correction_legs_mm'], 3).tolist()} mm"
        )


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``register`` and ``guide``."""
    _register_parser(add_command(sub, "register"))
    _guide_parser(add_command(sub, "guide"))


def _register_parser(reg: argparse.ArgumentParser) -> None:
    """``register``'s options: paired points (with surface refinement), or 2D/3D."""
    reg.add_argument(
        "--fixed",
        help="fiducials in ct: name,x_mm,y_mm,z_mm, or a 3D Slicer point list (.mrk.json)",
    )
    reg.add_argument("--moving", help="the same fiducials in ref")
    reg.add_argument(
        "--ct", help="2D/3D: the CT (NIfTI file or DICOM series folder, HU) registered to the shots"
    )
    reg.add_argument(
        "--fluoro",
        nargs="+",
        help="2D/3D: two or more C-arm shots (PNG with carm-shot/1, frame ref)",
    )
    reg.add_argument(
        "--init",
        help="2D/3D: a registration/1 to start from (within ~10 mm, 5 deg); without it, searched",
    )
    _register_accuracy(reg)
    reg.add_argument("--surface", help="tracked surface points (ref frame), for ICP refinement")
    reg.add_argument("--mesh", help="the vertebra mesh (ct) the surface points lie on")
    reg.add_argument("--out", required=True, help="registration JSON (registration/1)")
    reg.set_defaults(handler=cmd_register)


def _register_accuracy(reg: argparse.ArgumentParser) -> None:
    """``register``'s accuracy options: the targets, the FLE, the TRE limit, the check points,
    the session's earlier registrations."""
    reg.add_argument("--targets", help="targets CSV or a plan JSON (entries and targets)")
    reg.add_argument(
        "--carm-tracking-error",
        help="2D/3D: MM,DEG the C-arm marker's tracking error, per axis RMS (default "
        f"{TOL.carm_tracking_sigma_mm:g},{TOL.carm_tracking_sigma_deg:g}): refused when it "
        "predicts more than --max-tre-mm at the targets",
    )
    reg.add_argument(
        "--fle-mm",
        type=number(*TOL.fle_range_mm, lo_open=True, unit="mm"),
        default=DEFAULT_FLE_MM,
        help=f"fiducial localisation error, RMS (default {DEFAULT_FLE_MM})",
    )
    reg.add_argument(
        "--max-tre-mm",
        type=number(*TOL.tre_range_mm, lo_open=True, unit="mm"),
        help=f"with --targets: refuse above this predicted TRE (default {TOL.max_tre_mm:g})",
    )
    reg.add_argument(
        "--check-point",
        action="append",
        help="a bone-fixed point (in both files, not fitted) re-measured before each drilling",
    )
    reg.add_argument(
        "--session",
        nargs="+",
        metavar="REGISTRATION",
        help="earlier registrations of this session (same pointer and images): their residuals "
        "pooled with these for the verdict on the stated FLE",
    )


def _guide_parser(guide: argparse.ArgumentParser) -> None:
    """``guide``'s options: the robot, the plan, the registration, the tracked poses, the
    output; then its checks (:func:`_guide_checks`)."""
    guide.add_argument("--robot", required=True, help="calibrated stewart-robot/1 JSON")
    guide.add_argument(
        "--allow-uncalibrated",
        action="store_true",
        help="bench work: accept a robot file without a calibration (the nominal model)",
    )
    guide.add_argument("--plan", required=True, help="plan JSON")
    guide.add_argument("--trajectory", help="trajectory name (default: the first)")
    guide.add_argument("--registration", required=True, help="registration/1 JSON (ct -> ref)")
    guide.add_argument("--tracking", required=True, help="tracked-poses/1 JSON, now")
    guide.add_argument("--tool", required=True, help="tool-calibration/1 JSON")
    guide.add_argument("--legs", required=True, help="current q1..q6, mm")
    _guide_checks(guide)
    guide.add_argument("--out", required=True, help="command JSON")
    guide.set_defaults(handler=cmd_guide)


def _guide_checks(guide: argparse.ArgumentParser) -> None:
    """``guide``'s checks and their limits: the standoff, the margin, the alignment after the
    move, the reference's check points, the tube check."""
    guide.add_argument(
        "--standoff-mm",
        "--standoff",
        dest="standoff_mm",
        type=number(*TOL.standoff_range_mm, unit="mm"),
        default=DEFAULT_STANDOFF_MM,
        help=f"tube tip before the entry, mm (default {DEFAULT_STANDOFF_MM:g})",
    )
    guide.add_argument(
        "--margin-mm",
        type=number(*TOL.margin_range_mm, lo_open=True, unit="mm"),
        help="refuse (exit 3) a plan whose trajectories keep less than this to the cortex, or "
        f"are not grade A (default {TOL.margin_mm:g}; never less than the plan's own)",
    )
    guide.add_argument("--after", help="tracked-poses/1 after the move: alignment + correction")
    guide.add_argument(
        "--check-measured", help="the registration's check points re-measured now (ref frame)"
    )
    guide.add_argument("--tube-check", help="pointer slid down the tube now (NDI CSV, tool column)")
    guide.add_argument("--pointer", help="the pointer's tool-calibration/1 (with --tube-check)")
    guide.add_argument(
        "--max-tool-error-mm",
        type=number(*TOL.tool_error_range_mm, lo_open=True, unit="mm"),
        help="with --tube-check: refuse (exit 3) if it disagrees with the calibration by more "
        f"(default {TOL.max_tool_error_mm:g})",
    )
    guide.add_argument(
        "--max-reference-shift-mm",
        type=number(*TOL.reference_shift_range_mm, lo_open=True, unit="mm"),
        help="with check points: refuse (exit 3) if one moved more than this since "
        f"registration (default {TOL.max_reference_shift_mm:g})",
    )
