"""The planner's plans, recorded and compared: a change meant to make the planner faster must
leave its plans as they were (issue 36's timing item).

``python -m benchmarks.plan_identity record OUT.json`` plans the development set (the four
shared human vertebrae of ``tests/data/anatomy``, the phantom's twelve levels for seeds 1-3, and
the eight levels of bench_planning's label map) and writes each trajectory's screw, entry and
axis (ct, mm); ``compare OLD.json NEW.json`` lists every trajectory whose screw differs, whose
entry moved more than 0.05 mm or whose axis turned more than 0.1 deg, and prints the largest
entry and axis changes. Run the recording from each code's own folder (the old code in a
``git worktree add --detach`` copy) to compare two versions of the planner.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_planning import SEEDS, _spine_map
from benchmarks.common import ANATOMY
from navigation.formats.mesh import load_mesh
from navigation.planning.autoplan import plan_vertebra_full
from phantoms.porcine_morphometry import PORCINE_LEVELS
from phantoms.spine import build_phantom, write_phantom

ENTRY_MM = 0.05
AXIS_DEG = 0.1
MAP_LEVELS = ("T10", "T11", "T12", "L1", "L2", "L3", "L4", "L5")


def _subjects(tmp: Path):
    """(name, level, mesh) of every vertebra of the development set."""
    from navigation.planning.labelmap import LABEL_SCHEMES, read_label_map, surface_of

    for lvl in ("L2", "L3", "L4", "L5"):
        yield f"human {lvl}", lvl, load_mesh(ANATOMY / f"human_mean_{lvl}.stl")
    for seed in SEEDS:
        folder = tmp / f"seed{seed}"
        write_phantom(build_phantom(list(PORCINE_LEVELS), seed=seed), folder)
        for lvl in PORCINE_LEVELS:
            yield f"pig s{seed} {lvl}", lvl, load_mesh(folder / f"{lvl}_outer.stl")
    data, affine = read_label_map(_spine_map(tmp))
    for lvl in MAP_LEVELS:
        value = LABEL_SCHEMES["totalsegmentator"][lvl]
        yield f"map {lvl}", lvl, surface_of(data, affine, value, lvl, "map").mesh


def record(out: Path) -> None:
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, level, mesh in _subjects(Path(tmp)):
            t0 = time.perf_counter()
            plan = plan_vertebra_full(mesh, level, keep_going=True)
            seconds = time.perf_counter() - t0
            for t in plan.trajectories:
                rows[f"{name} {t.info['side']}"] = {
                    "screw": t.screw.name,
                    "entry_mm": t.entry_ct.tolist(),
                    "axis": t.direction.tolist(),
                    "refused": bool(t.info["warnings"]),
                    "margin_mm": t.info["margins"]["margin_mm"],
                    "margins": t.info["margins"],
                    "exact_checks": t.info["sizing"].get("exact_checks"),
                    "seconds": seconds,
                }
            for key, why in plan.unplannable.items():
                rows[f"{name} {key.split()[-1]}"] = {"unplannable": why}
            print(f"{name}: {seconds:.2f} s", flush=True)
    out.write_text(json.dumps(rows, indent=1))


def compare(old_path: Path, new_path: Path) -> int:
    old, new = json.loads(old_path.read_text()), json.loads(new_path.read_text())
    differ, de_max, da_max, dm_max = [], 0.0, 0.0, 0.0
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a is None or b is None or ("unplannable" in a) != ("unplannable" in b):
            differ.append(f"{key}: only in one ({a}, {b})")
            continue
        if "unplannable" in a:
            if a != b:
                differ.append(f"{key}: refused differently ({a} / {b})")
            continue
        de = float(np.linalg.norm(np.subtract(a["entry_mm"], b["entry_mm"])))
        cos = float(np.clip(np.dot(a["axis"], b["axis"]), -1.0, 1.0))
        da = float(np.degrees(np.arccos(cos)))
        de_max, da_max = max(de_max, de), max(da_max, da)
        dm_max = max(dm_max, abs(a["margin_mm"] - b["margin_mm"]))
        if (
            a["screw"] != b["screw"]
            or a["refused"] != b["refused"]
            or de > ENTRY_MM
            or da > AXIS_DEG
        ):
            differ.append(
                f"{key}: {a['screw']}{' refused' * a['refused']} -> {b['screw']}"
                f"{' refused' * b['refused']}, entry {de:.3f} mm, axis {da:.3f} deg, margin "
                f"{a['margin_mm']:.3f} -> {b['margin_mm']:.3f} mm"
            )
    print(
        f"{len(old)} / {len(new)} trajectories; largest entry change {de_max:.4f} mm, axis "
        f"{da_max:.4f} deg, margin {dm_max:.4f} mm; {len(differ)} beyond same screw, "
        f"{ENTRY_MM} mm, {AXIS_DEG} deg"
    )
    both = [k for k in set(old) & set(new) if "margins" in old[k] and "margins" in new[k]]
    fields = ("screw", "entry_mm", "axis", "refused")
    same = [k for k in both if all(old[k][f] == new[k][f] for f in fields)]
    print(f"screw, entry and axis bitwise equal (the JSON floats) on {len(same)} of {len(both)}")
    margins = [k for k in both if old[k]["margins"] != new[k]["margins"]]
    print(f"margins records (every field) compared on {len(both)}, differ on {len(margins)}")
    for key in sorted(margins):
        print(f"  {key}: {old[key]['margins']} -> {new[key]['margins']}")
    for line in differ:
        print("  " + line)
    checks = [sum(x.get("exact_checks") or 0 for x in d.values()) for d in (old, new)]
    print(f"exact checks in all: {checks[0]} -> {checks[1]}")
    return 1 if differ else 0


if __name__ == "__main__":
    if sys.argv[1] == "record":
        record(Path(sys.argv[2]))
    else:
        sys.exit(compare(Path(sys.argv[2]), Path(sys.argv[3])))
