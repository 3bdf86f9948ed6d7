"""``spine-nav demo``: the whole workflow on the built-in phantom
(:mod:`workflow.demo.pipeline`)."""

from __future__ import annotations

import argparse

from workflow.cli.options import seed_option
from workflow.cli.registry import add_command


def cmd_demo(args: argparse.Namespace) -> int:
    from workflow.demo.pipeline import run_demo

    return run_demo(args.out, args.seed, args.overwrite)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``demo``."""
    demo = add_command(sub, "demo")
    demo.add_argument("--out", default="out", help="output folder (default: out/)")
    demo.add_argument(
        "--overwrite", action="store_true", help="replace a previous demo in the --out folder"
    )
    seed_option(demo, 1)
    demo.set_defaults(handler=cmd_demo)
