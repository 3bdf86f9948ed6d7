"""``spine-nav phantom``: write the synthetic pig-spine phantom."""

from __future__ import annotations

import argparse
import sys

from phantoms.spine import build_phantom, parse_levels, write_phantom
from workflow.cli.registry import add_command


def cmd_phantom(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    levels = parse_levels(args.levels)
    bar = tqdm(total=len(levels), desc="phantom", file=sys.stderr, disable=None, leave=False)
    try:
        phantom = build_phantom(
            levels, args.seed, args.resolution_mm, progress=lambda _m: bar.update(1)
        )
    finally:
        bar.close()
    files = write_phantom(phantom, args.out)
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
    ph.add_argument("--out", required=True, help="output folder")
    ph.add_argument("--levels", default="L1-L6", help="a level (L3) or a range (L2-L4)")
    ph.add_argument("--seed", type=int, default=1, help="anatomical variation seed")
    ph.add_argument(
        "--resolution-mm",
        "--resolution",
        dest="resolution_mm",
        type=float,
        default=0.5,
        help="grid spacing, mm (<= 0.5)",
    )
    ph.set_defaults(handler=cmd_phantom)
