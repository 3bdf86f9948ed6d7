"""2D/3D registration on shots it did not make (issue 35): the product's
``navigation.imaging.fluoro_registration.register_fluoro`` (its settings as committed: nothing here
is
tuned) registers the pre-operative CT to a tracked C-arm's AP and lateral, from starts drawn
uniformly within 0-20 mm and 0-10 deg about L3.

Two kinds of shot, the same trials (pose, tracking error, start) for both:

- **independent**: :mod:`phantoms.xray_sim` (exact chords through the meshes, not the CT:
  polychromatic 90 kVp, 30 % scatter, detector blur, quantum noise), the torso beyond the CT's
  field and L1, L5 beyond its ends in view;
- **product DRR**: ``navigation.imaging.carm.render_drr`` of the very CT the registration renders,
with
  ``navigation.imaging.carm.fluoroscope``'s noise (as ``bench_fluoro``).

Both record the C-arm's pose as its tracked marker reports it (``TRACKER_SIGMA_*``). The gap
between the two rows is the figure that matters. Success: accepted and the larger of L3's two
pedicle isthmus centres' errors (TRE) within 1 mm; a false accept: accepted and over 1 mm.

    python -m benchmarks.bench_fluoro_independent TRIALS GROUP [OUT.json [PLOT.png]]

``GROUP`` picks the seeds (``[35, GROUP, trial]``): 0 for tuning and looking, 1 for the reported
trials (run once). Each trial's row goes to stderr as it ends; a run cut short is summarised
from them: ``python -m benchmarks.bench_fluoro_independent rows STDERR GROUP [OUT [PNG]]``;
``decide`` instead of ``rows`` re-decides each row's acceptance by the committed check (rows
recorded before the acceptance changed: it is a pure function of what they record).
``python -m benchmarks.bench_fluoro_independent profile TRIAL GROUP [KIND]`` profiles one
registration (cProfile; its CPU seconds and where they go); ``neighbours TRIAL GROUP``
registers a trial's shots from starts at the neighbouring vertebrae (each must be refused);
``python -m benchmarks.fluoro_turned FIRST COUNT GROUP DEG`` registers trials' independent
shots from starts turned DEG about the pedicles' axis (the turned restarts' tuning). Each row
records the tracked C-arm's predicted TRE (``predicted_tre_mm``, from the product's default
budget ``TOL.carm_tracking_sigma_*``, not ``independent_scene``'s simulated error) and whether
the images alone accepted (``image_accepted``); the summary counts both.
"""

from __future__ import annotations

import itertools
import json
import sys
import time

import numpy as np

DISTANCE_BINS_MM = (0.0, 5.0, 10.0, 15.0, 20.0)
MAX_START_MM, MAX_START_DEG = 20.0, 10.0


def _shots(scene, rng, kind_rngs, extra=()):
    """One trial's shots: {kind: [FluoroShot, ...]} over the same poses: the AP and the lateral
    (their poses and tracking errors drawn from ``rng``), then each ``extra`` (view, rng) pair's
    view (its pose and error from its own rng, its image noise after the two's: the AP, the
    lateral and the start a trial draws stay those of the two-shot trial)."""
    from benchmarks.independent_scene import PIXELS, tracked_carm
    from navigation.imaging.carm import Shot, attenuation, fluoroscope, projection, render_drr
    from navigation.imaging.fluoro_registration import FluoroShot
    from phantoms.fluoroscopy import PHOTONS
    from phantoms.xray_sim import Detector, simulate_shot

    mu = attenuation(scene.ct.hu)
    centre = scene.targets_ct.mean(axis=0)
    out = {"independent": [], "product DRR": []}
    T_ref_ct = scene.T_ref_ct
    for view, pose_rng in (("ap", rng), ("lateral", rng), *extra):
        aim = centre + pose_rng.normal(0.0, 5.0, 3)
        carm, true, recorded = tracked_carm(view, aim, pose_rng, PIXELS)
        P_ref = projection(carm, T_ref_ct @ recorded)
        sim = simulate_shot(scene.world, true, kind_rngs[0], Detector(pixels=PIXELS))
        out["independent"].append(FluoroShot(sim.line_integrals, P_ref, carm))
        drr = render_drr(mu, scene.ct.affine, Shot(carm, projection(carm, true), true, view))
        out["product DRR"].append(FluoroShot(fluoroscope(drr, PHOTONS, kind_rngs[1]), P_ref, carm))
    return out


def _trial(scene, shots, start, max_tre_mm: float | None = None):
    """Register from ``start`` (the predicted TRE's limit ``max_tre_mm``, None: the product's
    default ``TOL.max_tre_mm``): TRE at the pedicles (mm, the larger), accepted, similarity,
    seconds."""
    from navigation.imaging.fluoro_registration import FluoroRegistrationError, register_fluoro
    from navigation.tolerances import TOL
    from robot.transforms import transform_points

    limit = TOL.max_tre_mm if max_tre_mm is None else max_tre_mm
    t0, c0 = time.perf_counter(), time.process_time()
    accepted = True
    try:
        res = register_fluoro(
            scene.ct.hu, scene.ct.affine, shots, start, scene.targets_ct, max_tre_mm=limit
        )
    except FluoroRegistrationError as e:
        res, accepted = e.result, False
    seconds = (time.perf_counter() - t0, time.process_time() - c0)  # wall, CPU (both threads)
    T = start if res is None else res.T_ref_ct
    err = np.linalg.norm(
        transform_points(T, scene.pedicles_ct)
        - transform_points(scene.T_ref_ct, scene.pedicles_ct),
        axis=1,
    )
    sim = float("nan") if res is None else res.similarity
    return float(err.max()), accepted, sim, seconds, _record(res, start, scene.targets_ct)


def _record(res, start, targets_ct) -> dict:
    """What the acceptance saw: each shot's similarity, each view's own optimum's similarity
    and disagreement (mm), the targets' move from the start (mm); and the grid start it
    registered from, when the given one was refused (its distance from it, mm; 0: none)."""
    from robot.transforms import transform_points

    if res is None:
        return {}
    moved = np.linalg.norm(
        transform_points(res.T_ref_ct, targets_ct) - transform_points(start, targets_ct), axis=1
    )
    return {
        "shot_similarity": list(res.shot_similarity),
        "view_similarity": None if res.view_similarity is None else list(res.view_similarity),
        "view_disagreement_mm": None
        if res.view_disagreement_mm is None
        else list(res.view_disagreement_mm),
        "moved_mm": float(moved.max()),
        "restart_mm": res.restart_mm,
        "restart_deg": res.restart_deg,
        # The tracker budget's prediction, made only once the images accepted the optimum.
        "predicted_tre_mm": res.predicted_tre_mm,
        "image_accepted": res.predicted_tre_mm is not None,
    }


def trial_inputs(scene, group: int, trial: int, extra_views: tuple[str, ...] = ()):
    """Trial ``trial`` of ``group``: (its shots of both kinds, the start T_ref_ct, the start's
    mm and deg about the targets' centre, the start's largest error at the pedicles, mm). The
    AP, the lateral and the start from the seeds ``[35, group, trial(, 1 | 2)]``; each extra
    view from its own seed ``[35, group, trial, 3 + i]``, so the two-shot draws are unchanged."""
    from benchmarks.independent_scene import start_offset
    from robot.transforms import make_transform, transform_points

    centre = scene.targets_ct.mean(axis=0)
    C, C_inv = make_transform(np.eye(3), centre), make_transform(np.eye(3), -centre)
    rng = np.random.default_rng([35, group, trial])
    kind_rngs = [np.random.default_rng([35, group, trial, k]) for k in (1, 2)]
    extra = [
        (v, np.random.default_rng([35, group, trial, 3 + i])) for i, v in enumerate(extra_views)
    ]
    shots = _shots(scene, rng, kind_rngs, extra)
    offset, mm, deg = start_offset(rng, MAX_START_MM, MAX_START_DEG)
    start = scene.T_ref_ct @ C @ offset @ C_inv
    start_err = np.linalg.norm(
        transform_points(start, scene.pedicles_ct)
        - transform_points(scene.T_ref_ct, scene.pedicles_ct),
        axis=1,
    ).max()
    return shots, start, mm, deg, start_err


def run(
    trials: int = 12,
    group: int = 1,
    out: str | None = None,
    plot: str | None = None,
    first: int = 0,
):
    """``trials`` trials of ``group`` from trial ``first`` on (a run continued: its rows
    joined to an earlier run's by ``rows``)."""
    from benchmarks.independent_scene import build_scene

    scene = build_scene()
    rows = []
    for trial in range(first, first + trials):
        shots, start, mm, deg, start_err = trial_inputs(scene, group, trial)
        for kind, kind_shots in shots.items():
            tre, accepted, sim, (seconds, cpu), seen = _trial(scene, kind_shots, start)
            rows.append(
                {
                    "trial": trial,
                    "kind": kind,
                    "start_mm": mm,
                    "start_deg": deg,
                    "start_pedicle_mm": float(start_err),
                    "tre_mm": tre,
                    "accepted": accepted,
                    "similarity": sim,
                    "seconds": seconds,
                    "cpu_seconds": cpu,
                    **seen,
                }
            )
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    summary = summarise(rows)
    report(summary, trials, group)
    if out:
        with open(out, "w") as f:
            json.dump({"group": group, "summary": summary, "trials": rows}, f, indent=1)
    if plot:
        plot_capture(rows, plot, f"{trials} trials, seeds [35, {group}, k]")
    return summary


def summarise(rows: list[dict]) -> dict:
    """Per kind: success rate, TRE (accepted: mean, p95, max), false accepts, refusals, time;
    and the success rate by start distance."""
    out = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        rs = [r for r in rows if r["kind"] == kind]
        tre = np.array([r["tre_mm"] for r in rs])
        acc = np.array([r["accepted"] for r in rs])
        ok = acc & (tre <= 1.0)
        dist = np.array([r["start_mm"] for r in rs])
        bins = {}
        for a, b in itertools.pairwise(DISTANCE_BINS_MM):
            sel = (dist >= a) & (dist < b)
            bins[f"{a:g}-{b:g}"] = [int(ok[sel].sum()), int(sel.sum())]
        t = tre[acc]
        seen = np.array([bool(r.get("image_accepted", r["accepted"])) for r in rs])
        out[kind] = {
            "trials": len(rs),
            "success_rate": float(ok.mean()),
            "tre_accepted_mean_mm": float(t.mean()) if t.size else None,
            "tre_accepted_p95_mm": float(np.percentile(t, 95)) if t.size else None,
            "tre_accepted_max_mm": float(t.max()) if t.size else None,
            "false_accepts": int(np.sum(acc & (tre > 1.0))),
            "refused": int(np.sum(~acc)),
            "refused_but_within_1mm": int(np.sum(~acc & (tre <= 1.0))),
            # The images' acceptance alone (before the tracker budget's predicted TRE).
            "image_success_rate": float((seen & (tre <= 1.0)).mean()),
            "image_false_accepts": int(np.sum(seen & (tre > 1.0))),
            "refused_by_predicted_tre": int(np.sum(seen & ~acc)),
            "refused_by_predicted_tre_within_1mm": int(np.sum(seen & ~acc & (tre <= 1.0))),
            "success_to_15mm": [int(np.sum(ok & (dist < 15.0))), int(np.sum(dist < 15.0))],
            "image_success_to_15mm": [
                int(np.sum(seen & (tre <= 1.0) & (dist < 15.0))),
                int(np.sum(dist < 15.0)),
            ],
            "image_false_accepts_to_15mm": int(np.sum(seen & (tre > 1.0) & (dist < 15.0))),
            "image_tre_mean_p95_max_mm": [
                float(v) for v in (tre[seen].mean(), np.percentile(tre[seen], 95), tre[seen].max())
            ]
            if seen.any()
            else None,
            "image_accepted_from_a_grid_start": int(
                np.sum(seen & np.array([r.get("restart_mm", 0.0) > 0 for r in rs]))
            ),
            "image_accepted_turned": int(
                np.sum(seen & np.array([bool(r.get("restart_deg", 0.0)) for r in rs]))
            ),
            "cpu_seconds_p90": float(np.percentile([r.get("cpu_seconds", np.nan) for r in rs], 90)),
            "accepted_from_a_grid_start": int(
                np.sum(acc & np.array([r.get("restart_mm", 0.0) > 0 for r in rs]))
            ),
            "seconds_median": float(np.median([r["seconds"] for r in rs])),
            "cpu_seconds_median": float(np.median([r.get("cpu_seconds", np.nan) for r in rs])),
            "success_by_start_mm": bins,
        }
    return out


def report(summary: dict, trials: int, group: int) -> None:
    from benchmarks.common import print_table

    ind, own = summary["independent"], summary["product DRR"]

    def fmt(s, key):
        v = s[key]
        return "-" if v is None else f"{v:.2f}"

    rows = [
        (
            "success (accepted, TRE <= 1 mm)",
            f"{100 * ind['success_rate']:.0f} %",
            f"product DRR: {100 * own['success_rate']:.0f} %",
            ">= 95 % to 15 mm",
        ),
        (
            "TRE at L3's pedicles, accepted: mean; p95; max (mm)",
            "; ".join(
                fmt(ind, k)
                for k in ("tre_accepted_mean_mm", "tre_accepted_p95_mm", "tre_accepted_max_mm")
            ),
            "product DRR: "
            + "; ".join(
                fmt(own, k)
                for k in ("tre_accepted_mean_mm", "tre_accepted_p95_mm", "tre_accepted_max_mm")
            ),
            "",
        ),
        (
            "false accepts (accepted, TRE > 1 mm); refused",
            f"{ind['false_accepts']}; {ind['refused']}",
            f"product DRR: {own['false_accepts']}; {own['refused']}",
            "0 false accepts",
        ),
        (
            "the images alone: success; false accepts; refused by the predicted TRE (<= 1 mm)",
            f"{100 * ind['image_success_rate']:.0f} %; {ind['image_false_accepts']}; "
            f"{ind['refused_by_predicted_tre']} ({ind['refused_by_predicted_tre_within_1mm']})",
            f"product DRR: {100 * own['image_success_rate']:.0f} %; {own['image_false_accepts']}; "
            f"{own['refused_by_predicted_tre']} ({own['refused_by_predicted_tre_within_1mm']})",
            "",
        ),
        (
            "success to 15 mm: final; the images alone (false accepts)",
            _to_15(ind),
            "product DRR: " + _to_15(own),
            ">= 95 %",
        ),
        (
            "the images alone: TRE mean; p95; max (mm); from a grid start; turned",
            _image_tre(ind),
            "product DRR: " + _image_tre(own),
            "",
        ),
        (
            "accepted from a grid start (the given one refused)",
            f"{ind['accepted_from_a_grid_start']}",
            f"product DRR: {own['accepted_from_a_grid_start']}",
            "",
        ),
        (
            "time per registration, median (s): wall; CPU (CPU p90)",
            f"{ind['seconds_median']:.1f}; {ind['cpu_seconds_median']:.1f} (p90 "
            f"{ind['cpu_seconds_p90']:.1f})",
            f"product DRR: {own['seconds_median']:.1f}; {own['cpu_seconds_median']:.1f} (p90 "
            f"{own['cpu_seconds_p90']:.1f})",
            "<= 5 s",
        ),
    ]
    for band, (k, n) in ind["success_by_start_mm"].items():
        k2, n2 = own["success_by_start_mm"][band]
        rows.append(
            (f"success, start {band} mm off", f"{k} of {n}", f"product DRR: {k2} of {n2}", "")
        )
    print_table(
        f"2D/3D registration on independent shots (issue 35): {trials} trials, seeds "
        f"[35, {group}, k], starts uniform in 0-{MAX_START_MM:g} mm / 0-{MAX_START_DEG:g} deg",
        rows,
    )


def _to_15(s: dict) -> str:
    (k, n), (ki, _) = s["success_to_15mm"], s["image_success_to_15mm"]
    return f"{k} of {n}; {ki} of {n} ({s['image_false_accepts_to_15mm']})"


def _image_tre(s: dict) -> str:
    t = s["image_tre_mean_p95_max_mm"]
    tre = "-" if t is None else "; ".join(f"{v:.2f}" for v in t)
    return f"{tre}; {s['image_accepted_from_a_grid_start']}; {s['image_accepted_turned']}"


def plot_capture(rows: list[dict], path: str, note: str) -> None:
    """Success rate against start distance, both kinds (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=120)
    edges = np.array(DISTANCE_BINS_MM)
    mids = 0.5 * (edges[1:] + edges[:-1])
    curves = [(k, m, "accepted") for k, m in (("independent", "o-"), ("product DRR", "s--"))]
    if any("image_accepted" in r for r in rows):  # the images' acceptance alone, beside
        curves += [
            (k, m, "image_accepted") for k, m in (("independent", "o:"), ("product DRR", "s:"))
        ]
    for kind, marker, key in curves:
        rs = [r for r in rows if r["kind"] == kind]
        dist = np.array([r["start_mm"] for r in rs])
        ok = np.array([bool(r.get(key, r["accepted"])) and r["tre_mm"] <= 1.0 for r in rs])
        rate, counts = [], []
        for a, b in itertools.pairwise(edges):
            sel = (dist >= a) & (dist < b)
            rate.append(100.0 * ok[sel].mean() if sel.any() else np.nan)
            counts.append(int(sel.sum()))
        label = kind if key == "accepted" else f"{kind}, the images alone (no predicted-TRE bound)"
        ax.plot(mids, rate, marker, label=label, alpha=1.0 if key == "accepted" else 0.6)
        for x, y, n in zip(mids, rate, counts, strict=True):
            if np.isfinite(y):
                ax.annotate(f"n={n}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("start's translation off the truth (mm; rotation uniform 0-10 deg)")
    ax.set_ylabel("success: accepted, TRE <= 1 mm (%)")
    ax.set_ylim(-5, 105)
    ax.set_xticks(edges)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"2D/3D registration capture range ({note})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def decided(row: dict) -> bool:
    """The committed acceptance
    (:func:`navigation.imaging.fluoro_registration.check_fluoro_result`, a
    pure function of what a row records) applied to a row recorded before it changed."""
    from navigation.imaging.fluoro_registration import (
        FluoroRegistrationError,
        FluoroResult,
        check_fluoro_result,
    )
    from navigation.tolerances import TOL

    if "shot_similarity" not in row:
        return False  # nothing found (refused before an optimum)
    views = row.get("view_similarity"), row.get("view_disagreement_mm")
    found = FluoroResult(
        np.eye(4), row["similarity"], 0, tuple(row["shot_similarity"]), None, *views
    )
    try:
        check_fluoro_result(found, row["moved_mm"])
    except FluoroRegistrationError:
        return False
    predicted = row.get("predicted_tre_mm")  # None: recorded before the prediction existed
    return predicted is None or predicted <= TOL.max_tre_mm


def from_rows(
    rows_path: str, group: int, out: str | None, plot: str | None, decide: bool = False
) -> dict:
    """The summary, table and picture of the trials a run printed (its stderr, one JSON row per
    line): the trials completed when a run is cut short; ``decide``: each row's acceptance
    re-decided by the committed check (:func:`decided`)."""
    with open(rows_path) as f:
        rows = [json.loads(line) for line in f if line.startswith("{")]
    if decide:
        rows = [{**r, "accepted": decided(r)} for r in rows]
    done = {r["trial"] for r in rows if r["kind"] == "independent"} & {
        r["trial"] for r in rows if r["kind"] == "product DRR"
    }
    rows = [r for r in rows if r["trial"] in done]  # both kinds of every trial kept
    summary = summarise(rows)
    report(summary, len(done), group)
    if out:
        with open(out, "w") as f:
            json.dump({"group": group, "summary": summary, "trials": rows}, f, indent=1)
    if plot:
        plot_capture(rows, plot, f"{len(done)} trials, seeds [35, {group}, k]")
    return summary


def profile(trial: int, group: int, kind: str = "independent", top: int = 20) -> dict:
    """One registration of a trial (seeds ``[35, group, trial]``, its ``kind`` of shot) under
    cProfile: its CPU seconds (``time.process_time``, all threads), evaluations, TRE and the
    functions taking the most time (printed)."""
    import cProfile
    import pstats

    from benchmarks.independent_scene import build_scene, start_offset
    from robot.transforms import make_transform

    scene = build_scene()
    centre = scene.targets_ct.mean(axis=0)
    C, C_inv = make_transform(np.eye(3), centre), make_transform(np.eye(3), -centre)
    rng = np.random.default_rng([35, group, trial])
    shots = _shots(scene, rng, [np.random.default_rng([35, group, trial, k]) for k in (1, 2)])
    offset, mm, deg = start_offset(rng, MAX_START_MM, MAX_START_DEG)
    start = scene.T_ref_ct @ C @ offset @ C_inv
    profiler = cProfile.Profile()
    profiler.enable()
    tre, accepted, sim, (_, cpu), seen = _trial(scene, shots[kind], start)
    profiler.disable()
    pstats.Stats(profiler).sort_stats("cumulative").print_stats(top)
    row = {"trial": trial, "group": group, "kind": kind, "start_mm": mm, "start_deg": deg}
    row |= {"tre_mm": tre, "accepted": accepted, "similarity": sim, "cpu_seconds": cpu, **seen}
    print(json.dumps(row))
    return row


def neighbours(trial: int, group: int) -> list[dict]:
    """The trial's shots (seeds ``[35, group, trial]``, both kinds) registered from a start
    that puts the CT's L3 on the patient's L4 and on its L2 (the level that looks alike): each
    row (printed) must be refused, whatever start it tried."""
    from benchmarks.independent_scene import build_scene
    from robot.transforms import make_transform

    scene = build_scene()
    level = {r.name: np.asarray(r.truth["T_ct_level"])[:3, 3] for r in scene.phantom.levels}
    rng = np.random.default_rng([35, group, trial])
    shots = _shots(scene, rng, [np.random.default_rng([35, group, trial, k]) for k in (1, 2)])
    rows = []
    for name in ("L4", "L2"):
        start = scene.T_ref_ct @ make_transform(np.eye(3), level[name] - level["L3"])
        for kind, kind_shots in shots.items():
            tre, accepted, sim, (_, cpu), seen = _trial(scene, kind_shots, start)
            rows.append({"trial": trial, "start_at": name, "kind": kind, "tre_mm": tre})
            rows[-1] |= {"accepted": accepted, "similarity": sim, "cpu_seconds": cpu, **seen}
            print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    a = sys.argv[1:]
    if a and a[0] == "neighbours":  # neighbours TRIAL GROUP
        neighbours(int(a[1]), int(a[2]))
        sys.exit(0)
    if a and a[0] == "profile":  # profile TRIAL GROUP [KIND]
        profile(int(a[1]), int(a[2]), a[3] if len(a) > 3 else "independent")
        sys.exit(0)
    if a and a[0] in ("rows", "decide"):  # rows|decide STDERR GROUP [OUT.json [PLOT.png]]
        out, png = (a[3] if len(a) > 3 else None), (a[4] if len(a) > 4 else None)
        from_rows(a[1], int(a[2]), out, png, decide=a[0] == "decide")
        sys.exit(0)
    run(
        int(a[0]) if a else 12,
        int(a[1]) if len(a) > 1 else 1,
        a[2] if len(a) > 2 else None,
        a[3] if len(a) > 3 else None,
    )
