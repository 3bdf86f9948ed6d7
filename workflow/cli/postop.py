"""``spine-nav postop --ct CT --plan plan.json --shots AP.png LAT.png --out postop.json``: the
placed screws measured on post-operative C-arm shots and compared with their plan
(:mod:`navigation.imaging.postop`), written as ``postop-check/1``."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from common.errors import InputError
from navigation.formats import POSTOP_CHECK
from workflow.cli.options import only_with, progress_bar
from workflow.cli.registry import add_command
from workflow.outputs import check_file_output, check_output_folder, output_folder


def postop_check(
    hu: np.ndarray,
    affine: np.ndarray,
    ct_source: str,
    plan: list,
    shot_paths: list[Path],
    T_ref_ct: np.ndarray | None,
    ct_patient: str | None = None,
) -> tuple[list, list[tuple], list]:
    """Read and check the shots (exposure, views), align each to its CT (a registration's error
    taken out; refused beyond it), then measure the plan's screws on them; returns the measured
    screws, the plan's rows they answer and the aligned shots.
    ``T_ref_ct`` brings shots of a tracked C-arm (frame ``ref``) into the CT; ``ct_patient``
    (the CT's declared patient, or None) must be every shot's that declares one."""
    from navigation.imaging.postop import check_screws, element_px
    from navigation.imaging.postop_shots import aligned

    shots, read = _read_shots(hu, affine, ct_source, shot_paths, T_ref_ct, ct_patient)
    rows = [(t.name, t.entry_ct, t.tip_ct, t.screw.diameter_mm, t.screw.length_mm) for t in plan]
    size = element_px(shots, rows)
    shots = [
        aligned(shot, size, rows, str(path)) for (path, _, _), shot in zip(read, shots, strict=True)
    ]
    update, close = progress_bar(len(rows), "screws fitted")
    try:
        return check_screws(shots, rows, on_progress=update), rows, shots
    finally:
        close()


def _read_shots(hu, affine, ct_source: str, shot_paths, T_ref_ct, ct_patient) -> tuple:
    """The shots read and checked (exposure, square detector, patient, views), each with the
    CT's DRR at its pose (:func:`navigation.imaging.postop_shots.postop_shot`): the shots and
    what was read (path, line integrals, geometry)."""
    from navigation.formats.carm import read_shot
    from navigation.formats.ct import check_ct_hu
    from navigation.imaging.carm import CArm, attenuation, check_exposure, check_views
    from navigation.imaging.postop_shots import postop_shot
    from navigation.patient import check_same_patient

    read = [(Path(path), *read_shot(path)) for path in shot_paths]
    if T_ref_ct is None and any(g["frame"] == "ref" for _, _, g in read):
        raise InputError(
            "--registration", "options", "the registration of shots taken in ref", "none"
        )
    check_ct_hu(hu, ct_source)
    for path, L, g in read:
        check_same_patient(ct_patient, g["patient"], str(path))
        check_exposure(L, g["saturated"], str(path))
        w, h = g["size_px"]
        if w != h:
            raise InputError(str(path), "size_px", "a square detector", f"{w} x {h}")
    mu = attenuation(hu)
    shots = []
    for path, L, g in read:
        w = int(g["size_px"][0])
        P_ct = g["P"] if g["frame"] == "ct" else g["P"] @ T_ref_ct
        carm = CArm(detector_mm=g["pixel_mm"] * w, pixels=w)  # the detector: the rest is P's
        shots.append(postop_shot(L, mu, affine, P_ct, carm, g["view"] or path.stem, g["saturated"]))
    check_views([s.beam for s in shots], "--shots")
    return shots, read


def cmd_postop(args: argparse.Namespace) -> int:
    from navigation.formats.ct import ct_patient, read_ct
    from navigation.formats.plan import load_plan
    from navigation.formats.postop import postop_to_dict, save_postop
    from navigation.formats.registration import read_registration_file
    from navigation.imaging.postop_figures import write_postop_figures

    if len(args.shots) < 2:  # before reading anything
        raise InputError("--shots", "shots", "two or more shots of different views", "one")
    only_with(args.overwrite, "--overwrite", "--figures", bool(args.figures))
    inputs = {"--ct": args.ct, "--plan": args.plan, "--registration": args.registration}
    inputs |= {f"--shots {k + 1}": f for k, f in enumerate(args.shots)}
    check_file_output(args.out, "--out", POSTOP_CHECK, inputs)
    paths = inputs | {"--out": args.out}
    if args.figures:
        check_output_folder(args.figures, "postop", paths, args.overwrite, "--figures")
    plan = load_plan(args.plan)
    T_ref_ct = None
    if args.registration:
        T_ref_ct, _, _ = read_registration_file(args.registration)
    hu, affine = read_ct(args.ct)
    measured, rows, shots = postop_check(
        hu, affine, str(args.ct), plan, args.shots, T_ref_ct, ct_patient(args.ct)
    )
    sources = {"shots": [str(p) for p in args.shots], "ct": str(args.ct), "plan": str(args.plan)}
    if args.figures:  # the pictures first: the check's file is written only with them
        with output_folder(args.figures, "postop", paths, args.overwrite, "--figures") as work:
            write_postop_figures(work, shots, plan, measured)
    save_postop(args.out, postop_to_dict(measured, rows, sources))
    print(summary(measured, shots, registered=T_ref_ct is not None))
    if args.figures:
        print(f"wrote a picture per shot (*_check.png) and per screw in {args.figures}")
    print(f"wrote {args.out}")
    return 0


def summary(measured: list, shots: list, registered: bool) -> str:
    """The check, a line per shot's alignment and per screw. ``registered``: the shots came
    into the CT by a registration (tracked C-arm, frame ref), whose error the alignment takes
    out; else they were in the CT's frame already and the alignment takes out their pose's."""
    from navigation.tolerances import TOL

    lines = [
        f"post-operative check of {len(measured)} planned screws (on plan: entry within "
        f"{TOL.postop_entry_mm:g} mm, axis within {TOL.postop_angle_deg:g} deg)"
    ]
    if not registered:
        lines.append("  no registration: the shots are in the CT's frame (an untracked C-arm)")
    what = "the registration's error at the screws" if registered else "the shot's pose error"
    for s in shots:
        lines.append(
            f"  {s.name} shot aligned to the CT by {np.linalg.norm(s.shift_px):.1f} px "
            f"({what}, taken out)"
        )
    for m in measured:
        if m.status == "absent":
            lines.append(f"  {m.name:<10} absent: no metal where it was planned in any shot")
            continue
        if m.status == "outside":
            lines.append(f"  {m.name:<10} not measured: outside a shot's field")
            continue
        shared = sorted({o for s in m.shadows.values() for o in s.overlaps})
        note = f"; shares shots with {', '.join(shared)}" if shared else ""
        lines.append(
            f"  {m.name:<10} {'on plan' if m.on_plan else 'OFF PLAN'}: entry "
            f"{m.entry_deviation_mm:.2f} mm, tip {m.tip_deviation_mm:.2f} mm, axis "
            f"{np.degrees(m.angle_rad):.2f} deg from the plan; length {m.length_mm:.1f} mm{note}"
        )
    return "\n".join(lines)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``postop``."""
    p = add_command(sub, "postop")
    p.add_argument(
        "--ct",
        required=True,
        help="the pre-operative CT the plan was made on (NIfTI or DICOM folder, HU)",
    )
    p.add_argument("--plan", required=True, help="the plan (screw-plan/1)")
    p.add_argument(
        "--shots", required=True, nargs="+", help="two or more post-operative shots (carm-shot/1)"
    )
    p.add_argument(
        "--registration", help="registration/1 (T_ref_ct) for shots of a tracked C-arm (frame ref)"
    )
    p.add_argument("--out", required=True, help="the check (postop-check/1)")
    p.add_argument(
        "--figures", help="folder for a picture per shot and per screw: planned and measured axes"
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace a previous --figures folder of postop"
    )
    p.set_defaults(handler=cmd_postop)
