"""``spine-nav review``: the meshcat 3D review of a demo run."""

from __future__ import annotations

import argparse

from common.errors import InputError
from workflow.cli.options import number, only_with
from workflow.cli.registry import add_command
from workflow.formats import load_review_data
from workflow.outputs import HTML_PAGE, check_file_output
from workflow.review.scene import serve, write_html
from workflow.review.views import VIEWS


def cmd_review(args: argparse.Namespace) -> int:
    if args.html:
        check_file_output(args.html, "--html", HTML_PAGE, {"--data": args.data})
    only_with(args.seconds, "--seconds", "--serve", args.serve)
    data = load_review_data(args.data)
    if bool(args.html) == bool(args.serve):
        raise InputError(
            "--html/--serve",
            "options",
            "exactly one of --html FILE or --serve",
            "both" if args.html else "neither",
        )
    if args.html:
        path = write_html(data, args.html, args.screw, view=args.view, show_robot=not args.no_robot)
        print(
            f"wrote {path} ({'screw ' + args.screw if args.screw else 'whole spine'}); "
            "open it in a browser, no server needed"
        )
    else:
        serve(data, args.screw, args.seconds, view=args.view, show_robot=not args.no_robot)
        print("meshcat server stopped")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    rv = add_command(sub, "review")
    rv.add_argument("--data", required=True, help="review-data/1 JSON written by the demo")
    rv.add_argument("--html", help="write meshcat's self-contained static HTML here")
    rv.add_argument("--serve", action="store_true", help="run the live viewer on 127.0.0.1")
    rv.add_argument("--screw", help="one screw's scene, e.g. 'L3 left' (default: whole spine)")
    rv.add_argument(
        "--view",
        choices=VIEWS,
        help="overview (whole spine, default); with --screw: axis (down the screw, default) or "
        "side (the axial section from above), the bone cut open through the screw",
    )
    rv.add_argument("--no-robot", action="store_true", help="leave the robot out of the overview")
    rv.add_argument(
        "--seconds",
        type=number(0.0, 1e6, lo_open=True, unit="s"),
        help="with --serve: stop after this long",
    )
    rv.set_defaults(handler=cmd_review)
