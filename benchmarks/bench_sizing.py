"""The planner's screws graded by the independent judge and against a brute-force reference
(issues 21, 36).

For every pedicle of the development set (the four shared human vertebrae and the phantom's
T10-T15 and L1-L6 for one seed): the planned screw is graded by :class:`benchmarks.judge.Judge`
(winding number and closest-point distance on the raw mesh, 0.25 mm samples; no code shared with
the planner's check), its length set against the minimum rule and its medial angle against 0;
:mod:`benchmarks.reference_search` looks for the widest, then longest, catalogue screw the judge
passes from entries over the whole posterior surface and every acceptable length, its length
rule from the pedicle axis measured by sections and a ray cast (:mod:`benchmarks.pedicle_slices`),
against which every placed screw's length is read. The deficit is
the reference's diameter less the planner's (negative: the planner found a wider one than the
search, which is not exhaustive in the continuum); a refused pedicle counts as 0 mm planned.
Disagreements between the judge's margin and the planner's own over 0.1 mm are listed.
Two processes, one vertebra each; tens of minutes.
"""

from __future__ import annotations

import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.common import ANATOMY, print_table
from benchmarks.judge import Judge, canal_front
from benchmarks.reference_search import measure_lines, reference_screw
from navigation.formats.catalogue import load_catalogue
from navigation.formats.mesh import load_mesh
from navigation.planning.autoplan import plan_vertebra_full
from navigation.tolerances import TOL
from phantoms.spine import build_phantom, write_phantom

PIG_LEVELS = ("T10", "T11", "T12", "T13", "T14", "T15", "L1", "L2", "L3", "L4", "L5", "L6")
DISAGREE_MM = 0.1


def _judged_line(judge: Judge, t, f) -> dict:
    """The planned screw read on the judge's own geometry, not the planner's numbers: its
    line's path to the anterior cortex on the judge's inside test
    (:func:`benchmarks.reference_search.measure_lines`) and its medial angle from its
    direction in the vertebra frame."""
    sign = 1.0 if t.info["side"] == "left" else -1.0
    ok, _, path = measure_lines(judge, t.entry_ct[None], t.direction[None])
    d_v = f.T_vertebra_ct[:3, :3] @ t.direction
    medial = float(np.degrees(np.arctan2(-sign * d_v[0], -d_v[1])))
    return {"path": float(path[0]) if ok[0] else 0.0, "medial_judge": medial}


def _one(job: tuple[str, str, str]) -> list[dict]:
    name, path, level = job
    mesh = load_mesh(path)
    plan = plan_vertebra_full(mesh, level, keep_going=True)
    judge, c, f = Judge(mesh), load_catalogue(), plan.frame
    arch = f.canal_center_vertebra[1] + f.canal_half_depth_mm
    out = []
    for t in plan.trajectories:
        v = judge.screw(
            t.entry_ct, t.direction, t.screw.length_mm, t.screw.diameter_mm, canal_front(f)
        )
        ref = reference_screw(
            mesh,
            f.T_vertebra_ct,
            arch,
            t.info["side"],
            t.info["sizing"]["length_floor_mm"],
            (c.diameters_mm, c.lengths_mm),
            TOL.margin_mm,
        )
        own = _judged_line(judge, t, f)
        rule = ref.rule
        out.append(
            {
                "name": f"{name} {t.info['side']}",
                "screw": t.screw.name,
                "refused": bool(t.info["warnings"]),
                "diameter": t.screw.diameter_mm,
                "length": t.screw.length_mm,
                "length_min": t.info["sizing"]["length_min_mm"],
                "medial": t.info["medial_angle_deg"],
                "sagittal": t.info["sagittal_angle_deg"],
                "planner_margin": t.info["margins"]["margin_mm"],
                "judge": (v.grade, v.margin_mm, v.breach_mm),
                "reference": (ref.diameter_mm, ref.length_mm, ref.margin_mm),
                "ref_min": rule.minimum_mm if rule else float("nan"),
                "ref_depth": rule.depth_mm if rule else float("nan"),
                **own,
            }
        )
    for key, why in plan.unplannable.items():
        out.append({"name": key, "refused": True, "why": why, "reference": None})
    return out


def jobs(folder: Path) -> list[tuple[str, str, str]]:
    """The development set: the shared human vertebrae and the phantom's levels (seed 1)."""
    out = [
        (f"human {lvl}", str(ANATOMY / f"human_mean_{lvl}.stl"), lvl)
        for lvl in ("L2", "L3", "L4", "L5")
    ]
    write_phantom(build_phantom(list(PIG_LEVELS), seed=1), folder)
    return out + [(f"pig s1 {lvl}", str(folder / f"{lvl}_outer.stl"), lvl) for lvl in PIG_LEVELS]


def _side_rows(results: list[dict]):
    """A row per side (the planner's screw beside the judge's grade and the reference), the
    diameter deficits, the placed sides (graded A with the margin by the judge, its result),
    and the sides where the judge's and the planner's margins disagree."""
    rows, deficits, placed, disagree = [], [], [], []
    for r in results:
        if r.get("reference") is None:
            rows.append((r["name"], "refused", r["why"], ""))
            continue
        planned = 0.0 if r["refused"] else r["diameter"]
        ref_d, ref_n, _ref_m = r["reference"]
        deficits.append(ref_d - planned)
        grade, margin, _breach = r["judge"]
        if not r["refused"]:
            placed.append((grade == "A" and margin >= TOL.margin_mm - 1e-6, r))
        if abs(margin - r["planner_margin"]) > DISAGREE_MM:
            disagree.append(f"{r['name']} (planner {r['planner_margin']:.2f}, judge {margin:.2f})")
        rows.append(
            (
                r["name"],
                f"{'refused, best ' if r['refused'] else ''}{r['screw']} (planner's min "
                f"{r['length_min']:.0f}, judge's {r['ref_min']:.0f} mm of a "
                f"{r['ref_depth']:.0f} mm axis; line {r['path']:.0f} mm), medial "
                f"{r['medial_judge']:.0f} deg",
                f"judge {grade} margin {margin:.2f} (planner {r['planner_margin']:.2f}); "
                f"reference {ref_d:.1f} x {ref_n:.0f} mm",
                f"deficit {ref_d - planned:+.1f} mm",
            )
        )
    return rows, deficits, placed, disagree


def _by_geometry(placed: list) -> dict[str, list[str]]:
    """By the judge's own geometry (not the planner's numbers): under the reference's minimum
    (70 % of the pedicle axis by sections, rounded up to the catalogue), longer than 80 % of
    the line's own path (and not 3 mm short of the cortex), the direction diverging in the
    vertebra frame. A side whose sections give no length rule (no pedicle in them, or too short
    an axis for any catalogue length) is listed as unmeasured, never counted as meeting it."""
    return {
        "unmeasured": [r["name"] for _, r in placed if not np.isfinite(r["ref_min"])],
        "short": [r["name"] for _, r in placed if r["length"] < r["ref_min"] - 1e-9],
        "long": [
            r["name"]
            for _, r in placed
            if r["length"] > 0.8 * r["path"] + 1e-9 and r["length"] > r["path"] - 3.0 + 1e-9
        ],
        "diverging": [r["name"] for _, r in placed if r["medial_judge"] < -1e-6],
    }


def run() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(2) as pool:
        results = [r for rs in pool.map(_one, jobs(Path(tmp) / "pig")) for r in rs]
    rows, deficits, placed, disagree = _side_rows(results)
    d = np.array(deficits)
    ok = [x for x, _ in placed]
    g = _by_geometry(placed)
    res = {
        "deficit_mean": float(d.mean()),
        "deficit_max": float(d.max()),
        "sides": len(d),
        "judge_grade_a": float(np.mean(ok)),
        **{k: len(g[k]) for k in ("short", "unmeasured", "long", "diverging")},
        "disagreements": len(disagree),
    }
    rows += [
        (
            f"diameter deficit by the judge, {len(d)} pedicles",
            f"mean {res['deficit_mean']:+.2f} / max {res['deficit_max']:+.2f} mm",
            f"{int((d <= 0.5 + 1e-9).sum())} of {len(d)} within 0.5 mm",
            "every side <= 0.5 mm",
        ),
        (
            f"placed screws graded A with the {TOL.margin_mm:.1f} mm margin by the judge",
            f"{100 * res['judge_grade_a']:.0f} % of {len(ok)}",
            f"under the judge's minimum length: {', '.join(g['short']) or 'none'} (no rule by "
            f"the sections: {', '.join(g['unmeasured']) or 'none'}); past 80 % of the "
            f"line's path: {', '.join(g['long']) or 'none'}; medial < 0: "
            f"{', '.join(g['diverging']) or 'none'}",
            "100 %; none; none; none",
        ),
        (
            f"judge and planner margins apart by > {DISAGREE_MM} mm",
            f"{len(disagree)} of {len(deficits)}",
            "; ".join(disagree) or "none",
            "listed",
        ),
    ]
    print_table("The planner's screws by the independent judge (issue 36)", rows)
    return res


if __name__ == "__main__":
    run()
