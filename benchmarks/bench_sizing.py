"""The planner's screw against an exhaustive search (issue 21): the largest screw that fits.

For every pedicle of the vertebrae at hand (the four shared human vertebrae, the phantom's
T10-T15 and L1-L6 for one seed), :mod:`benchmarks.reference_search` looks for the largest
diameter that fits anywhere in the pedicle under the planner's own safety rule at the length
the planner chose. The deficit is the reference's largest catalogue diameter less the
planner's (negative: the planner found a larger one than the search, which is not exhaustive in
the continuum); a pedicle the planner refuses counts as 0 mm planned, so a refusal where the
search finds a screw is a deficit of that screw's diameter.
Two processes, one pedicle each; minutes.
"""

from __future__ import annotations

import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.common import ANATOMY, print_table
from benchmarks.reference_search import reference_size
from navigation.autoplan import plan_vertebra_full
from navigation.formats.catalogue import load_catalogue
from navigation.formats.mesh import load_mesh
from navigation.sizing import MAX_ENTRY_ZONE_MM, MEDIAL_LIMIT_DEG, SAGITTAL_LIMIT_DEG
from navigation.tolerances import TOL
from phantoms.spine import build_phantom, write_phantom

PIG_LEVELS = ("T10", "T11", "T12", "T13", "T14", "T15", "L1", "L2", "L3", "L4", "L5", "L6")


def _one(job: tuple[str, str, str]) -> tuple[str, str, str, float, float, float | None]:
    name, path, level = job
    mesh = load_mesh(path)
    plan = plan_vertebra_full(mesh, level)
    out = []
    for t in plan.trajectories:
        ref = reference_size(
            mesh,
            plan.frame,
            t.info["side"],
            t.screw.length_mm,
            load_catalogue().diameters_mm,
            TOL.margin_mm,
            MAX_ENTRY_ZONE_MM,
            MEDIAL_LIMIT_DEG,
            SAGITTAL_LIMIT_DEG,
        )
        refused = bool(t.info["warnings"])  # no screw meets the rule: nothing is placed
        out.append(
            (
                name,
                t.info["side"],
                f"refused (best {t.screw.name})" if refused else t.screw.name,
                0.0 if refused else t.screw.diameter_mm,
                ref.diameter_mm,
                ref.catalogue_mm,
            )
        )
    return out


def run() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [
            (f"human {lvl}", str(ANATOMY / f"human_mean_{lvl}.stl"), lvl)
            for lvl in ("L2", "L3", "L4", "L5")
        ]
        folder = Path(tmp) / "pig"
        write_phantom(build_phantom(list(PIG_LEVELS), seed=1), folder)
        jobs += [(f"pig s1 {lvl}", str(folder / f"{lvl}_outer.stl"), lvl) for lvl in PIG_LEVELS]
        with ProcessPoolExecutor(2) as pool:
            results = [r for rs in pool.map(_one, jobs) for r in rs]
    rows, deficits = [], []
    for name, side, screw, planned, continuous, catalogue in results:
        deficit = (catalogue or 0.0) - planned
        deficits.append(deficit)
        rows.append(
            (
                f"{name} {side}",
                screw,
                f"reference {catalogue or 0:.1f} mm (fits {continuous:.2f})",
                f"deficit {deficit:+.1f} mm",
            )
        )
    d = np.array(deficits)
    res = {"deficit_mean": float(d.mean()), "deficit_max": float(d.max()), "sides": len(d)}
    rows.append(
        (
            f"diameter deficit, {len(d)} pedicles",
            f"mean {res['deficit_mean']:+.2f} / max {res['deficit_max']:+.2f} mm",
            f"{int((d <= 0.5 + 1e-9).sum())} of {len(d)} within 0.5 mm",
            "every side <= 0.5 mm",
        )
    )
    print_table("Largest safe screw: the planner vs an exhaustive search (issue 21)", rows)
    return res


if __name__ == "__main__":
    run()
