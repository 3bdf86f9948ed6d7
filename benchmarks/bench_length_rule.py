"""The planner's screw lengths against the pedicle axis measured by sections (issue 36's
"lengths against the minimum rule (none under it)"), in minutes: bench_sizing's development set
(the four shared human vertebrae, the phantom's T10-L6 for seed 1) planned, and each placed
screw's length read against 70 % of its side's pedicle axis by coronal sections and a ray cast
(:mod:`benchmarks.pedicle_slices`, no code of the planner's or the judge's), rounded up to the
catalogue and never below the level's minimum (the reference's rule:
:func:`benchmarks.reference_search.length_rule`), and graded by :class:`benchmarks.judge.Judge`.
No reference search (that is bench_sizing's, tens of minutes).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from benchmarks.bench_sizing import jobs
from benchmarks.common import print_table
from benchmarks.judge import Judge, canal_front
from benchmarks.pedicle_slices import slice_axis
from benchmarks.reference_search import length_rule
from navigation.formats.catalogue import load_catalogue
from navigation.formats.mesh import load_mesh
from navigation.planning.autoplan import plan_vertebra_full
from navigation.tolerances import TOL


def _sides(name: str, path: str, level: str) -> list[dict]:
    mesh = load_mesh(path)
    plan = plan_vertebra_full(mesh, level, keep_going=True)
    judge, lengths = Judge(mesh), tuple(float(n) for n in load_catalogue().lengths_mm)
    out = []
    for t in plan.trajectories:
        try:
            axis = slice_axis(mesh, plan.frame.T_vertebra_ct, t.info["side"])
            depth = axis.depth_mm
        except ValueError:
            depth = float("nan")
        rule = length_rule(depth, lengths, t.info["sizing"]["length_floor_mm"])
        v = judge.screw(
            t.entry_ct, t.direction, t.screw.length_mm, t.screw.diameter_mm, canal_front(plan.frame)
        )
        out.append(
            {
                "name": f"{name} {t.info['side']}",
                "screw": t.screw.name,
                "refused": bool(t.info["warnings"]),
                "length": t.screw.length_mm,
                "planner_depth": t.info["sizing"]["pedicle_axis_depth_mm"],
                "planner_min": t.info["sizing"]["length_min_mm"],
                "depth": depth,
                "minimum": rule.minimum_mm if rule else float("nan"),
                "grade_a": v.grade == "A" and v.margin_mm >= TOL.margin_mm - 1e-6,
                "margin": v.margin_mm,
            }
        )
    out += [{"name": k, "unplannable": why} for k, why in plan.unplannable.items()]
    return out


def run() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        results = [r for job in jobs(Path(tmp) / "pig") for r in _sides(*job)]
    rows, placed = [], [r for r in results if "unplannable" not in r and not r["refused"]]
    for r in results:
        if "unplannable" in r:
            rows.append((r["name"], "refused", r["unplannable"], ""))
            continue
        rows.append(
            (
                r["name"],
                f"{'refused, best ' if r['refused'] else ''}{r['screw']}",
                f"planner's axis {r['planner_depth']:.1f} mm, minimum {r['planner_min']:.0f}; by "
                f"sections {r['depth']:.1f} mm, minimum {r['minimum']:.0f}",
                f"judge {'A' if r['grade_a'] else 'not A'} margin {r['margin']:.2f} mm",
            )
        )
    short = [r["name"] for r in placed if r["length"] < r["minimum"] - 1e-9]
    unmeasured = [r["name"] for r in placed if not np.isfinite(r["minimum"])]
    graded = [r["grade_a"] for r in placed]
    rows.append(
        (
            f"{len(placed)} placed screws against 70 % of the axis by sections",
            f"under it: {', '.join(short) or 'none'}",
            f"no rule by the sections: {', '.join(unmeasured) or 'none'}; graded A with the "
            f"{TOL.margin_mm:.1f} mm margin by the judge: {100 * np.mean(graded):.0f} %",
            "none; 100 %",
        )
    )
    print_table("The planner's lengths against the pedicle axis by sections (issue 36)", rows)
    return {"short": len(short), "unmeasured": len(unmeasured), "grade_a": float(np.mean(graded))}


if __name__ == "__main__":
    run()
