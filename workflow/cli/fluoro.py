"""``spine-nav register --ct CT --fluoro A.png B.png --init reg0.json --targets plan.json``: the
CT registered to tracked C-arm shots (:mod:`navigation.imaging.fluoro_registration`), written as the
same ``registration/1`` the rest of the product reads."""

from __future__ import annotations

import argparse

import numpy as np

from common.errors import InputError
from common.files import write_json
from navigation.formats import REGISTRATION
from navigation.tolerances import TOL
from workflow.cli.options import or_default
from workflow.outputs import check_file_output

FLUORO_ONLY = ("--fixed", "--moving", "--surface", "--mesh", "--check-point")


def cmd_register_fluoro(args: argparse.Namespace) -> int:
    from navigation.formats.ct import check_ct_hu, read_ct
    from navigation.formats.plan import load_plan
    from navigation.formats.registration import read_registration_file
    from navigation.imaging.carm import check_in_view, check_views
    from navigation.imaging.fluoro_registration import register_fluoro
    from robot.transforms import transform_points

    _check_options(args)
    inputs = {"--ct": args.ct, "--targets": args.targets} | (
        {"--init": args.init} if args.init else {}
    )
    inputs |= {f"--fluoro {k + 1}": f for k, f in enumerate(args.fluoro)}
    check_file_output(args.out, "--out", REGISTRATION, inputs)
    hu, affine = read_ct(args.ct)
    check_ct_hu(hu, str(args.ct))
    T_start = read_registration_file(args.init)[0] if args.init else None  # None: searched
    plan = load_plan(args.targets)
    targets = np.array([p for t in plan for p in (t.entry_ct, t.tip_ct)])
    shots, views = _read_shots(args, T_start, targets)
    check_views([s.T_ref_carm()[:3, 2] for s in shots], "--fluoro")
    result = register_fluoro(
        hu, affine, shots, T_start, targets, views, _budget(args), _max_tre(args)
    )
    if T_start is None:  # the searched start's optimum must show the screws in every shot
        for path, s in zip(args.fluoro, shots, strict=True):
            ends = transform_points(result.T_ref_ct, targets)
            check_in_view(s.P_ref, ends, s.carm.pixels, str(path))
    write_json(args.out, _registration_file(args, result))
    _print_result(args, result, targets)
    return 0


def _check_options(args: argparse.Namespace) -> None:
    """Refuse options of paired-point registration, a missing ``--ct`` or ``--fluoro``, no plan
    as ``--targets``, a single shot (before anything is read)."""
    given = {
        "--fixed": args.fixed,
        "--moving": args.moving,
        "--surface": args.surface,
        "--mesh": args.mesh,
        "--check-point": args.check_point,
    }
    for option in FLUORO_ONLY:
        if given[option]:
            raise InputError(option, "options", "paired points or 2D/3D, not both", "both")
    for option, value in (("--ct", args.ct), ("--fluoro", args.fluoro)):
        if not value:
            raise InputError(option, "options", "--ct and --fluoro together", "missing")
    if not args.targets or not str(args.targets).endswith(".json"):
        raise InputError(
            "--targets", "options", "the plan (screw-plan/1) whose screws are registered", "none"
        )
    if len(args.fluoro) < 2:  # before reading the CT
        raise InputError("--fluoro", "shots", "two or more shots of different views", "one")
    _budget(args)  # a bad budget refused before anything is read


def _budget(args: argparse.Namespace):
    """``--carm-tracking-error MM,DEG`` (or ``TOL``'s default) as a tracker budget."""
    from navigation.imaging.fluoro_uncertainty import TrackerBudget, tracker_budget
    from workflow.cli.options import parse_numbers

    text = getattr(args, "carm_tracking_error", None)
    if text is None:
        return TrackerBudget()
    return tracker_budget(*parse_numbers(text, 2, "--carm-tracking-error"), "--carm-tracking-error")


def _read_shots(args: argparse.Namespace, T_start, targets: np.ndarray) -> tuple[list, list]:
    """The ``--fluoro`` shots as registration takes them and their views' names; refused: a
    shot of another patient, in the CT's frame, empty or burnt out, not square, or (given a
    start) whose field does not hold the screws where the start puts them."""
    from navigation.formats.carm import read_shot
    from navigation.formats.ct import ct_patient
    from navigation.imaging.carm import CArm, check_exposure, check_in_view
    from navigation.imaging.fluoro_registration import FluoroShot
    from navigation.patient import check_same_patient
    from robot.transforms import transform_points

    shots, views, patient = [], [], ct_patient(args.ct)
    for path in args.fluoro:
        L, g = read_shot(path)
        check_same_patient(patient, g["patient"], str(path))
        if g["frame"] != "ref":
            raise InputError(
                str(path), "frame", "ref (a tracked C-arm's shot, P from ref)", g["frame"]
            )
        check_exposure(L, g["saturated"], str(path))
        w, h = g["size_px"]
        if w != h:
            raise InputError(str(path), "size_px", "a square detector", f"{w} x {h}")
        carm = CArm(detector_mm=g["pixel_mm"] * w, pixels=int(w))  # the detector: the rest is P's
        if T_start is not None:  # where the start puts the screws; a searched start is checked
            check_in_view(g["P"], transform_points(T_start, targets), int(w), str(path))
        shots.append(FluoroShot(L, g["P"], carm, str(path)))
        views.append(str(g.get("view", "")))
    return shots, views


def _registration_file(args: argparse.Namespace, result) -> dict:
    """The ``registration/1`` written for a 2D/3D result."""
    from navigation.imaging.fluoro_acceptance import shot_set_bounds

    joint, _, own_bound = shot_set_bounds(result)
    return {
        "format": REGISTRATION,
        "T_moving_fixed": result.T_ref_ct.tolist(),
        "method": "2d3d",
        "similarity": result.similarity,
        "similarity_bound": _bound(),
        "shot_similarity": list(result.shot_similarity),
        # The decisive figures: each shot registered alone from the optimum.
        "view_similarity": list(result.view_similarity),
        "view_similarity_bound": own_bound,
        "shot_floor_at": "joint optimum" if joint else "each alone",
        "view_disagreement_mm": list(result.view_disagreement_mm),
        "view_disagreement_bound_mm": TOL.max_fluoro_view_disagreement_mm,
        "evaluations": result.evaluations,
        # The tracker's stated error propagated to the targets (issue 35).
        "predicted_tre_mm": result.predicted_tre_mm,
        "predicted_tre_quantile": TOL.fluoro_predicted_tre_quantile,
        "predicted_tre_bound_mm": _max_tre(args),
        "carm_tracking_error": {
            "sigma_mm": _budget(args).sigma_mm,
            "sigma_deg": _budget(args).sigma_deg,
        },
        # The registration's own error the prediction counts (per shot, mm per axis).
        "image_match_sigma_mm": TOL.fluoro_image_sigma_mm,
        "shots": [str(f) for f in args.fluoro],
        "start": {
            "from": str(args.init) if args.init else "searched",
            "T_moving_fixed": result.T_ref_ct_start.tolist(),
            "restart_mm": result.restart_mm,
            "restart_deg": result.restart_deg,
        },
        "check_points": [],
        "checks": [
            {"name": "2D/3D similarity", "passed": True},
            {"name": "predicted TRE from the C-arm's tracking error", "passed": True},
        ],
    }


def _print_result(args: argparse.Namespace, result, targets: np.ndarray) -> None:
    from navigation.imaging.fluoro_acceptance import shot_set_bounds

    print(
        f"2D/3D registration on {len(result.shot_similarity)} shots: gradient correlation "
        f"{result.similarity:.3f} (bound {_bound():.2f}) after {result.evaluations} DRR "
        "comparisons"
    )
    own = ", ".join(f"{s:.3f}" for s in result.view_similarity)
    apart = ", ".join(f"{d:.2f}" for d in result.view_disagreement_mm)
    print(
        f"each shot registered alone: gradient correlation {own} (mean bound "
        f"{shot_set_bounds(result)[2]:.3g}), {apart} mm from the joint optimum (bound "
        f"{TOL.max_fluoro_view_disagreement_mm:g} mm)"
    )
    print(
        f"predicted TRE at the targets from the C-arm's tracking error "
        f"({_budget(args).describe()}) and the images' match ({TOL.fluoro_image_sigma_mm:g} mm "
        f"a shot): {result.predicted_tre_mm:.2f} mm "
        f"({100 * TOL.fluoro_predicted_tre_quantile:g} % value; limit {_max_tre(args):g} mm)"
    )
    print(_start_line(args.init, result, targets))  # the start it used, the change from it
    print(f"wrote {args.out}")


def _max_tre(args: argparse.Namespace) -> float:
    """The limit on the predicted TRE (mm): ``--max-tre-mm``, else ``TOL.max_tre_mm``."""
    return or_default(args.max_tre_mm, TOL.max_tre_mm)


def _bound() -> float:
    return TOL.min_fluoro_similarity


def _start_line(init, result, targets) -> str:
    """The start the registration used and its change from it (at the targets, and turned)."""
    from robot.transforms import invert_transform, transform_points

    T0, T = result.T_ref_ct_start, result.T_ref_ct
    moved = np.linalg.norm(transform_points(T, targets) - transform_points(T0, targets), axis=1)
    R = (invert_transform(T0) @ T)[:3, :3]
    deg = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    from navigation.imaging.fluoro_start import SEARCH_DEG, SEARCH_MM

    where = (
        f"--init {init}"
        if init
        else f"searched (no --init): the views' pose, +/-{SEARCH_MM:g} mm, +/-{SEARCH_DEG:g} deg"
    )
    if result.restart_deg:  # refused, and from the grid: its optimum turned
        where += (
            f" (refused there; registered from its optimum {result.restart_mm:.1f} mm off it, "
            f"turned {result.restart_deg:g} deg about the pedicles' axis)"
        )
    elif result.restart_mm > 0:  # the given start refused: registered from a grid start
        where += f" (refused there; registered from a grid start {result.restart_mm:.1f} mm off it)"
    return f"start: {where}; change from it: {moved.max():.1f} mm at the screws, {deg:.1f} deg"
