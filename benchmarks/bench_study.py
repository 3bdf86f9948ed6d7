"""Study throughput (issue 12): placements per second in this process, on a local Dask cluster
of two workers, and through a real scheduler with two worker processes; rows equal across.

Peer: the same study in one process (``--workers 1``). The world (phantom, plans, poses) is
cached before timing, as it is after a study's first run.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from benchmarks.common import print_table
from workflow.commands_study import run_study
from workflow.study import dask_processes

TRIALS = 24
SEED = 1


def _study(out: Path, **kwargs) -> tuple[float, float, str]:
    """Placements per second over the whole study (start-up included) and in the steady
    state (from the first trial in to the last), and the rows."""
    stamps = []
    study = run_study(
        out,
        TRIALS,
        SEED,
        phantoms=1,
        progress=lambda m: None,
        on_trial=lambda done, total: stamps.append((done, time.perf_counter())),
        **kwargs,
    )
    m = study["meta"]
    per_trial = m["placements"] / m["trials"]
    (d0, t0), (d1, t1) = stamps[0], stamps[-1]
    steady = per_trial * (d1 - d0) / (t1 - t0)
    return m["placements"] / m["seconds"], steady, (out / "screws.csv").read_text()


def run() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run_study(tmp / "warm", 1, SEED, phantoms=1, workers=1, progress=lambda m: None)
        one, one_s, ref = _study(tmp / "one", workers=1)
        two, two_s, rows_two = _study(tmp / "two", workers=2)
        with dask_processes(2) as (address, _):
            cl, cl_s, rows_cl = _study(tmp / "cluster", scheduler=address)
    same = rows_two == ref and rows_cl == ref
    rows = [
        (
            "in-process, 1 worker (placements/s: whole study; steady)",
            f"{one:.1f}; {one_s:.1f}",
            "peer",
            "",
        ),
        (
            "dask local cluster, 2 workers",
            f"{two:.1f}; {two_s:.1f}",
            f"x{two / one:.2f}; x{two_s / one_s:.2f}",
            "steady ~x2 on 2 cores",
        ),
        (
            "dask scheduler + 2 worker processes",
            f"{cl:.1f}; {cl_s:.1f}",
            f"x{cl / one:.2f}; x{cl_s / one_s:.2f}",
            "steady ~x2 on 2 cores",
        ),
        ("screws.csv equal across the three", "yes" if same else "NO", "", "identical"),
    ]
    print_table(f"Study throughput, {TRIALS} trials x 36 placements (issue 12)", rows)
    return {"one": one_s, "two": two_s, "cluster": cl_s, "same": float(same)}


if __name__ == "__main__":
    run()
