"""Study throughput (issue 12): placements per second in this process, on a local Dask cluster
of two workers, and through a real scheduler with two worker processes; rows equal across.
The study with 2D/3D registration beside the fiducial one on the same trials (issue 22,
:func:`registration_comparison`).

Peer: the same study in one process (``--workers 1``). The world (phantom, plans, poses) is
cached before timing, as it is after a study's first run.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from benchmarks.common import print_table
from workflow.cli.study import run_study
from workflow.study.engine import dask_processes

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


def registration_comparison(trials: int = 6) -> dict[str, float]:
    """The same trials (seed, phantom, robots, tracking, drilling) with each trial's patient
    registered by paired fiducials and by 2D/3D registration to tracked AP and lateral shots
    (10 mm / 5 deg starts): tip error and grade A of the corrected arm, refused trials."""
    out: dict[str, float] = {}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for reg in ("fiducial", "2d3d"):
            study = run_study(
                Path(tmp) / reg,
                trials,
                SEED,
                phantoms=1,
                workers=2,
                progress=lambda m: None,
                registration=reg,
            )
            arm = study["arms"]["corrected"]
            tip = arm["tip_error_mm"]
            per_trial = study["meta"]["seconds"] / trials
            out |= {f"{reg}_tip_mean_mm": tip["mean"], f"{reg}_grade_a": arm["grade_a"]}
            rows.append(
                (
                    f"{reg}: corrected arm tip error mean (p95), grade A",
                    f"{tip['mean']:.2f} ({tip['p95']:.2f}) mm, {100 * arm['grade_a']:.1f} %",
                    f"{arm['screws']} screws, {arm['refused']} refused; {per_trial:.0f} s a trial "
                    "(2 workers)",
                    "",
                )
            )
    print_table(f"The study, {trials} trials: fiducial vs 2D/3D registration (issue 22)", rows)
    return out


if __name__ == "__main__":
    run()
    registration_comparison()
