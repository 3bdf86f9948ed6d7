"""``spine-nav carm``: the C-arm shot a surgeon reads, rendered from a CT (a DRR), the screws of
a plan as metal (:mod:`navigation.carm`)."""

from __future__ import annotations

import argparse

import numpy as np

from common.errors import InputError
from navigation.formats import CARM_SHOT
from navigation.tolerances import TOL
from workflow.cli.options import integer, number, parse_numbers, seed_option
from workflow.cli.registry import add_command
from workflow.outputs import C_ARM_IMAGE, check_file_output


def cmd_carm(args: argparse.Namespace) -> int:
    from navigation.carm import (
        CArm,
        attenuation,
        check_ct_hu,
        display_window,
        fluoroscope,
        render_drr,
        shot_at,
        view_rotation,
    )
    from navigation.formats.carm import sidecar, write_shot
    from navigation.formats.ct import ct_patient, read_ct
    from navigation.formats.plan import load_plan

    view_rotation(args.view)  # a bad view is refused before any work
    inputs = {"--ct": args.ct, "--screws": args.screws}
    check_file_output(args.out, "--out", C_ARM_IMAGE, inputs)
    check_file_output(sidecar(args.out), "--out (its JSON)", CARM_SHOT, inputs)
    hu, affine = read_ct(args.ct)
    check_ct_hu(hu, str(args.ct))
    lps_of = _voxels_to_lps(affine)
    lo_hi = np.array([lps_of(np.zeros(3)), lps_of(np.array(hu.shape, float) - 1)])
    lo, hi = lo_hi.min(axis=0), lo_hi.max(axis=0)
    screws = []
    if args.screws:
        for t in load_plan(args.screws):
            for name, p in (("entry", t.entry_ct), ("tip", t.tip_ct)):
                if np.any(p < lo) or np.any(p > hi):
                    raise InputError(
                        str(args.screws),
                        f"{t.name} {name}",
                        "a screw inside the CT (is the plan of another CT?)",
                        f"{np.round(p, 1).tolist()} outside the volume",
                    )
            screws.append((t.entry_ct, t.tip_ct, t.screw.diameter_mm))
    if args.isocentre:
        iso = parse_numbers(args.isocentre, 3, "--isocentre")
        if np.any(iso < lo) or np.any(iso > hi):
            raise InputError("--isocentre", "value", "a point inside the CT (ct, mm)", str(iso))
    else:  # the centre of the bone
        idx = np.argwhere(hu > TOL.ct_bone_hu)[:: max(1, int(np.sum(hu > TOL.ct_bone_hu)) // 20000)]
        iso = lps_of(idx.astype(float)).mean(axis=0)
    carm = CArm(pixels=args.pixels)
    shot = shot_at(carm, args.view, iso)
    rng = np.random.default_rng(args.seed)
    line = fluoroscope(render_drr(attenuation(hu), affine, shot, screws), args.photons, rng)
    window = display_window(line)
    png, meta = write_shot(
        args.out,
        line,
        shot.P,
        shot.source_ct,
        args.view,
        carm.sid_mm,
        carm.pixel_mm,
        window,
        patient=ct_patient(args.ct),
    )
    print(
        f"{args.view} shot of {args.ct}: {carm.pixels} x {carm.pixels} px, source "
        f"{carm.sod_mm:g} mm from the isocentre {np.round(iso, 1).tolist()} (ct), "
        f"{len(screws)} screws as metal"
    )
    print(f"wrote {png} and {meta}")
    return 0


def _voxels_to_lps(affine: np.ndarray):
    def lps(ijk: np.ndarray) -> np.ndarray:
        ras = np.asarray(ijk, float) @ affine[:3, :3].T + affine[:3, 3]
        return ras * np.array([-1.0, -1.0, 1.0])

    return lps


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``carm``."""
    p = add_command(sub, "carm")
    p.add_argument("--ct", required=True, help="the CT (NIfTI file or DICOM series folder, HU)")
    p.add_argument("--screws", help="screws to show as metal: a plan (screw-plan/1)")
    p.add_argument(
        "--view", required=True, help="ap, lateral or oblique:DEG (the AP view turned DEG)"
    )
    p.add_argument(
        "--isocentre", help="x,y,z (ct, LPS mm) the C-arm turns about (default: the bone's centre)"
    )
    p.add_argument(
        "--pixels", type=integer(64, 2048), default=512, help="detector pixels a side (default 512)"
    )
    p.add_argument(
        "--photons",
        type=number(0.0, 1e7),
        default=20000.0,
        help="photons per pixel unattenuated, for the quantum noise (0: none; default 20000)",
    )
    seed_option(p, 0, "the detector noise's seed")
    p.add_argument("--out", required=True, help="the shot's PNG (its carm-shot/1 JSON beside it)")
    p.set_defaults(handler=cmd_carm)
