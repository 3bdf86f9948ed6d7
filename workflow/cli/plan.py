"""``spine-nav plan``: pedicle screws on a vertebra mesh, a label map's vertebra, or every
labelled vertebra of a spine."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np

from common.errors import InputError
from navigation.formats import SCREW_PLAN
from navigation.formats.catalogue import load_catalogue
from navigation.formats.mesh import FRAMES, ISLAND_FRACTION, load_mesh
from navigation.formats.plan import save_plan
from navigation.formats.slicer import save_markups
from navigation.planning.autoplan import (
    PlanningError,
    PlanSettings,
    evaluate_trajectory,
    plan_vertebra_full,
    safe_and_refused,
)
from navigation.planning.labelmap import LABEL_SCHEMES, label_surface, wall_hu
from navigation.planning.levels import level_index
from navigation.planning.margins import cylinder_surface
from navigation.planning.plan_figures import write_section_figures, write_spine_overview
from navigation.planning.vertebra_frame import find_frame
from navigation.screws import DIAMETER_RANGE_MM, LENGTH_RANGE_MM, Screw, Trajectory
from navigation.tolerances import TOL
from workflow.cli.options import number, only_with, or_default, parse_numbers
from workflow.cli.registry import add_command
from workflow.outputs import SLICER_MARKUPS, check_file_output, check_output_folder, output_folder
from workflow.plan_spine import plan_spine

MANUAL_DIAMETER_MM = 5.0
MANUAL_LENGTH_MM = 30.0


def check_manual_plan(name: str, margins: dict, allow_breach: bool) -> None:
    """Refuse to write a manual trajectory that leaves the bone, unless ``--allow-breach``."""
    if margins["grade"] != "A" and not allow_breach:
        raise PlanningError(
            f"{name}: the screw path leaves the bone (breach {margins['breach_mm']:.2f} mm, "
            f"grade {margins['grade']}): not written (--allow-breach writes it for review; "
            "guide refuses it)"
        )


def _plan_mesh(args: argparse.Namespace) -> tuple[object, str, str]:
    """The vertebra surface of ``plan`` (a mesh file or a label map), its name and source."""
    if bool(args.mesh) == bool(args.seg):
        raise InputError(
            "--mesh/--seg", "options", "a mesh or a label map (one of them)", "both or neither"
        )
    if args.seg:
        if not args.label:
            raise InputError("--seg", "options", "--label with the vertebra's label", "none")
        if args.frame != "lps":
            raise InputError(
                "--frame", "value", "lps with --seg (a NIfTI states its own frame)", args.frame
            )
        surface = label_surface(args.seg, args.label, args.label_scheme or "verse")
        return surface.mesh, args.name or surface.name, f"{args.seg} label {surface.label}"
    mesh = load_mesh(args.mesh, args.frame)
    return mesh, args.name or Path(args.mesh).stem.replace("_outer", ""), str(args.mesh)


def _print_trajectories(trajectories: list[Trajectory]) -> None:
    for t in trajectories:
        m = t.info["margins"]
        angles = (
            f", medial {t.info['medial_angle_deg']:.1f} deg, sagittal "
            f"{t.info['sagittal_angle_deg']:.1f} deg"
            if "medial_angle_deg" in t.info
            else ""
        )
        hu = (
            f", wall HU mean {t.info['wall_hu_mean']:.0f} min {t.info['wall_hu_min']:.0f}"
            if "wall_hu_mean" in t.info
            else ""
        )
        print(
            f"{t.name}: screw {t.screw.name}, entry {np.round(t.entry_ct, 2).tolist()}, "
            f"target {np.round(t.target_ct, 2).tolist()}{angles}, margin {m['margin_mm']:.2f} mm, "
            f"breach {m['breach_mm']:.2f} mm, grade {m['grade']}{hu}"
        )
        for w in t.info.get("warnings", []):
            print(f"  warning: {w}")


def _wall_hu(ct: str, trajectories: list[Trajectory], vertices: np.ndarray | None) -> None:
    """The CT's HU along each screw's wall, into its ``info`` (refusing a CT that is not the
    plan's: :func:`navigation.planning.labelmap.wall_hu`)."""
    for t in trajectories:
        wall = cylinder_surface(
            t.entry_ct, t.direction, t.screw.length_mm, 0.5 * t.screw.diameter_mm
        )
        mean_hu, min_hu = wall_hu(ct, wall, vertices)
        t.info["wall_hu_mean"], t.info["wall_hu_min"] = mean_hu, min_hu


def cmd_plan(args: argparse.Namespace) -> int:
    inputs = {
        "--mesh": args.mesh,
        "--seg": args.seg,
        "--ct": args.ct,
        "--inner": args.inner,
        "--catalogue": args.catalogue,
    }
    outputs = {"--out": args.out, "--slicer": args.slicer}
    _check_plan_options(args, inputs, outputs)
    if args.levels is not None:
        return _plan_levels(args, inputs | outputs)
    mesh, name, source = _plan_mesh(args)
    inner = load_mesh(args.inner, args.frame) if args.inner else None
    settings = PlanSettings(margin_mm=args.margin_mm, catalogue=load_catalogue(args.catalogue))
    # The anatomy must agree with the frame the file claims, for automatic and manual plans.
    frame = find_frame(mesh)
    if args.auto:
        trajectories, notes, refused = _auto_plan(args, mesh, name, inner, settings, frame)
    else:
        trajectories = [_manual_plan(args, mesh, name, inner, settings, frame)]
        notes, refused = [], {}
    if args.ct:
        _wall_hu(args.ct, trajectories, mesh.vertices if args.seg else None)
    # Everything is known: write (the figures folder swapped into place last).
    figures = Path(args.figures) if args.figures else None
    with contextlib.ExitStack() as stack:
        if figures is not None:
            work = stack.enter_context(
                output_folder(figures, "plan", inputs | outputs, args.overwrite, "--figures")
            )
            for t in trajectories:
                write_section_figures(mesh, t, frame.axes_ct(), work, settings.margin_mm)
        if args.slicer:
            save_markups(trajectories, args.slicer, args.coordinate_system or "LPS")
        save_plan(trajectories, args.out, source, notes, refused)
    _print_plan(args, trajectories, notes, mesh.metadata.get("islands_dropped", 0), figures)
    return 0


def _check_plan_options(args: argparse.Namespace, inputs: dict, outputs: dict) -> None:
    """The outputs refused before anything is read, and options given where they cannot apply."""
    check_file_output(args.out, "--out", SCREW_PLAN, inputs, {"--slicer": args.slicer})
    if args.slicer:
        check_file_output(args.slicer, "--slicer", SLICER_MARKUPS, inputs, {"--out": args.out})
    only_with(args.label, "--label", "--seg", bool(args.seg))
    only_with(args.levels, "--levels", "--seg (a label map of the spine)", bool(args.seg))
    if args.levels is not None:
        only_with(args.label, "--label", "one vertebra, not with --levels", False)
        only_with(args.inner, "--inner", "one vertebra's mesh, not with --levels", False)
        if not args.auto:
            raise InputError("--levels", "options", "--auto (every level planned)", "no --auto")
    only_with(args.label_scheme, "--label-scheme", "--seg", bool(args.seg))
    only_with(args.catalogue, "--catalogue", "--auto (a manual plan uses its own screw)", args.auto)
    only_with(
        args.allow_breach, "--allow-breach", "--entry/--target (a manual plan)", not args.auto
    )
    for option, value in (("--diameter-mm", args.diameter_mm), ("--length-mm", args.length_mm)):
        only_with(value, option, "--entry/--target (--auto sizes the screw)", not args.auto)
    only_with(args.coordinate_system, "--coordinate-system", "--slicer", bool(args.slicer))
    only_with(args.overwrite, "--overwrite", "--figures", bool(args.figures))
    if args.figures:
        check_output_folder(args.figures, "plan", inputs | outputs, args.overwrite, "--figures")


def _auto_plan(args, mesh, name, inner, settings, frame) -> tuple[list, list[str], dict]:
    """Both pedicles planned: the safe trajectories, the notes, the sides refused. A pedicle
    with no safe screw is refused (named, with the best screw it found) and the other
    planned; with neither, nothing is written."""
    if args.entry or args.target:
        raise InputError("--auto", "options", "either --auto or --entry/--target", "both")
    plan = plan_vertebra_full(mesh, name, inner, settings, frame, keep_going=True)
    trajectories, refused = safe_and_refused(plan)
    if not trajectories:
        why = "; ".join(f"{k}: no safe corridor: {v}" for k, v in refused.items())
        raise PlanningError(why)
    return trajectories, [f"{k} refused: {v}" for k, v in refused.items()], refused


def _manual_plan(args, mesh, name, inner, settings, frame) -> Trajectory:
    """The trajectory given by ``--entry``/``--target``, evaluated on the mesh; one that
    breaches is refused unless ``--allow-breach``."""
    if not (args.entry and args.target):
        raise InputError(
            "--entry/--target",
            "options",
            "both an entry and a target, or --auto",
            "one missing",
        )
    traj = Trajectory(
        name,
        parse_numbers(args.entry, 3, "--entry"),
        parse_numbers(args.target, 3, "--target"),
        Screw(
            or_default(args.diameter_mm, MANUAL_DIAMETER_MM),
            or_default(args.length_mm, MANUAL_LENGTH_MM),
        ),
    )
    info = evaluate_trajectory(mesh, traj, inner, frame, settings.margin_mm)
    # A plan is a promise that the screw stays in bone: one that breaches is not written
    # unless asked for (and guide refuses it anyway).
    check_manual_plan(traj.name, info["margins"], args.allow_breach)
    return Trajectory(traj.name, traj.entry_ct, traj.target_ct, traj.screw, info)


def _print_plan(args, trajectories: list, notes: list[str], islands: int, figures) -> None:
    """A line per screw, the notes, the islands left out, what was written."""
    _print_trajectories(trajectories)
    for note in notes:
        print(f"note: {note}")
    if islands:
        noun = "island" if islands == 1 else "islands"
        print(
            f"note: {islands} {noun} under {ISLAND_FRACTION:.0%} of the vertebra's volume "
            "left out (segmentation noise)"
        )
    written = [str(args.out)] + ([str(args.slicer)] if args.slicer else [])
    if figures is not None:
        written.append(f"section figures in {figures}")
    print("wrote " + ", ".join(written))


def _plan_levels(args: argparse.Namespace, paths: dict) -> int:
    """``plan --seg MAP --levels T10-L5 --auto``: every level in one plan
    (:mod:`workflow.plan_spine`)."""
    if args.frame != "lps":
        raise InputError(
            "--frame", "value", "lps with --seg (a NIfTI states its own frame)", args.frame
        )
    settings = PlanSettings(margin_mm=args.margin_mm, catalogue=load_catalogue(args.catalogue))
    spine = plan_spine(args.seg, args.levels, args.label_scheme or "verse", settings)
    if not spine.trajectories:
        reasons = "; ".join(f"{k}: {v}" for k, v in spine.refused.items())
        raise PlanningError(f"no level could be planned: {reasons}")
    if args.ct:
        for level, mesh in spine.meshes.items():
            mine = [t for t in spine.trajectories if t.name.split()[0] == level]
            _wall_hu(args.ct, mine, mesh.vertices)
    figures = Path(args.figures) if args.figures else None
    source = f"{args.seg} levels {args.levels}"
    with contextlib.ExitStack() as stack:
        if figures is not None:
            work = stack.enter_context(
                output_folder(figures, "plan", paths, args.overwrite, "--figures")
            )
            for t in spine.trajectories:
                level = t.name.split()[0]
                frame = spine.plans[level].frame
                write_section_figures(spine.meshes[level], t, frame.axes_ct(), work, args.margin_mm)
            write_spine_overview(spine.meshes, spine.trajectories, work / "spine_overview.png")
        if args.slicer:
            save_markups(spine.trajectories, args.slicer, args.coordinate_system or "LPS")
        save_plan(spine.trajectories, args.out, source, spine.notes, spine.refused)
    _print_spine(spine, args, figures)
    return 0


def _print_spine(spine, args: argparse.Namespace, figures: Path | None) -> None:
    """What ``plan --seg --levels`` planned: each screw, the notes, the count by level, the
    files written."""
    _print_trajectories(spine.trajectories)
    for note in spine.notes:
        print(f"note: {note}")
    written = [str(args.out)] + ([str(args.slicer)] if args.slicer else [])
    if figures is not None:
        written.append(f"section figures and spine_overview.png in {figures}")
    levels = sorted({t.name.split()[0] for t in spine.trajectories}, key=level_index)
    screws, count = len(spine.trajectories), len(levels)
    print(
        f"planned {screws} screw{'s' * (screws != 1)} on {count} level{'s' * (count != 1)} "
        f"({', '.join(levels)})"
    )
    print("wrote " + ", ".join(written))


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``plan``."""
    plan = add_command(sub, "plan")
    _bone_options(plan)
    plan.add_argument("--auto", action="store_true", help="one trajectory per pedicle")
    plan.add_argument(
        "--margin-mm",
        type=number(*TOL.margin_range_mm, lo_open=True, unit="mm"),
        default=PlanSettings.margin_mm,
        help=f"required screw-to-cortex margin (default {PlanSettings.margin_mm:g} mm)",
    )
    plan.add_argument(
        "--catalogue", help="with --auto: screw-catalogue/1 JSON replacing the shipped one"
    )
    plan.add_argument("--figures", help="folder for per-screw axial and sagittal section PNGs")
    plan.add_argument(
        "--overwrite", action="store_true", help="replace a previous --figures folder of plan"
    )
    _manual_options(plan)
    plan.set_defaults(handler=cmd_plan)


def _bone_options(plan: argparse.ArgumentParser) -> None:
    """``plan``'s bone: a mesh, or a label map's vertebra or levels, its CT, its frame, the
    cancellous surface."""
    plan.add_argument("--mesh", help="vertebra surface (STL/PLY/OBJ, mm, ct in LPS)")
    plan.add_argument("--seg", help="CT label map (NIfTI) holding the vertebra")
    plan.add_argument("--label", help="the vertebra's label: a number or a name such as L3")
    plan.add_argument(
        "--levels",
        help="with --seg --auto: every labelled vertebra of a range in one plan (all, T10-L5, "
        "L3, T12,L1-L2)",
    )
    plan.add_argument(
        "--label-scheme",
        choices=sorted(LABEL_SCHEMES),
        help="with --seg: label numbers of --label names (default verse; totalsegmentator: its "
        "total task)",
    )
    plan.add_argument(
        "--ct", help="the CT (NIfTI file or DICOM folder, HU): wall HU along each screw"
    )
    plan.add_argument(
        "--frame",
        choices=FRAMES,
        default="lps",
        help="the mesh's frame (default lps; ras meshes are planned and written in LPS)",
    )
    plan.add_argument("--inner", help="cancellous surface, for the cancellous margin")


def _manual_options(plan: argparse.ArgumentParser) -> None:
    """``plan``'s options for a manual trajectory and for the outputs."""
    plan.add_argument("--entry", help="x_mm,y_mm,z_mm (ct)")
    plan.add_argument("--target", help="x_mm,y_mm,z_mm (ct)")
    plan.add_argument(
        "--diameter-mm",
        "--diameter",
        type=number(*DIAMETER_RANGE_MM, unit="mm"),
        help=f"with --entry/--target: screw diameter, mm (default {MANUAL_DIAMETER_MM:g})",
    )
    plan.add_argument(
        "--length-mm",
        "--length",
        type=number(*LENGTH_RANGE_MM, unit="mm"),
        help=f"with --entry/--target: screw length, mm (default {MANUAL_LENGTH_MM:g})",
    )
    plan.add_argument(
        "--allow-breach",
        action="store_true",
        help="with --entry/--target: write a trajectory that leaves the bone (for review; "
        "guide refuses it)",
    )
    plan.add_argument("--name", help="trajectory name prefix (default: the mesh name)")
    plan.add_argument("--out", required=True, help="plan JSON (screw-plan/1)")
    plan.add_argument("--slicer", help="also write 3D Slicer Line markups (.mrk.json)")
    plan.add_argument(
        "--coordinate-system", choices=("LPS", "RAS"), help="with --slicer (default LPS)"
    )
