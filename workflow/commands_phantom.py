"""``spine-nav phantom``: write the synthetic pig-spine phantom."""

from __future__ import annotations

import argparse
import sys

from phantoms.spine import MAX_RESOLUTION_MM, build_phantom, parse_levels, write_phantom
from workflow.cli.options import number, seed_option
from workflow.cli.registry import add_command
from workflow.outputs import check_output_folder, output_folder


def cmd_phantom(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    levels = parse_levels(args.levels)
    check_output_folder(args.out, "phantom", overwrite=args.overwrite)  # before the work
    bar = tqdm(total=len(levels), desc="phantom", file=sys.stderr, disable=None, leave=False)
    try:
        phantom = build_phantom(
            levels, args.seed, args.resolution_mm, progress=lambda _m: bar.update(1)
        )
    finally:
        bar.close()
    with output_folder(args.out, "phantom", overwrite=args.overwrite) as work:
        files = write_phantom(phantom, work)
    print(
        f"pig-spine phantom, seed {args.seed}, {args.resolution_mm} mm grid, "
        f"cortex {phantom.truth['cortex_mm']} mm, written to {args.out} ({len(files)} files)"
    )
    print(
        "level  pedicle width L/R (mm)  corridor L/R (mm)  cortex-to-cortex L/R (mm)  "
        "triangles outer/inner"
    )
    for lvl in phantom.truth["levels"]:
        left, right = lvl["pedicles"]
        print(
            f"{lvl['level']:<6} {left['isthmus_width_mm']:5.2f} / {right['isthmus_width_mm']:5.2f}"
            f"           {left['corridor_length_mm']:5.1f} / {right['corridor_length_mm']:5.1f}"
            f"      {left['cortex_to_cortex_mm']:5.1f} / {right['cortex_to_cortex_mm']:5.1f}"
            f"                  {lvl['triangles']['outer']} / {lvl['triangles']['inner']}"
        )
    print(
        f"fiducials: {len(phantom.fiducials)} spheres (fiducials_ct.csv); reference array on "
        f"{phantom.truth['ref']['clamped_to']} (ref_geometry.json); robot array "
        "(robot_marker_geometry.json); ground truth in truth.json"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``phantom``."""
    ph = add_command(sub, "phantom")
    ph.add_argument("--out", required=True, help="output folder (new, or empty)")
    ph.add_argument("--overwrite", action="store_true", help="replace a previous phantom in --out")
    ph.add_argument("--levels", default="L1-L6", help="a level (L3) or a range (L2-L4)")
    seed_option(ph, 1, "anatomical variation seed")
    ph.add_argument(
        "--resolution-mm",
        "--resolution",
        dest="resolution_mm",
        type=number(0.0, MAX_RESOLUTION_MM, lo_open=True, unit="mm"),
        default=0.5,
        help=f"grid spacing, mm (<= {MAX_RESOLUTION_MM})",
    )
    ph.set_defaults(handler=cmd_phantom)
