"""Command latency (issue 12): each command imports only what it needs.

Side by side in one run, medians of fresh interpreter starts: the bare ``import numpy,
scipy.optimize`` (the baseline any numerical Python command pays), ``spine-nav --help``,
``spine-nav robot ik`` and ``spine-nav robot fk`` (targets 2x, 3x and 4x the baseline).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import print_table

REPEATS = 7
CLI = [str(Path(sys.executable).parent / "spine-nav")]
COMMANDS = {
    "import numpy, scipy.optimize (baseline)": [
        sys.executable,
        "-c",
        "import numpy, scipy.optimize",
    ],
    "spine-nav --help": [*CLI, "--help"],
    "spine-nav robot ik --pose 5,-3,2,4,-2,10": [*CLI, "robot", "ik", "--pose", "5,-3,2,4,-2,10"],
    "spine-nav robot fk --legs 1,2,3,4,5,6": [*CLI, "robot", "fk", "--legs", "1,2,3,4,5,6"],
}
TARGETS = (None, 2.0, 3.0, 4.0)


def _seconds(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def run() -> dict[str, float]:
    for cmd in COMMANDS.values():  # warm the file cache (and numba's compiled kernel cache)
        _seconds(cmd)
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(REPEATS):  # interleaved, so a busy moment hits every command alike
        for name, cmd in COMMANDS.items():
            times[name].append(_seconds(cmd))
    med = {name: float(np.median(v)) for name, v in times.items()}
    base = next(iter(med.values()))
    rows = []
    res = {}
    for (name, s), target in zip(med.items(), TARGETS, strict=True):
        ratio = s / base
        res[name] = ratio
        rows.append(
            (
                name,
                f"{1000 * s:.0f} ms",
                f"x{ratio:.2f}" if target else "1",
                f"<= x{target:.0f}" if target else "",
            )
        )
    print_table("Command latency against the bare numpy + scipy.optimize import (issue 12)", rows)
    return res


if __name__ == "__main__":
    run()
