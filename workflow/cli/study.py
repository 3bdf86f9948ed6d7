"""``spine-nav evaluate``: the phantom accuracy study."""

from __future__ import annotations

import argparse
import datetime as dt
import math
import sys
import time
from pathlib import Path

from common.errors import InputError
from common.files import write_json
from navigation.tolerances import TOL
from phantoms.error_sources import ErrorSources
from workflow.cli.options import integer, number, only_with, progress_bar, seed_option
from workflow.cli.registry import add_command
from workflow.formats import write_screws_csv
from workflow.outputs import check_output_folder, output_folder
from workflow.study.engine import study_engine, world_for
from workflow.study.report import write_report
from workflow.study.results import ARMS, REGISTRATIONS, STATUSES, summarise


def _check_study_options(trials: int, phantoms: int, workers: int | None, registration: str):
    """The study's counts at least 1 (workers: or None, the default) and a known registration."""
    if trials < 1:
        raise InputError("--trials", "trials", "at least 1", str(trials))
    if phantoms < 1:
        raise InputError("--phantoms", "phantoms", "at least 1", str(phantoms))
    if registration not in REGISTRATIONS:
        raise InputError("--registration", "registration", f"one of {REGISTRATIONS}", registration)
    if workers is not None and workers < 1:
        raise InputError("--workers", "workers", "at least 1", str(workers))


def run_study(
    out: Path,
    trials: int,
    seed: int,
    phantoms: int = 2,
    workers: int | None = None,
    progress=None,
    scheduler: str | None = None,
    overwrite: bool = False,
    on_trial=None,
    margin_mm: float = TOL.margin_mm,
    registration: str = "fiducial",
) -> dict:
    """Run the study and write every output into ``out`` (:func:`workflow.outputs.output_folder`:
    written in a temporary folder beside it and swapped into place, so a study stopped
    half-way leaves the previous one or nothing; ``overwrite`` replaces only a previous
    study's folder holding nothing else). The phantoms are planned with ``margin_mm`` and the
    guide interlock requires it."""
    _check_study_options(trials, phantoms, workers, registration)
    check_output_folder(out, "evaluate", overwrite=overwrite)
    if not out.parent.is_dir():
        raise InputError(str(out), "--out", "a folder whose parent exists", str(out.parent))
    say = progress or (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    with study_engine(scheduler, workers, trials) as engine:
        world_for(seed, phantoms, say, margin_mm=margin_mm)  # built once, before the workers
        update, close = progress_bar(trials, "trials")

        def tick(done: int, total: int) -> None:
            update(done, total)
            if on_trial is not None:
                on_trial(done, total)

        try:
            results = engine.run(seed, phantoms, trials, tick, margin_mm, registration)
        finally:
            close()
        used, name = engine.workers, engine.name
    seconds = time.perf_counter() - t0
    summary = summarise(results)
    meta = {
        "trials": trials,
        "placements": len(results),
        "seconds": seconds,
        "seed": seed,
        "date": dt.date.today().isoformat(),
        "phantoms": phantoms,
        "workers": used,
        "engine": name,
        "error_sources": ErrorSources().to_dict(),
        "planning_margin_mm": margin_mm,
        "registration": registration,
    }
    with output_folder(out, "evaluate", overwrite=overwrite) as work:
        write_screws_csv(work / "screws.csv", results)
        write_json(work / "summary.json", {"meta": meta, "arms": _no_nan(summary)})
        write_report(work, results, summary, meta)
    return {"meta": meta, "arms": summary}


def _no_nan(value):
    """The summary as JSON holds it: a rate of no screws (NaN: every trial refused) as null."""
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def print_summary(study: dict) -> None:
    m = study["meta"]
    print(
        f"{m['trials']} trials, {m['placements']} screw rows in {m['seconds']:.1f} s "
        f"({m['engine']}, {m['workers']} worker{'s' if m['workers'] != 1 else ''})"
    )
    counts = {k: sum(study["arms"][a]["status"][k] for a in ARMS) for k in STATUSES}
    print("status: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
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
    only_with(
        args.workers, "--workers", "a local cluster (not with --scheduler)", not args.scheduler
    )
    study = run_study(
        Path(args.out),
        args.trials,
        args.seed,
        args.phantoms,
        workers=args.workers,
        scheduler=args.scheduler,
        overwrite=args.overwrite,
        margin_mm=args.margin_mm,
        registration=args.registration,
    )
    print_summary(study)
    print(f"wrote {Path(args.out) / 'report.md'}, report.html, screws.csv and the plots")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    ev = add_command(sub, "evaluate")
    ev.add_argument(
        "--trials",
        type=integer(1, 10_000_000),
        default=28,
        help="trials (12 screws x 3 arms each; default 28)",
    )
    seed_option(ev, 1)
    ev.add_argument(
        "--phantoms", type=integer(1, 100), default=2, help="phantoms in the pool (default 2)"
    )
    ev.add_argument("--out", default="out/evaluation", help="output folder (must not exist)")
    ev.add_argument(
        "--overwrite", action="store_true", help="replace a previous study in the --out folder"
    )
    ev.add_argument(
        "--margin-mm",
        type=number(*TOL.margin_range_mm, lo_open=True, unit="mm"),
        default=TOL.margin_mm,
        help=f"the planning margin the phantoms are planned with and guide requires (default "
        f"{TOL.margin_mm:g}; 0.5 shows where grade A can fail)",
    )
    ev.add_argument(
        "--registration",
        choices=REGISTRATIONS,
        default="fiducial",
        help="how each trial registers the patient: paired fiducials touched with the pointer "
        "(default) or 2d3d, the CT to tracked AP and lateral C-arm shots (about a minute a trial)",
    )
    ev.add_argument("--scheduler", help="run the trials on this Dask scheduler (tcp://host:8786)")
    ev.add_argument(
        "--workers",
        type=integer(1, 1024),
        help="local cluster size (default: the cores, at most one per trial; 1: in-process)",
    )
    ev.set_defaults(handler=cmd_evaluate)
