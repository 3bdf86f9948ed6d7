"""The accuracy study's sensitivity to each error source: the error budget.

Each source group of :data:`phantoms.error_sources.SOURCE_GROUPS` is scaled (0.5x-4x) with the
others at their stated values, and the study's trials are run again
(:func:`workflow.study.engine.run_one_trial`, every source on its own random stream, so the other
sources' draws stay the same). For each source and scale: the grade-A rate and the 95th
percentile of the tip error of the screws placed in one arm; and the scale at which grade A
falls below the target: how much worse than assumed each source may be before the robot no
longer keeps its screws in bone, what a device engineer designs to.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from navigation.tolerances import TOL
from phantoms.error_sources import SOURCE_GROUPS, ErrorSources
from workflow.study.results import ScrewResult

SCALES = (0.5, 1.0, 2.0, 3.0, 4.0)
GRADE_A_TARGET = 0.95


@dataclass(frozen=True)
class SensitivityPoint:
    """One source at one scale, in one arm: grade A over the placed screws and their tip
    error's 95th percentile (mm; NaN when none was placed), and the fraction of the planned
    screws a check or a limit refused (a registration refused, an array not tracked)."""

    source: str
    scale: float
    screws: int
    grade_a: float
    p95_tip_mm: float
    refused: float = 0.0


def sensitivity_trial(job: tuple) -> list[ScrewResult]:
    """The rows of one trial: ``job = (source, scale, seed, phantoms, trial, margin_mm)``
    (a picklable task for :func:`common.processes.parallel_map`)."""
    from workflow.study.engine import run_one_trial

    source, scale, seed, phantoms, trial, margin_mm = job
    sources = ErrorSources().scaled(source, scale)
    return run_one_trial(seed, phantoms, trial, sources, margin_mm)


def jobs(
    trials: int,
    seed: int = 1,
    phantoms: int = 2,
    scales: tuple[float, ...] = SCALES,
    margin_mm: float = TOL.margin_mm,
) -> list[tuple]:
    """Every (source, scale, trial) task; the 1x point once (it is every source's), listed
    under the first source. Ordered by the segmentation the plans need (one planning each)."""
    out = []
    for source in SOURCE_GROUPS:
        for scale in scales:
            if scale == 1.0 and source != next(iter(SOURCE_GROUPS)):
                continue
            out += [(source, scale, seed, phantoms, t, margin_mm) for t in range(trials)]
    return sorted(out, key=lambda j: ErrorSources().scaled(j[0], j[1]).segmentation_mm)


def points(
    job_list: list[tuple], results: list[list[ScrewResult]], arm: str = "corrected"
) -> list[SensitivityPoint]:
    """The curves' points: per source and scale, grade A and the p95 tip error of ``arm``'s
    placed screws (the shared 1x point given to every source)."""
    pooled: dict[tuple[str, float], list[ScrewResult]] = {}
    for job, rows in zip(job_list, results, strict=True):
        pooled.setdefault((job[0], job[1]), []).extend(
            r for r in rows if r.arm == arm and r.status != "unplannable"
        )
    order = list(SOURCE_GROUPS)
    names = sorted(
        {j[0] for j in job_list},
        key=lambda n: (n not in order, order.index(n) if n in order else n),
    )
    shared = next((j[0] for j in job_list if j[1] == 1.0), None)
    out = []
    for source in names:
        for scale in sorted({j[1] for j in job_list}):
            key = (shared, scale) if scale == 1.0 else (source, scale)  # 1x: every source's
            if key not in pooled:
                continue
            planned = pooled[key]
            placed = [r for r in planned if r.status == "placed"]
            tips = np.array([r.tip_error_mm for r in placed])
            out.append(
                SensitivityPoint(
                    source,
                    scale,
                    len(placed),
                    float(np.mean([r.grade == "A" for r in placed])) if placed else float("nan"),
                    float(np.percentile(tips, 95)) if placed else float("nan"),
                    1.0 - len(placed) / len(planned) if planned else 0.0,
                )
            )
    return out


def met(p: SensitivityPoint) -> float:
    """How well a point meets the target: grade A, or 1 - refused when refusals fail first
    (a source that makes the checks refuse the screws fails the workflow as surely)."""
    grade = p.grade_a if np.isfinite(p.grade_a) else 0.0
    return min(grade, 1.0 - p.refused)


def budget(curve: list[SensitivityPoint], target: float = GRADE_A_TARGET) -> float | None:
    """The scale at which grade A (or the share of screws not refused) first falls below
    ``target`` along one source's curve (linear between the scales measured); None when it
    never does within them."""
    curve = sorted(curve, key=lambda p: p.scale)
    for lo, hi in itertools.pairwise(curve):
        a, b = met(lo), met(hi)
        if a >= target > b:
            return float(lo.scale + (a - target) / (a - b) * (hi.scale - lo.scale))
    if curve and met(curve[0]) < target:
        return float(curve[0].scale)
    return None
