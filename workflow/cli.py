"""The ``spine-nav`` command: one entry point, one subcommand per step (DESIGN section 7).

Every command exits non-zero with a one-line reason on bad input (exit 2) or when the robot
cannot do what is asked (exit 3); none leaves a half-written output file behind.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from robot.errors import LimitError, SafetyCheckError, SpineNavError

# Options whose values are comma-separated numbers that may start with "-".
NUMERIC_LIST_OPTIONS = ("--pose", "--legs", "--entry", "--target", "--direction", "--seed-pose")


def join_negative_values(argv: Sequence[str]) -> list[str]:
    """Turn ``--pose -3,0,...`` into ``--pose=-3,0,...`` so argparse takes the negative value."""
    out: list[str] = []
    args = list(argv)
    k = 0
    while k < len(args):
        arg = args[k]
        if arg in NUMERIC_LIST_OPTIONS and k + 1 < len(args) and args[k + 1].startswith("-"):
            out.append(f"{arg}={args[k + 1]}")
            k += 2
            continue
        out.append(arg)
        k += 1
    return out


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    from workflow import (
        commands_calibration,
        commands_navigation,
        commands_phantom,
        commands_review,
        commands_robot,
        commands_study,
        commands_tools,
    )

    parser = argparse.ArgumentParser(
        prog="spine-nav",
        description="Pedicle-screw navigation with a calibrated Stewart-platform robot.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    commands_robot.register(sub)
    commands_calibration.register(sub)
    commands_phantom.register(sub)
    commands_navigation.register_commands(sub)
    commands_study.register(sub)
    commands_tools.register(sub)
    commands_review.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``spine-nav``; returns the exit code (0 ok, 2 bad input, 3 refused by a limit)."""
    args_in = join_negative_values(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(args_in)
    handler: Callable[[argparse.Namespace], int] = args.handler
    name = " ".join(filter(None, (args.command, getattr(args, "robot_command", None))))
    try:
        return handler(args)
    except (LimitError, SafetyCheckError) as exc:
        print(f"spine-nav {name}: refused: {exc}", file=sys.stderr)
        return 3
    except SpineNavError as exc:
        print(f"spine-nav {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"spine-nav {name}: interrupted; no output was left half-written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
