"""The ``spine-nav`` command: one entry point, one subcommand per step (docs/design.md section 7).

Every command exits non-zero with a one-line reason on bad input (exit 2) or when the robot
cannot do what is asked (exit 3); none leaves a half-written output file behind.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import importlib
import os
import signal
import sys
from collections.abc import Callable, Sequence

from common.errors import SafetyCheckError, SpineNavError
from common.processes import Terminated, terminate_as_interrupt
from robot.errors import LimitError
from workflow.cli.options import OneLineParser
from workflow.cli.registry import COMMANDS, MODULE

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


def _command_of(argv: Sequence[str]) -> str | None:
    """The command word of a command line (the first argument that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser: every command listed, and the options of ``command``'s module
    registered (every module's when ``command`` is None, none for ``""``); the others stay
    unloaded."""
    parser = OneLineParser(
        prog="spine-nav",
        description="Pedicle-screw navigation with a calibrated Stewart-platform robot.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    if command is None:
        wanted = set(MODULE.values())
    else:  # "" (no command word, e.g. --help) or an unknown word: no module at all
        wanted = {MODULE[command]} if command in MODULE else set()
    # In the table's order (a module's commands are adjacent there); the commands of modules
    # not loaded are listed in --help and never parsed.
    for name, module, text in COMMANDS:
        if name in sub.choices:
            continue
        if module in wanted:
            importlib.import_module(module).register(sub)
        else:
            sub.add_parser(name, help=text, add_help=False)
    return parser


def _one_line(exc: BaseException) -> str:
    """An error's message on one line (a message never spans lines on the terminal)."""
    return " ".join(str(exc).split())


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``spine-nav``; returns the exit code (0 ok, 2 bad input, 3 refused by a limit)."""
    args_in = join_negative_values(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_of(args_in) or "")
    try:
        args = parser.parse_args(args_in)
    except SystemExit as exc:  # --help (0) or an option refused by the parser (2, one line)
        return int(exc.code or 0)
    handler: Callable[[argparse.Namespace], int] = args.handler
    if os.environ.get("SPINE_NAV_DEBUG") and hasattr(signal, "SIGUSR1"):
        # Debugging a command that does not end: SIGUSR1 prints every thread's stack to stderr.
        with contextlib.suppress(AttributeError, OSError):  # no stderr with a file descriptor
            faulthandler.register(signal.SIGUSR1, file=sys.__stderr__, all_threads=True)
    name = " ".join(filter(None, (args.command, getattr(args, "robot_command", None))))
    try:
        with terminate_as_interrupt():
            return handler(args)
    except (LimitError, SafetyCheckError) as exc:
        print(f"spine-nav {name}: refused: {_one_line(exc)}", file=sys.stderr)
        return 3
    except SpineNavError as exc:
        print(f"spine-nav {name}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"spine-nav {name}: interrupted; no output was left half-written", file=sys.stderr)
        return 128 + exc.signum if isinstance(exc, Terminated) else 130
    except Exception as exc:  # a bug: one line, never a traceback (SPINE_NAV_DEBUG=1 shows it)
        if os.environ.get("SPINE_NAV_DEBUG"):
            raise
        print(
            f"spine-nav {name}: internal error ({type(exc).__name__}: {_one_line(exc)}); nothing "
            "was left "
            "half-written; please report it (SPINE_NAV_DEBUG=1 shows where)",
            file=sys.stderr,
        )
        return 70
