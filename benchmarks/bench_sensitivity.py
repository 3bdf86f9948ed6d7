"""The error budget (issue 23): each error source scaled 0.5x-4x, grade A and the p95 tip error.

Plans with the product's 1.0 mm margin, the corrected arm (the product's workflow: guided by
the calibrated model, corrected once from tracking); beside it, every source at 1x with plans
of a 0.5 mm margin, where grade A can fail.
``python -m benchmarks.bench_sensitivity [TRIALS] [FIGURE.png]``; the README's picture is
``docs/sensitivity.png``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from benchmarks.common import print_table
from common.processes import parallel_map
from navigation.tolerances import TOL
from phantoms.error_sources import SOURCE_GROUPS
from workflow.study.sensitivity import (
    GRADE_A_TARGET,
    SCALES,
    budget,
    jobs,
    met,
    points,
    sensitivity_trial,
)

TRIALS = 6
MARGIN_MM = TOL.margin_mm
THIN_MARGIN_MM = 0.5


def figure(curves, path: Path) -> None:
    """Grade A and the p95 tip error against each source's scale, one line per source."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    for source in SOURCE_GROUPS:
        c = sorted((p for p in curves if p.source == source), key=lambda p: p.scale)
        a.plot([p.scale for p in c], [100 * met(p) for p in c], "o-", label=source)
        b.plot([p.scale for p in c], [p.p95_tip_mm for p in c], "o-", label=source)
    a.axhline(100 * GRADE_A_TARGET, color="grey", ls="--", lw=1)
    a.set_xlabel("scale of the source (1 = as stated)")
    a.set_ylabel("grade A, or the share placed where lower (%)")
    a.set_title(f"grade A (refusals counted), plans with a {MARGIN_MM:g} mm margin", fontsize=9)
    b.set_xlabel("scale of the source (1 = as stated)")
    b.set_ylabel("p95 tip error (mm)")
    b.set_title("95th percentile of the tip error", fontsize=9)
    b.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def run(trials: int = TRIALS, figure_path: Path | None = None) -> dict[str, float | None]:
    tasks = jobs(trials, margin_mm=MARGIN_MM)
    baseline = jobs(trials, scales=(1.0,), margin_mm=THIN_MARGIN_MM)
    results = parallel_map(sensitivity_trial, tasks + baseline, workers=2)
    curves = points(tasks, results[: len(tasks)])
    thin = points(baseline, results[len(tasks) :])[0]
    rows, res = [], {}
    for source in SOURCE_GROUPS:
        c = sorted((p for p in curves if p.source == source), key=lambda p: p.scale)
        scale = budget(c)
        res[source] = scale
        rows.append(
            (
                source,
                " / ".join(f"{100 * p.grade_a:.0f}" for p in c)
                + " % ; p95 "
                + " / ".join(f"{p.p95_tip_mm:.2f}" for p in c)
                + " mm ; refused "
                + " / ".join(f"{100 * p.refused:.0f}" for p in c)
                + " %",
                f"below {100 * GRADE_A_TARGET:.0f} % at x{scale:.1f}"
                if scale is not None
                else f">= {100 * GRADE_A_TARGET:.0f} % up to x{max(SCALES):g}",
                f"{min(p.screws for p in c)}-{max(p.screws for p in c)} placed per point",
            )
        )
    one = next(p for p in curves if p.scale == 1.0)
    rows.append(
        (
            f"all at 1x: plans with {MARGIN_MM:g} mm margin (the product) / {THIN_MARGIN_MM:g} mm",
            f"grade A {100 * one.grade_a:.1f} / {100 * thin.grade_a:.1f} %; p95 "
            f"{one.p95_tip_mm:.2f} / {thin.p95_tip_mm:.2f} mm",
            "",
            f"{one.screws} / {thin.screws} screws",
        )
    )
    print_table(
        f"Error budget: each source scaled x{' / x'.join(f'{s:g}' for s in SCALES)} "
        f"(grade A ; p95 tip error ; refused by a check), {trials} trials per point, "
        "corrected arm, "
        f"{MARGIN_MM} mm planning margin (issue 23)",
        rows,
    )
    if figure_path is not None:
        figure(curves, figure_path)
        print(f"\nwrote {figure_path}")
    return res


if __name__ == "__main__":
    run(
        int(sys.argv[1]) if len(sys.argv) > 1 else TRIALS,
        Path(sys.argv[2]) if len(sys.argv) > 2 else None,
    )
