"""The calibration's tool-point uncertainty against a Monte Carlo of the truth (issue 23).

Each trial draws an as-built robot (seeded) with none, typical or paper-like unmodeled errors
(:class:`phantoms.as_built.UnmodeledErrors`), measures it as a laser-tracker session would, and
runs the product's calibration (:func:`calibration.pipeline.calibrate`, defaults: LM, 5 folds,
the extended model tried). What the product reports (:func:`calibration.pipeline.tool_point`)
is set beside what the calibrated model really gets wrong: the tool tip it predicts against
what the as-built robot does at the report's own 100 workspace poses (joint play and
compliance included, :meth:`phantoms.as_built.AsBuiltRobot.fixture_motion`). Two designs:
40 optimal poses, with the inadequacy from the k-fold held-out poses; the paper's pattern,
which does not span the workspace, with and without an independent validation session.

``python -m benchmarks.bench_uncertainty [TRIALS]``
"""

from __future__ import annotations

import sys

import numpy as np

from benchmarks.common import print_table
from calibration.uncertainty import INADEQUACY
from common.processes import parallel_map
from workflow.study.uncertainty_trial import uncertainty_trial

REGIMES = ("none", "typical", "paper-like")
DESIGNS = ("optimal, k-fold", "paper, k-fold", "paper, validation")
TRIALS = 16
TARGET = 0.3  # reported within 30 % of the truth


def run(trials: int = TRIALS) -> dict[str, float]:
    jobs = [
        (regime, pattern, 700 + k)
        for regime in REGIMES
        for pattern in ("optimal", "paper")
        for k in range(trials)
    ]
    results = parallel_map(uncertainty_trial, jobs, workers=2)
    rows, res = [], {}
    for regime in REGIMES:
        for design in DESIGNS:
            pattern, source = design.split(", ")
            got = [
                r
                for (g, p, _), r in zip(jobs, results, strict=True)
                if g == regime and p == pattern
            ]
            true = np.sqrt(np.mean([r["true"] for r in got]))
            key = "kfold" if source == "k-fold" else "validation"
            reported = np.sqrt(np.mean([r[key] for r in got]))
            propagated = np.sqrt(np.mean([r["propagated"] for r in got]))
            per_trial = np.median([np.sqrt(r[key] / r["true"]) for r in got])
            ratio = reported / true
            res[f"{regime}, {design}"] = float(ratio)
            inadequate = sum(r["kfold_dominant"] == INADEQUACY for r in got)
            dominant = f"{INADEQUACY} dominates in {inadequate} of {len(got)}"
            rows.append(
                (
                    f"{regime}; {design}: reported / true RMS tip error (mm)",
                    f"{reported:.4f} / {true:.4f} = x{ratio:.2f} (median trial x{per_trial:.2f})",
                    f"propagated noise only: x{propagated / true:.2f}; {dominant}",
                    f"x{1 - TARGET:.1f}-{1 + TARGET:.1f}"
                    if (pattern, source) != ("paper", "k-fold")
                    else ">= x0.7 (conservative: no validation beyond the pattern)",
                )
            )
    print_table(
        f"Tool-point uncertainty vs a Monte Carlo of the truth (issue 23), {trials} robots each",
        rows,
    )
    return res


if __name__ == "__main__":
    run(int(sys.argv[1]) if len(sys.argv) > 1 else TRIALS)
