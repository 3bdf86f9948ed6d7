"""Option parsing and checks the command modules share (light: numpy only)."""

from __future__ import annotations

import sys
import time

import numpy as np

from common.errors import InputError


def both_or_neither(first: object, second: object, options: str, expected: str) -> bool:
    """True when both options of a pair are given, False when neither is; an InputError
    (``options``: expected ``expected``, got one missing) when only one is."""
    if bool(first) != bool(second):
        raise InputError(options, "options", expected, "one missing")
    return bool(first)


def parse_numbers(text: str, count: int, option: str) -> np.ndarray:
    """Parse ``"a,b,c"`` into ``count`` finite floats, or raise an InputError naming the option."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise InputError(option, "value", f"{count} comma-separated numbers", repr(text)) from None
    if values.shape != (count,):
        raise InputError(
            option, "value", f"{count} comma-separated numbers", f"{values.size} numbers"
        )
    if not np.all(np.isfinite(values)):
        raise InputError(option, "value", "finite numbers", repr(text))
    return values


def robot_from_option(path: str | None):
    """The robot of ``--robot FILE``, or the shipped default robot."""
    from robot.default import default_robot
    from robot.formats import load_robot

    return default_robot() if path is None else load_robot(path)


def progress(message: str) -> None:
    """One progress line on stderr, flushed."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)
