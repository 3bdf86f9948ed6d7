"""Option parsing and checks the command modules share (light: no numpy until a list of
numbers is parsed).

Every numeric option is parsed by :func:`number` or :func:`integer`, which refuse at the parser
(one line, exit 2) what is not finite or not in the option's stated range: a threshold of NaN
or of 0 would switch its check off, a count of 0 or a negative seed would fail deep inside.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable

from common.errors import InputError

# Random seeds: what numpy's SeedSequence takes, bounded so that a seed + offset stays one.
SEED_RANGE = (0, 2**32 - 1)


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (``spine-nav plan: error: ...``), exit 2."""

    def error(self, message: str) -> None:  # argparse's hook; never returns
        self.exit(2, f"{self.prog}: error: {message}\n")


def _bounds_text(lo: float | None, hi: float | None, lo_open: bool, unit: str) -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]{u}"
    if lo is not None:
        return f" {'>' if lo_open else '>='} {lo:g}{u}"
    if hi is not None:
        return f" <= {hi:g}{u}"
    return ""


def number(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    unit: str = "",
) -> Callable[[str], float]:
    """An argparse ``type``: a finite float within ``[lo, hi]`` (``(lo, hi]`` with
    ``lo_open``), else a one-line error naming the range."""
    expected = "a finite number" + _bounds_text(lo, hi, lo_open, unit)

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        inside = math.isfinite(value)
        if inside and lo is not None:
            inside = value > lo if lo_open else value >= lo
        if inside and hi is not None:
            inside = value <= hi
        if not inside:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    parse.range = (lo, hi, lo_open)  # read by the hostile tests
    return parse


def integer(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: a whole number within ``[lo, hi]``, else a one-line error."""
    expected = "a whole number" + _bounds_text(lo, hi, False, "")

    def parse(text: str) -> int:
        try:
            value = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text[:40]!r}") from None
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text[:40]!r}")
        return value

    parse.range = (lo, hi, False)
    return parse


def seed_option(parser: argparse.ArgumentParser, default: int, help: str = "random seed") -> None:
    """Add ``--seed`` (a whole number in :data:`SEED_RANGE`)."""
    parser.add_argument(
        "--seed", type=integer(*SEED_RANGE), default=default, help=f"{help} (default {default})"
    )


def only_with(value: object, option: str, needs: str, present: bool) -> None:
    """An option given where it cannot be applied is an error, never ignored: raise an
    InputError when ``value`` was given (not None/False) and ``present`` is False."""
    if value is not None and value is not False and not present:
        raise InputError(option, "options", f"{option} only with {needs}", "given without it")


def both_or_neither(first: object, second: object, options: str, expected: str) -> bool:
    """True when both options of a pair are given, False when neither is; an InputError
    (``options``: expected ``expected``, got one missing) when only one is."""
    if bool(first) != bool(second):
        raise InputError(options, "options", expected, "one missing")
    return bool(first)


def parse_numbers(text: str, count: int, option: str):
    """Parse ``"a,b,c"`` into ``count`` finite floats (an ndarray), or raise an InputError
    naming the option."""
    import numpy as np  # here: the parser itself (and --help) imports no numpy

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


def progress_bar(
    total: int, desc: str, file=None
) -> tuple[Callable[[int, int], None], Callable[[], None]]:
    """A tqdm bar on ``file`` (stderr), shown on a terminal only (quiet in pipes and logs): its
    update ``(done, total)`` and its close."""
    from tqdm import tqdm

    file = sys.stderr if file is None else file
    bar = tqdm(total=total, desc=desc, file=file, disable=None, leave=False)

    def update(done: int, new_total: int) -> None:
        if new_total != bar.total:
            bar.total = new_total
        bar.update(done - bar.n)

    return update, bar.close


def or_default(value: float | None, default: float) -> float:
    """An option's value, or its default when not given (options that may not be given where
    they cannot apply have no parser default)."""
    return default if value is None else value
