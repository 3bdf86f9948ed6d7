"""``spine-nav carm``: the C-arm shot a surgeon reads, rendered from a CT (a DRR), the screws of
a plan as metal (:mod:`navigation.imaging.carm`); in the CT's frame, or as a tracked C-arm takes it
(``--frame ref``: ``P`` from the patient reference, where ``--registration`` says the patient
is; with ``--calibration``, by the simulated C-arm as built, ``P`` from its calibration and the
tracker's poses). ``carm --phantom`` takes that C-arm's shot of its calibration phantom,
``carm-phantom`` writes the phantom's bead file and ``carm-calibrate`` calibrates the C-arm
from such shots (:mod:`navigation.imaging.carm_calibration`, issue 35)."""

from __future__ import annotations

import argparse

import numpy as np

from common.errors import InputError
from navigation.formats import CARM_CALIBRATION, CARM_PHANTOM, CARM_SHOT
from navigation.tolerances import TOL
from workflow.cli.options import integer, number, parse_numbers, seed_option
from workflow.cli.registry import add_command
from workflow.outputs import C_ARM_IMAGE, check_file_output

# What a patient's shot is of: none of it goes with --phantom.
TARGET_OPTIONS = ("ct", "screws", "registration", "calibration", "isocentre", "view")


def cmd_carm(args: argparse.Namespace) -> int:
    if args.phantom:
        return _phantom_shot(args)
    if not args.ct or not args.view:
        raise InputError("--ct", "options", "--ct and --view (or --phantom)", "missing")
    if args.frame == "ref" and not args.registration:
        raise InputError("--registration", "options", "where the patient is (--frame ref)", "none")
    if args.calibration and args.frame != "ref":
        raise InputError("--calibration", "options", "a tracked C-arm's shot (--frame ref)", "ct")
    if args.calibration and args.pixels is not None:  # the calibrated detector's, not another
        raise InputError(
            "--pixels", "options", "no --pixels with --calibration (the calibrated detector's)"
        )
    return _ct_shot(args)


def _ct_shot(args: argparse.Namespace) -> int:
    from navigation.formats.carm import sidecar, write_shot
    from navigation.formats.ct import check_ct_hu, ct_patient, read_ct
    from navigation.imaging.carm import (
        CArm,
        attenuation,
        display_window,
        fluoroscope,
        render_drr,
        shot_at,
        view_rotation,
    )

    view_rotation(args.view)  # a bad view is refused before any work
    inputs = {f"--{k}": getattr(args, k) for k in ("ct", "screws", "registration", "calibration")}
    check_file_output(args.out, "--out", C_ARM_IMAGE, inputs)
    check_file_output(sidecar(args.out), "--out (its JSON)", CARM_SHOT, inputs)
    hu, affine = read_ct(args.ct)
    check_ct_hu(hu, str(args.ct))
    screws, iso = _screws_and_isocentre(args, hu, affine)
    carm = CArm(pixels=args.pixels or CArm().pixels)
    rng = np.random.default_rng(args.seed)
    frame = args.frame or "ct"
    if frame == "ref":
        line, P, carm, source = _tracked(args, hu, affine, iso, screws, rng)
    else:
        shot = shot_at(carm, args.view, iso)
        line = fluoroscope(render_drr(attenuation(hu), affine, shot, screws), args.photons, rng)
        P, source = shot.P, shot.source_ct
    window = display_window(line)
    png, meta = write_shot(
        args.out, line, P, source, args.view, carm.sid_mm, carm.pixel_mm, window, frame,
        patient=ct_patient(args.ct),
    )  # fmt: skip
    print(
        f"{args.view} shot of {args.ct}: {carm.pixels} x {carm.pixels} px, source "
        f"{carm.sod_mm:g} mm from the isocentre {np.round(iso, 1).tolist()} (ct), "
        f"{len(screws)} screws as metal, P from {frame}"
    )
    print(f"wrote {png} and {meta}")
    return 0


def _screws_and_isocentre(args: argparse.Namespace, hu: np.ndarray, affine: np.ndarray):
    """The plan's screws inside the CT's box (``--screws``; entry, tip, diameter, ct mm) and
    the point the C-arm turns about (3,; ct, mm)."""
    lps_of = _voxels_to_lps(affine)
    lo_hi = np.array([lps_of(np.zeros(3)), lps_of(np.array(hu.shape, float) - 1)])
    lo, hi = lo_hi.min(axis=0), lo_hi.max(axis=0)
    screws = _screws_inside(args.screws, lo, hi) if args.screws else []
    return screws, _isocentre(args.isocentre, hu, lps_of, lo, hi)


def _isocentre(given: str | None, hu: np.ndarray, lps_of, lo: np.ndarray, hi: np.ndarray):
    """The point the C-arm turns about (3,; ct, mm): ``--isocentre`` (inside the CT's box
    ``lo``-``hi``, else refused), or the centre of the bone (voxels above ``TOL.ct_bone_hu``)."""
    if given:
        iso = parse_numbers(given, 3, "--isocentre")
        if np.any(iso < lo) or np.any(iso > hi):
            raise InputError("--isocentre", "value", "a point inside the CT (ct, mm)", str(iso))
        return iso
    bone = hu > TOL.ct_bone_hu
    idx = np.argwhere(bone)[:: max(1, int(np.sum(bone)) // 20000)]
    return lps_of(idx.astype(float)).mean(axis=0)


def _screws_inside(path, lo: np.ndarray, hi: np.ndarray) -> list[tuple]:
    """The plan's screws (entry (3,), tip (3,), diameter; ct, mm), each end inside the CT's
    box ``lo``-``hi`` (else refused: the plan of another CT)."""
    from navigation.formats.plan import load_plan

    screws = []
    for t in load_plan(path):
        for name, p in (("entry", t.entry_ct), ("tip", t.tip_ct)):
            if np.any(p < lo) or np.any(p > hi):
                raise InputError(
                    str(path),
                    f"{t.name} {name}",
                    "a screw inside the CT (is the plan of another CT?)",
                    f"{np.round(p, 1).tolist()} outside the volume",
                )
        screws.append((t.entry_ct, t.tip_ct, t.screw.diameter_mm))
    return screws


def _tracked(args, hu, affine, iso, screws, rng) -> tuple:
    """A tracked C-arm's shot of the patient where ``--registration`` puts it: the line
    integrals, ``P`` from ref, the C-arm and its source in ref."""
    from navigation.formats.carm import read_calibration
    from navigation.formats.registration import read_registration_file
    from navigation.imaging.carm import CArm, camera_centre, carm_of_projection
    from phantoms.carm_phantom import TrackedCArm, ideal_unit, simulated_unit, tracked_patient_shot
    from phantoms.error_sources import ErrorSources, TrackerErrorModel
    from phantoms.surgical_scene import tracker_over_patient
    from robot.transforms import invert_transform

    T_ref_ct, _, _ = read_registration_file(args.registration)
    if args.calibration:
        cal, unit = read_calibration(args.calibration), simulated_unit()
        if cal.size_px != unit.pixels or abs(cal.pixel_mm - unit.pixel_mm) > 1e-6:
            raise InputError(str(args.calibration), "size_px", "this C-arm's detector", "another")
        tracker = TrackerErrorModel.sample(np.random.default_rng(args.seed + 1), ErrorSources())
    else:
        cal, unit, tracker = None, ideal_unit(args.pixels or CArm().pixels), None
    room = TrackedCArm(unit, cal, tracker, tracker_over_patient() @ invert_transform(T_ref_ct))
    L, P, _ = tracked_patient_shot(
        room, hu, affine, T_ref_ct, args.view, iso, rng, screws, args.photons
    )
    # The shot's file holds what P says (the calibration's SID), not the unit's truth.
    carm, _ = carm_of_projection(P, unit.pixels, unit.pixel_mm, str(args.calibration or "P"))
    return L, P, carm, camera_centre(P)


def _phantom_shot(args: argparse.Namespace) -> int:
    """``carm --phantom beads.json``: the simulated C-arm's shot of its calibration phantom
    (frame ``marker``, ``P`` its design's)."""
    from navigation.formats.carm import read_phantom, sidecar, write_shot
    from navigation.imaging.carm import camera_centre
    from phantoms.carm_phantom import (
        SIMULATED_UNIT_SEED,
        as_machined,
        nominal_carm,
        phantom_shot,
        simulated_unit,
    )

    for option in (*TARGET_OPTIONS, "frame", "pixels"):
        if getattr(args, option) is not None:  # the simulated C-arm's detector, its frame
            raise InputError(f"--{option}", "options", "--phantom alone (a calibration shot)")
    inputs = {"--phantom": args.phantom}
    check_file_output(args.out, "--out", C_ARM_IMAGE, inputs)
    check_file_output(sidecar(args.out), "--out (its JSON)", CARM_SHOT, inputs)
    phantom = read_phantom(args.phantom)
    unit, design = simulated_unit(), nominal_carm()
    made = as_machined(phantom, np.random.default_rng(SIMULATED_UNIT_SEED))
    L = phantom_shot(unit, made, np.random.default_rng(args.seed), args.photons)
    P = design.P_marker()
    png, meta = write_shot(
        args.out,
        L,
        P,
        camera_centre(P),
        "phantom",
        design.sid_mm,
        unit.pixel_mm,
        (0.0, float(L.max()) * 1.05),
        "marker",
    )
    print(f"calibration shot of {args.phantom}: {len(phantom.names)} beads, {unit.pixels} px")
    print(f"wrote {png} and {meta}")
    return 0


def cmd_carm_phantom(args: argparse.Namespace) -> int:
    from navigation.formats.carm import write_phantom
    from phantoms.carm_phantom import bead_phantom

    check_file_output(args.out, "--out", CARM_PHANTOM)
    phantom = bead_phantom()
    write_phantom(args.out, phantom)
    print(f"the C-arm calibration phantom: {len(phantom.names)} beads in two planes")
    print(f"wrote {args.out}")
    return 0


def cmd_carm_calibrate(args: argparse.Namespace) -> int:
    from navigation.formats.carm import read_phantom, read_shot, write_calibration
    from navigation.imaging.carm_calibration import CalibrationShot, calibrate_carm

    inputs = {"--phantom": args.phantom} | {f"--shots {k + 1}": s for k, s in enumerate(args.shots)}
    check_file_output(args.out, "--out", CARM_CALIBRATION, inputs)
    phantom = read_phantom(args.phantom)
    shots = []
    for path in args.shots:
        L, g = read_shot(path, ("marker",))
        shots.append(CalibrationShot(L, g["P"], g["pixel_mm"], str(path)))
    cal = calibrate_carm(shots, phantom)
    sources = {"shot_files": [str(s) for s in args.shots], "phantom": str(args.phantom)}
    write_calibration(args.out, cal, sources)
    u0, v0 = cal.principal_px
    print(
        f"C-arm calibrated on {cal.shots} shots of {cal.beads} beads: reprojection RMS "
        f"{cal.rms_px:.3f} px (largest {cal.max_px:.2f}, bound {TOL.max_carm_rms_px:g}); SID "
        f"{cal.sid_mm:.1f} mm, principal point ({u0:.1f}, {v0:.1f}) px, pixel {cal.pixel_mm:.4f} mm"
    )
    print(f"wrote {args.out}")
    return 0


def _voxels_to_lps(affine: np.ndarray):
    def lps(ijk: np.ndarray) -> np.ndarray:
        ras = np.asarray(ijk, float) @ affine[:3, :3].T + affine[:3, 3]
        return ras * np.array([-1.0, -1.0, 1.0])

    return lps


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``carm``, ``carm-phantom`` and ``carm-calibrate``."""
    p = add_command(sub, "carm")
    _carm_options(p)
    p.set_defaults(handler=cmd_carm)
    p = add_command(sub, "carm-phantom")
    p.add_argument("--out", required=True, help="the bead file (carm-phantom/1)")
    p.set_defaults(handler=cmd_carm_phantom)
    p = add_command(sub, "carm-calibrate")
    p.add_argument(
        "--shots", nargs="+", required=True, help="shots of the phantom (carm --phantom)"
    )
    p.add_argument("--phantom", required=True, help="the phantom's beads (carm-phantom/1)")
    p.add_argument("--out", required=True, help="the calibration (carm-calibration/1)")
    p.set_defaults(handler=cmd_carm_calibrate)


def _carm_options(p: argparse.ArgumentParser) -> None:
    """``carm``'s options: what is shot (the CT, the screws, the view, or the bead phantom),
    from which frame and C-arm, the detector and its noise, the output."""
    p.add_argument("--ct", help="the CT (NIfTI file or DICOM series folder, HU)")
    p.add_argument("--screws", help="screws to show as metal: a plan (screw-plan/1)")
    p.add_argument("--view", help="ap, lateral or oblique:DEG (the AP view turned DEG)")
    p.add_argument(
        "--frame",
        choices=("ct", "ref"),
        help="P from the CT's frame (default), or from the patient reference (a tracked C-arm)",
    )
    p.add_argument(
        "--registration", help="registration/1: where the patient is in ref (--frame ref)"
    )
    p.add_argument(
        "--calibration",
        help="carm-calibration/1: P from it and the tracked poses (the simulated C-arm as built)",
    )
    p.add_argument(
        "--phantom", help="carm-phantom/1: take a calibration shot of this bead phantom instead"
    )
    p.add_argument(
        "--isocentre", help="x,y,z (ct, LPS mm) the C-arm turns about (default: the bone's centre)"
    )
    p.add_argument(
        "--pixels",
        type=integer(64, 2048),
        help="detector pixels a side (default 512; a calibrated C-arm's is its calibration's)",
    )
    p.add_argument(
        "--photons",
        type=number(0.0, 1e7),
        default=20000.0,
        help="photons per pixel unattenuated, for the quantum noise (0: none; default 20000)",
    )
    seed_option(p, 0, "the detector noise's seed")
    p.add_argument("--out", required=True, help="the shot's PNG (its carm-shot/1 JSON beside it)")
