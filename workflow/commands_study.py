"""``spine-nav evaluate``: the phantom accuracy study."""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import tempfile
import time
from pathlib import Path

from phantoms.error_sources import ErrorSources
from robot.default import default_robot
from robot.errors import InputError
from robot.files import write_json
from workflow.evaluation import ARMS, run_trial, summarise, write_screws_csv
from workflow.study_report import write_report
from workflow.world import calibration_poses, phantom_case, robot_case

_WORKER: dict = {}


def _init_worker(seed: int, phantoms: int) -> None:
    """Load the phantoms, plans and poses once per worker process (from the disk cache)."""
    nominal = default_robot()
    _WORKER.update(
        nominal=nominal,
        cases=[phantom_case(seed * 100 + k) for k in range(phantoms)],
        poses=calibration_poses(nominal),
        seed=seed,
    )


def _run_one(trial: int) -> list:
    w = _WORKER
    with tempfile.TemporaryDirectory() as tmp:
        robot = robot_case(w["nominal"], w["seed"] * 10_000 + trial, w["poses"], Path(tmp))
    case = w["cases"][trial % len(w["cases"])]
    return run_trial(trial, w["nominal"], case, robot, seed=w["seed"] * 10_000 + trial)


def run_study(
    out: Path, trials: int, seed: int, phantoms: int = 2, workers: int | None = None, progress=None
) -> dict:
    """Run the study (trials spread over the cores) and write every output into ``out``."""
    import concurrent.futures as cf
    import os

    from tqdm import tqdm

    if trials < 1:
        raise InputError("--trials", "trials", "at least 1", str(trials))
    if phantoms < 1:
        raise InputError("--phantoms", "phantoms", "at least 1", str(phantoms))
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    nominal = default_robot()
    say("preparing phantoms and plans (cached after the first run)")
    for k in range(phantoms):
        phantom_case(seed * 100 + k, progress=say)
    say("preparing observability-optimal calibration poses (cached)")
    calibration_poses(nominal)
    workers = workers or min(os.cpu_count() or 1, 2, trials)
    results = []
    bar = tqdm(total=trials, desc="trials", file=sys.stderr, disable=None)
    if workers > 1:
        with cf.ProcessPoolExecutor(
            workers, initializer=_init_worker, initargs=(seed, phantoms)
        ) as pool:
            for rows in pool.map(_run_one, range(trials)):
                results += rows
                bar.update(1)
    else:
        _init_worker(seed, phantoms)
        for trial in range(trials):
            results += _run_one(trial)
            bar.update(1)
    bar.close()
    seconds = time.perf_counter() - t0
    summary = summarise(results)
    meta = {
        "trials": trials,
        "placements": len(results),
        "seconds": seconds,
        "seed": seed,
        "date": dt.date.today().isoformat(),
        "phantoms": phantoms,
        "error_sources": ErrorSources().to_dict(),
    }
    write_screws_csv(out / "screws.csv", results)
    write_json(out / "summary.json", {"meta": meta, "arms": summary})
    write_report(out, results, summary, meta)
    return {"meta": meta, "arms": summary}


def print_summary(study: dict) -> None:
    m = study["meta"]
    print(f"{m['trials']} trials, {m['placements']} screw placements in {m['seconds']:.1f} s")
    print(
        f"{'arm':<11} {'screws':>6} {'entry mm':>9} {'tip mm':>8} {'angle deg':>10} "
        f"{'tip p95':>8} {'grade A':>8} {'A+B':>7}"
    )
    for arm in ARMS:
        s = study["arms"][arm]
        if not s["screws"]:
            print(f"{arm:<11} {0:>6}  (all refused)")
            continue
        print(
            f"{arm:<11} {s['screws']:>6} {s['entry_error_mm']['mean']:>9.3f} "
            f"{s['tip_error_mm']['mean']:>8.3f} {s['angle_error_deg']['mean']:>10.3f} "
            f"{s['tip_error_mm']['p95']:>8.3f} {100 * s['grade_a']:>7.1f}% "
            f"{100 * s['grade_ab']:>6.1f}%"
        )


def cmd_evaluate(args: argparse.Namespace) -> int:
    study = run_study(Path(args.out), args.trials, args.seed, args.phantoms)
    print_summary(study)
    print(f"wrote {args.out}/report.md, report.html, screws.csv and the plots")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    ev = sub.add_parser("evaluate", help="the phantom accuracy study (three arms)")
    ev.add_argument("--trials", type=int, default=28, help="trials (12 screws x 3 arms each)")
    ev.add_argument("--seed", type=int, default=1)
    ev.add_argument("--phantoms", type=int, default=2, help="phantoms in the pool")
    ev.add_argument("--out", default="out/evaluation", help="output folder")
    ev.set_defaults(handler=cmd_evaluate)
