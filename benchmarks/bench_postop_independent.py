"""The post-operative check on shots it did not make (issue 35): the product's
``navigation.imaging.postop.check_screws`` (as committed) measures L2-L4's six screws from a tracked
C-arm's AP and lateral (512 px) rendered by :mod:`phantoms.xray_sim`: threaded screws with
polyaxial heads (:func:`phantoms.patient_world.threaded_screw`) through the patient's meshes,
polychromatic (beam hardening in the metal), scatter, blur, noise, the C-arm's tracking error in
the recorded pose. Beside it the same plan's screws through the product's own shots
(``phantoms.fluoroscopy.take_shots``: cylinders in the CT, monochromatic).

The CT covers the shots' field (``CT_Z_MM``); the torso still runs beyond it across.

Each trial places every screw 1 mm / 2 deg RMS off plan, and one of them (in turn) 4 mm off at
the entry and 7 deg off in angle: misplaced beyond ``TOL.postop_entry_mm`` /
``TOL.postop_angle_deg``. Head: where the shank leaves the head (the screw's entry); tip: the
shank's end.

    python -m benchmarks.bench_postop_independent TRIALS GROUP [OUT.json]

``GROUP`` picks the seeds (``[35, 10 + GROUP, trial]``): 0 for looking, 1 for the reported run.
A run cut short: ``python -m benchmarks.bench_postop_independent rows STDERR GROUP [OUT]``.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

MISPLACED_MM, MISPLACED_DEG = 4.0, 7.0
# The CT spans the shots' field cranio-caudally (+/-90 mm at the isocentre, L1-L5 in part): with
# the registration benchmark's CT (L2-L4, 8 mm beyond) the check refused every independent shot
# (its anatomy's similarity 0.02 AP, 0.10 lateral: the torso runs on past the CT's ends inside
# the field), seeds [35, 10, 0].
CT_Z_MM = (-100.0, 100.0)


def _placed(plans, rng, misplaced: str):
    """The screws as placed (ct): (head, tip, diameter) by name."""
    from scipy.spatial.transform import Rotation

    from common.geometry import perpendicular_basis

    out = {}
    for t in plans:
        axis = (t.tip_ct - t.entry_ct) / np.linalg.norm(t.tip_ct - t.entry_ct)
        if t.name == misplaced:
            u, _ = perpendicular_basis(axis)
            d = rng.normal(size=3)
            d -= (d @ axis) * axis
            head = t.entry_ct + MISPLACED_MM * d / np.linalg.norm(d)
            turn = Rotation.from_rotvec(np.radians(MISPLACED_DEG) * u)
        else:
            head = t.entry_ct + rng.normal(0.0, 1.0, 3)
            turn = Rotation.from_rotvec(np.radians(2.0) * rng.normal(size=3))
        out[t.name] = (head, head + turn.apply(axis) * t.screw.length_mm, t.screw.diameter_mm)
    return out


def _independent_shots(scene, truth, rng, folder: Path, stem: str) -> list[Path]:
    """The tracked C-arm's AP and lateral of the world with the threaded screws, written as
    ``carm-shot/1`` (P in ct, from the pose the tracker recorded)."""
    from benchmarks.independent_scene import tracked_carm
    from navigation.formats.carm import write_shot
    from navigation.imaging.carm import display_window, projection
    from phantoms.patient_world import threaded_screw
    from phantoms.xray_sim import Detector, simulate_shot

    world = scene.world.with_screws([threaded_screw(h, t, d) for h, t, d in truth.values()])
    centre = np.mean([p for h, t, _ in truth.values() for p in (h, t)], axis=0)
    paths = []
    for view in ("ap", "lateral"):
        carm, true, recorded = tracked_carm(view, centre + rng.normal(0.0, 5.0, 3), rng, 512)
        sim = simulate_shot(world, true, rng, Detector(pixels=512, rays_per_side=1))
        L = sim.line_integrals
        png, _ = write_shot(
            folder / f"{stem}{view}.png",
            L,
            projection(carm, recorded),
            recorded[:3, 3],
            view,
            carm.sid_mm,
            carm.pixel_mm,
            display_window(L),
        )
        paths.append(png)
    return paths


def _check(paths, ct, rows):
    from benchmarks.bench_postop import load_shots
    from navigation.imaging.postop import check_screws, element_px
    from navigation.imaging.postop_shots import aligned

    shots = load_shots(paths, ct)
    size = element_px(shots, rows)
    shots = [aligned(s, size, rows, str(paths[k])) for k, s in enumerate(shots)]
    return check_screws(shots, rows)


def _score(measured, truth, misplaced_truth: set) -> dict:
    """Head and tip errors (mm) of the measured screws, and the misplaced ones named."""
    errors, named = [], []
    for m in measured:
        if m.status != "measured":
            continue
        head, tip, _ = truth[m.name]
        errors.append(
            (float(np.linalg.norm(m.head_ct - head)), float(np.linalg.norm(m.tip_ct - tip)))
        )
        if not m.on_plan:
            named.append(m.name)
    return {
        "errors": errors,
        "named_misplaced": named,
        "missed": sorted(misplaced_truth - set(named)),
        "false_named": sorted(set(named) - misplaced_truth),
        "not_measured": [m.name for m in measured if m.status != "measured"],
    }


def _truly_misplaced(plans, truth) -> set:
    from navigation.tolerances import TOL

    out = set()
    for t in plans:
        head, tip, _ = truth[t.name]
        planned = (t.tip_ct - t.entry_ct) / np.linalg.norm(t.tip_ct - t.entry_ct)
        axis = (tip - head) / np.linalg.norm(tip - head)
        angle = np.degrees(np.arccos(np.clip(planned @ axis, -1.0, 1.0)))
        if np.linalg.norm(head - t.entry_ct) > TOL.postop_entry_mm or angle > TOL.postop_angle_deg:
            out.add(t.name)
    return out


def run(trials: int = 4, group: int = 1, out: str | None = None) -> dict:
    from benchmarks.independent_scene import build_scene
    from common.errors import InputError
    from navigation.planning.autoplan import plan_vertebra_full
    from phantoms.fluoroscopy import take_shots

    scene = build_scene(ct_z_mm=CT_Z_MM)
    levels = {r.name: r for r in scene.phantom.levels}
    plans = [
        t for n in ("L2", "L3", "L4") for t in plan_vertebra_full(levels[n].outer, n).trajectories
    ]
    rows = [(t.name, t.entry_ct, t.tip_ct, t.screw.diameter_mm, t.screw.length_mm) for t in plans]
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        for trial in range(trials):
            rng = np.random.default_rng([35, 10 + group, trial])
            misplaced = plans[trial % len(plans)].name
            truth = _placed(plans, rng, misplaced)
            wrong = _truly_misplaced(plans, truth)
            shots = {
                "independent": _independent_shots(scene, truth, rng, Path(tmp), f"i{trial}_"),
                "product DRR": take_shots(
                    scene.ct, list(truth.values()), rng, Path(tmp), jitter_mm=5.0, stem=f"p{trial}_"
                ),
            }
            for kind, paths in shots.items():
                try:
                    rec = _score(_check(paths, scene.ct, rows), truth, wrong)
                except InputError as e:
                    rec = {"refused": str(e), "errors": []}
                rec |= {"trial": trial, "kind": kind, "misplaced_truth": sorted(wrong)}
                records.append(rec)
                print(json.dumps(rec), file=sys.stderr, flush=True)
    summary = summarise(records)
    report(summary, trials, group)
    if out:
        Path(out).write_text(
            json.dumps({"group": group, "summary": summary, "trials": records}, indent=1)
        )
    return summary


def summarise(records: list[dict]) -> dict:
    out = {}
    for kind in dict.fromkeys(r["kind"] for r in records):
        rs = [r for r in records if r["kind"] == kind]
        e = np.array([x for r in rs for x in r["errors"]]).reshape(-1, 2)
        ok = [r for r in rs if "refused" not in r]
        out[kind] = {
            "screws_measured": len(e),
            "head_median_mm": float(np.median(e[:, 0])) if len(e) else None,
            "head_p95_mm": float(np.percentile(e[:, 0], 95)) if len(e) else None,
            "tip_median_mm": float(np.median(e[:, 1])) if len(e) else None,
            "tip_p95_mm": float(np.percentile(e[:, 1], 95)) if len(e) else None,
            "refused_trials": [r["refused"] for r in rs if "refused" in r],
            "misplaced": sum(len(r["misplaced_truth"]) for r in ok),
            "misplaced_named": sum(
                len(set(r["misplaced_truth"]) & set(r["named_misplaced"])) for r in ok
            ),
            "false_named": sum(len(r["false_named"]) for r in ok),
            "named": [
                f"trial {r['trial']}: {', '.join(r['named_misplaced']) or 'none'}" for r in ok
            ],
        }
    return out


def report(summary: dict, trials: int, group: int) -> None:
    from benchmarks.common import print_table

    ind, own = summary["independent"], summary["product DRR"]

    def cell(s, what):
        if s[f"{what}_median_mm"] is None:
            return "-"
        return f"{s[f'{what}_median_mm']:.2f} ({s[f'{what}_p95_mm']:.2f})"

    def named(s):
        return f"{s['misplaced_named']} of {s['misplaced']}; {s['false_named']} on plan named"

    print_table(
        f"post-operative check on independent threaded-screw shots (issue 35): {trials} trials, "
        f"seeds [35, {10 + group}, k], 6 screws each",
        [
            (
                "head error vs truth, median (p95), mm",
                cell(ind, "head"),
                f"product DRR: {cell(own, 'head')}",
                "",
            ),
            (
                "tip error vs truth, median (p95), mm",
                cell(ind, "tip"),
                f"product DRR: {cell(own, 'tip')}",
                "",
            ),
            (
                "misplaced screws named; screws on plan named misplaced",
                named(ind),
                f"product DRR: {named(own)}",
                "all; 0",
            ),
            (
                "trials refused",
                str(len(ind["refused_trials"])),
                f"product DRR: {len(own['refused_trials'])}",
                "",
            ),
        ],
    )


def from_rows(rows_path: str, group: int, out: str | None) -> dict:
    """The summary and table of the trials a run printed (its stderr, one JSON row per line):
    the trials with both kinds done, when a run is cut short."""
    with open(rows_path) as f:
        records = [json.loads(line) for line in f if line.startswith("{")]
    kinds = ("independent", "product DRR")
    done = set.intersection(*({r["trial"] for r in records if r["kind"] == k} for k in kinds))
    records = [r for r in records if r["trial"] in done]
    summary = summarise(records)
    report(summary, len(done), group)
    if out:
        Path(out).write_text(json.dumps({"group": group, "summary": summary, "trials": records}))
    return summary


if __name__ == "__main__":
    a = sys.argv[1:]
    if a and a[0] == "rows":  # rows STDERR GROUP [OUT.json]
        from_rows(a[1], int(a[2]), a[3] if len(a) > 3 else None)
        sys.exit(0)
    run(int(a[0]) if a else 4, int(a[1]) if len(a) > 1 else 1, a[2] if len(a) > 2 else None)
