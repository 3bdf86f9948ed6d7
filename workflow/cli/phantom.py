"""``spine-nav phantom``: write the synthetic pig-spine phantom."""

from __future__ import annotations

import argparse
import sys

from phantoms.ct import Scanner
from phantoms.spine import MAX_RESOLUTION_MM, build_phantom, parse_levels, write_phantom
from workflow.cli.options import number, only_with, seed_option
from workflow.cli.registry import add_command
from workflow.outputs import check_output_folder, output_folder

DICOM_FOLDER = "ct_dicom"  # the CT as a series, one CT Image Storage file a slice


def cmd_phantom(args: argparse.Namespace) -> int:
    levels = parse_levels(args.levels)
    only_with(args.ct_voxel_mm, "--ct-voxel-mm", "--ct", args.ct)
    only_with(args.dicom, "--dicom", "--ct", args.ct)
    check_output_folder(args.out, "phantom", overwrite=args.overwrite)  # before the work
    phantom = _built(levels, args.seed, args.resolution_mm)
    voxel = args.ct_voxel_mm or Scanner().voxel_mm
    ct = _scanned(phantom, args.seed, voxel) if args.ct else None
    with output_folder(args.out, "phantom", overwrite=args.overwrite) as work:
        files = write_phantom(phantom, work)
        if ct is not None:
            from phantoms.ct import write_ct

            files += write_ct(ct, work)
            if args.dicom:
                from navigation.formats.dicom import write_dicom_series

                files += write_dicom_series(ct.hu, ct.affine, work / DICOM_FOLDER)
    print(
        f"pig-spine phantom, seed {args.seed}, {args.resolution_mm} mm grid, "
        f"cortex {phantom.truth['cortex_mm']} mm, written to {args.out} ({len(files)} files)"
    )
    _print_levels(phantom.truth["levels"])
    scanned = ""
    if ct is not None:
        dicom = f"; as a DICOM series in {DICOM_FOLDER}/" if args.dicom else ""
        scanned = (
            f"; CT {ct.hu.shape[0]}x{ct.hu.shape[1]}x{ct.hu.shape[2]} voxels of "
            f"{voxel} mm (ct.nii.gz, labels.nii.gz{dicom})"
        )
    print(
        f"fiducials: {len(phantom.fiducials)} spheres (fiducials_ct.csv); reference array on "
        f"{phantom.truth['ref']['clamped_to']} (ref_geometry.json); robot array "
        "(robot_marker_geometry.json); ground truth in truth.json" + scanned
    )
    return 0


def _built(levels, seed: int, resolution_mm: float):
    """The phantom's levels built, with a bar per level on a terminal (tqdm; quiet in pipes)."""
    from tqdm import tqdm

    bar = tqdm(total=len(levels), desc="phantom", file=sys.stderr, disable=None, leave=False)
    try:
        return build_phantom(levels, seed, resolution_mm, progress=lambda _m: bar.update(1))
    finally:
        bar.close()


def _scanned(phantom, seed: int, voxel_mm: float):
    """The phantom's CT (HU) and label map, the scanner's noise drawn apart from the anatomy."""
    import numpy as np

    from phantoms.ct import phantom_ct

    return phantom_ct(
        [(r.name, r.outer, r.inner) for r in phantom.levels],
        phantom.fiducials,
        phantom.truth["base_plate"]["top_y_mm"],
        np.random.default_rng([seed, 22]),  # the scanner's noise, apart from anatomy
        Scanner(voxel_mm=voxel_mm),
    )


def _print_levels(levels: list[dict]) -> None:
    """A line per level: its pedicles' widths, corridors, cortex-to-cortex, triangles."""
    print(
        "level  pedicle width L/R (mm)  corridor L/R (mm)  cortex-to-cortex L/R (mm)  "
        "triangles outer/inner"
    )
    for lvl in levels:
        left, right = lvl["pedicles"]
        print(
            f"{lvl['level']:<6} {left['isthmus_width_mm']:5.2f} / {right['isthmus_width_mm']:5.2f}"
            f"           {left['corridor_length_mm']:5.1f} / {right['corridor_length_mm']:5.1f}"
            f"      {left['cortex_to_cortex_mm']:5.1f} / {right['cortex_to_cortex_mm']:5.1f}"
            f"                  {lvl['triangles']['outer']} / {lvl['triangles']['inner']}"
        )


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``phantom``."""
    ph = add_command(sub, "phantom")
    ph.add_argument("--out", required=True, help="output folder (new, or empty)")
    ph.add_argument("--overwrite", action="store_true", help="replace a previous phantom in --out")
    ph.add_argument(
        "--levels",
        default="L1-L6",
        help="the pig's levels: a level (L3), a range (T14-L2) or all (T10-T15, L1-L6)",
    )
    seed_option(ph, 1, "anatomical variation seed")
    ph.add_argument(
        "--resolution-mm",
        "--resolution",
        dest="resolution_mm",
        type=number(0.0, MAX_RESOLUTION_MM, lo_open=True, unit="mm"),
        default=0.5,
        help=f"grid spacing, mm (<= {MAX_RESOLUTION_MM})",
    )
    ph.add_argument(
        "--ct",
        action="store_true",
        help="also write its CT (ct.nii.gz, HU) and label map (labels.nii.gz, VerSe numbering)",
    )
    ph.add_argument(
        "--ct-voxel-mm",
        type=number(0.5, 1.0, unit="mm"),
        help="the CT's voxel, mm (0.5-1.0, default 0.8; with --ct)",
    )
    ph.add_argument(
        "--dicom",
        action="store_true",
        help=f"also write the CT as a DICOM series ({DICOM_FOLDER}/, a file a slice; with --ct)",
    )
    ph.set_defaults(handler=cmd_phantom)
