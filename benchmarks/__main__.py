"""``python -m benchmarks [NAME ...]``: run the benchmarks (all, or the named ones), print their
tables, and write them into ``docs/results.md`` and ``docs/results.json``."""

from __future__ import annotations

import importlib
import platform
import sys
import time

from benchmarks.results import save, take_tables

# Each name: the functions of its module that measure, in order. ``make bench`` runs them all.
BENCHES: dict[str, tuple[str, ...]] = {
    "robot": ("run",),
    "calibration": ("run",),
    "uncertainty": ("run",),
    "phantom": ("run", "morphometry_table"),
    "carm": ("run",),
    "carm_calibration": ("run",),
    "navigation": ("run",),
    "planning": ("run",),
    "sizing": ("run",),
    "length_rule": ("run",),
    "safety": ("run",),
    "study": ("run", "registration_comparison"),
    "sensitivity": ("run",),
    "live": ("run",),
    "live_view": ("run",),
    "cli": ("run",),
}


def run_bench(name: str) -> None:
    """Run one benchmark's functions and save its tables and figures."""
    module = importlib.import_module(f"benchmarks.bench_{name}")
    figures = {}
    take_tables()
    for fn in BENCHES[name]:
        figures[fn] = getattr(module, fn)()
    save(name, figures, take_tables())


def main(argv: list[str] | None = None) -> int:
    names = list(sys.argv[1:] if argv is None else argv) or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        print(f"benchmarks: unknown {', '.join(unknown)}; known: {', '.join(BENCHES)}")
        return 2
    print(
        f"# spine-nav benchmarks, {time.strftime('%Y-%m-%d')}, {platform.node()}, "
        f"{platform.processor() or platform.machine()}, Python {platform.python_version()}"
    )
    print("Medians of repeated runs; ratios against the peer measured in the same run.")
    for name in names:
        run_bench(name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
