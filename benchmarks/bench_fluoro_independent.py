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

import json
import sys
import time

import numpy as np

from benchmarks.common import usage_if_asked
from benchmarks.fluoro_independent_report import plot_capture, report, summarise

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
    usage_if_asked(a, __doc__)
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
