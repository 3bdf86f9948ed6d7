"""Timing helpers for the benchmarks (medians of repeats, a plain table) and the anatomy."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

# The real vertebrae the tests use (in the repository: a clone needs nothing beside it).
ANATOMY = Path(__file__).resolve().parents[1] / "tests" / "data" / "anatomy"


def median_seconds(fn: Callable[[], object], repeats: int = 5) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs (after one warm-up), seconds."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def usage_if_asked(argv: list[str], doc: str | None) -> None:
    """A benchmark run by hand-parsed positional arguments (no argparse to answer ``--help``):
    ``-h`` or ``--help`` as its first argument prints its module docstring (its command lines)
    and exits 0, rather than being read as a trial count (a traceback) or starting a run."""
    if argv[:1] in (["-h"], ["--help"]):
        print(doc or "")
        sys.exit(0)


def print_table(title: str, rows: list[tuple[str, str, str, str]]) -> None:
    """Print rows of (measure, ours, peer or ratio, target) as a fixed-width table, and keep
    it for ``docs/results.md`` (:mod:`benchmarks.results`)."""
    from benchmarks.results import record

    header = ("measure", "spine-nav", "peer / ratio", "target")
    widths = [max(len(str(r[k])) for r in [header, *rows]) for k in range(4)]
    lines = []
    for k, row in enumerate([header, *rows]):
        lines.append(
            "| " + " | ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)) + " |"
        )
        if k == 0:
            lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    print(f"\n## {title}\n")
    print("\n".join(lines))
    record(title, "\n".join(lines))
