"""Where ``spine-nav demo`` spends its time: wall and CPU clock of each stage.

    python -m benchmarks.demo_stages --out FOLDER [--seed 1]

Runs the demo as ``spine-nav demo --overwrite --out FOLDER`` does (the same outputs: the stages
are wrapped, nothing in them changed) and prints one row per stage: its wall time and the CPU
time of the process it runs in (``time.process_time``: every thread of that process, numba's
and open3d's included). The main process's stages run one after another; the pre-operative
C-arm stage and the drawing jobs run in child processes beside them (their rows are measured
inside the child). The last rows: the whole run (wall, the main process's CPU, the children's
CPU as the kernel counts it, spawn imports included) and the interpreter's start-up imports.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

T_START = time.perf_counter()
CPU_START = time.process_time()
CHILD_LOG = "SPINE_NAV_STAGE_LOG"  # where the child processes' timings go (a JSON-lines file)
ROWS: list[tuple[str, float, float]] = []


def _record(name: str, wall: float, cpu: float) -> None:
    """One stage's row: in this process, or appended to the children's log."""
    log = os.environ.get(CHILD_LOG)
    if os.getpid() != PARENT and log:
        with open(log, "a") as f:
            f.write(json.dumps({"stage": name, "wall_s": wall, "cpu_s": cpu}) + "\n")
    else:
        ROWS.append((name, wall, cpu))


PARENT = int(os.environ.setdefault("SPINE_NAV_STAGE_PARENT", str(os.getpid())))


def timed(name: str, fn):
    """``fn`` with its wall and CPU time recorded under ``name``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t, c = time.perf_counter(), time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            _record(name, time.perf_counter() - t, time.process_time() - c)

    return wrapper


# The child processes' jobs, as module-level functions (a spawned child unpickles them by name).
def preop_timed(*args):
    from workflow.demo.preop import preop_section

    return timed("preop (child: C-arm calibration, AP+lateral, 2D/3D)", preop_section)(*args)


def copy_timed(*args):
    from workflow.review.scene import copy_for_review

    return timed("review meshes (child: drawing process)", copy_for_review)(*args)


def sections_timed(*args):
    from workflow.demo.guidance import section_pictures

    return timed("section pictures (child: drawing process)", section_pictures)(*args)


def _instrument() -> None:
    """Wrap the demo's stages (attributes of the modules that call them)."""
    import workflow.demo.guidance as guidance
    import workflow.demo.pipeline as pipeline
    import workflow.demo.postop as postop
    import workflow.demo.preop as preop
    import workflow.study.world as world

    stages = {
        "robot_section": "robot: round trip, guide solves",
        "calibration_section": "calibration: simulated session, LM",
        "register_trial": "registration: fiducials",
        "place_screws": "guidance: 12 screws, rendered stereo tracking",
        "_review_and_live": "review pages + live session (threads)",
        "write_report": "report",
    }
    for attr, name in stages.items():
        setattr(pipeline, attr, timed(name, getattr(pipeline, attr)))
    world.phantom_case = timed("phantom: cached case loaded", world.phantom_case)
    postop.postop_section = timed("postop: CT, AP+lateral, each screw", postop.postop_section)
    preop.preop_section = preop_timed
    pipeline.copy_for_review = copy_timed
    guidance.section_pictures = sections_timed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.demo_stages")
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    from workflow.demo.pipeline import run_demo

    imports = (time.perf_counter() - T_START, time.process_time() - CPU_START)
    _instrument()
    with tempfile.NamedTemporaryFile("w", suffix=".jsonl", delete=False) as log:
        os.environ[CHILD_LOG] = log.name
    t0, c0 = time.perf_counter(), time.process_time()
    code = run_demo(args.out, args.seed, overwrite=True)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    rows = list(ROWS)
    for line in Path(log.name).read_text().splitlines():
        entry = json.loads(line)
        rows.append((entry["stage"], entry["wall_s"], entry["cpu_s"]))
    Path(log.name).unlink()
    merged: dict[str, list[float]] = {}
    for name, w, c in rows:  # the section pictures: one row for all screws
        total = merged.setdefault(name, [0.0, 0.0, 0])
        total[0], total[1], total[2] = total[0] + w, total[1] + c, total[2] + 1
    print(f"\n{'stage':58s} {'wall s':>7s} {'CPU s':>7s}")
    for name, (w, c, n) in merged.items():
        label = f"{name} x{n}" if n > 1 else name
        print(f"{label:58s} {w:7.2f} {c:7.2f}")
    print(f"{'start-up imports (main process)':58s} {imports[0]:7.2f} {imports[1]:7.2f}")
    print(f"{'demo, main process (all threads)':58s} {wall:7.2f} {cpu:7.2f}")
    child_cpu = children.ru_utime + children.ru_stime
    print(f"{'demo, child processes (spawn imports included)':58s} {'':7s} {child_cpu:7.2f}")
    return code


if __name__ == "__main__":
    sys.exit(main())
