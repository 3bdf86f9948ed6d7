"""2D/3D registration from three and from four tracked shots, decided by the shot set's own
acceptance bounds (issue 35, item 4).

Each trial is :mod:`benchmarks.bench_fluoro_independent`'s (seeds ``[35, GROUP, trial]``: the
same AP, lateral and start) with ``oblique:45`` (seed ``[35, GROUP, trial, 3]``, as
:mod:`benchmarks.bench_fluoro_three_shots`) and ``oblique:-45`` (seed ``[35, GROUP, trial, 4]``)
added; the three-shot set is the first three of the four (the same images). Both kinds of shot
(the independent projector's and the product's DRR).

    python -m benchmarks.bench_fluoro_shot_sets run TRIALS GROUP [FIRST [KIND]]

prints one JSON row per registration (stderr). **How a row is recorded.** Each registration
runs the product's search (its levels, grid and turned restarts) with the images' acceptance
cut to its capture checks (:func:`capture_check`: the far-optimum bound, the floor on the
shots' mean at the joint optimum, the views' disagreement bound), and the predicted TRE
computed but not judged; so every accepted attempt's figures are in its row (each shot's
similarity at the joint optimum and alone, the disagreement, the predicted TRE, each beam's
direction in the CT). A row is then decided by the product's pure checks
(:func:`decided`: :func:`navigation.imaging.fluoro_registration.check_fluoro_result` on the
recorded figures, then the predicted TRE against ``--max-tre-mm``), so bounds tuned on one
group decide another group's rows without re-running it. Where the product's check refuses an
optimum the capture checks passed, the product would go on to its restarts; the row counts as
refused (``decided`` is a lower bound on the product's success; how many rows this concerns is
reported).

    python -m benchmarks.bench_fluoro_shot_sets product GROUP TRIAL KIND:N [KIND:N ...]

registers a trial's shots (``independent:3``, ``"product DRR:4"``, ...) by the product itself,
unpatched: what became of a row :func:`decided` refused after the capture checks passed.

    python -m benchmarks.bench_fluoro_shot_sets redecide THREE_SHOT_ROWS LIMIT_MM

decides ``bench_fluoro_three_shots``' rows (s6-35's group 1) by this acceptance.

    python -m benchmarks.bench_fluoro_shot_sets neighbours TRIAL GROUP

registers a trial's independent shots from starts at the neighbouring vertebrae (L4, L2: each
row must be refused).

    python -m benchmarks.bench_fluoro_shot_sets summary ROWS.jsonl LIMIT_MM [OUT.json [PLOT.png]]

decides the rows at ``--max-tre-mm LIMIT_MM``: success (accepted, TRE at L3's pedicles within
1 mm) to 15 mm and by start distance, false accepts, TRE of the accepted, CPU and wall time.
"""

from __future__ import annotations

import itertools
import json
import sys
import time

import numpy as np

from benchmarks.bench_fluoro_independent import trial_inputs
from benchmarks.fluoro_independent_report import DISTANCE_BINS_MM

EXTRA_VIEWS = ("oblique:45", "oblique:-45")
SHOT_SETS = {3: ("ap", "lateral", "oblique:45"), 4: ("ap", "lateral", *EXTRA_VIEWS)}


def capture_check(found, moved_mm: float) -> None:
    """The acceptance cut to what decides whether the search goes on to its restarts on a lost
    start: the far-optimum bound, the floor on the shots' mean similarity at the joint
    optimum, each shot registered alone and within the disagreement bound. The per-shot
    bounds (the floor in each shot, the views' own similarity) are left to :func:`decided`."""
    from navigation.imaging.fluoro_registration import FluoroRegistrationError
    from navigation.tolerances import TOL

    far = moved_mm > TOL.max_fluoro_change_mm
    low = not found.similarity >= TOL.min_fluoro_similarity
    alone = found.view_disagreement_mm is not None
    apart = alone and not max(found.view_disagreement_mm) <= TOL.max_fluoro_view_disagreement_mm
    if far or low or not alone or apart:
        raise FluoroRegistrationError("capture checks refused the optimum", found)


def register_recorded(scene, shots, start) -> dict:
    """One registration under :func:`capture_check` (the predicted TRE computed, not judged):
    its row's figures (TRE at L3's pedicles, the acceptance's inputs, time)."""
    from unittest import mock

    from benchmarks.bench_fluoro_independent import _record
    from navigation.imaging import fluoro_registration as fr
    from robot.transforms import invert_transform, transform_points

    t0, c0 = time.perf_counter(), time.process_time()
    captured = True
    with mock.patch.object(fr, "check_fluoro_result", capture_check):
        try:
            res = fr.register_fluoro(
                scene.ct.hu, scene.ct.affine, shots, start, scene.targets_ct, max_tre_mm=5.0
            )
        except fr.FluoroRegistrationError as e:
            res, captured = e.result, False
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    T = start if res is None else res.T_ref_ct
    err = np.linalg.norm(
        transform_points(T, scene.pedicles_ct)
        - transform_points(scene.T_ref_ct, scene.pedicles_ct),
        axis=1,
    )
    beams = [(invert_transform(T) @ s.T_ref_carm())[:3, 2].tolist() for s in shots]
    row = {"tre_mm": float(err.max()), "captured": captured, "seconds": wall, "cpu_seconds": cpu}
    row |= {"similarity": None if res is None else res.similarity, "beams_ct": beams}
    # The optimum and the shots' recorded P: the predicted TRE re-computed by later code
    # (:func:`repredicted`) and the error split (:mod:`benchmarks.fluoro_error_split`).
    row |= {"T_ref_ct": T.tolist(), "P_ref": [s.P_ref.tolist() for s in shots]}
    return row | _record(res, start, scene.targets_ct)


def run(trials: int, group: int, first: int = 0, kinds=None) -> list[dict]:
    """Trials ``first``.. of ``group``: three and four shots, of each of ``kinds`` (None: both
    kinds of shot); rows printed (stderr)."""
    from benchmarks.independent_scene import build_scene

    scene = build_scene()
    rows = []
    for trial in range(first, first + trials):
        t0 = time.perf_counter()
        shots, start, mm, deg, start_err = trial_inputs(scene, group, trial, EXTRA_VIEWS)
        render_s = time.perf_counter() - t0
        chosen = {k: v for k, v in shots.items() if kinds is None or k in kinds}
        for (kind, kind_shots), (n, names) in itertools.product(chosen.items(), SHOT_SETS.items()):
            row = {"trial": trial, "group": group, "kind": kind, "n_shots": n, "shots": names}
            row |= {"start_mm": mm, "start_deg": deg, "start_pedicle_mm": float(start_err)}
            row |= {"render_seconds_all": render_s}
            row |= register_recorded(scene, kind_shots[:n], start)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def neighbours(trial: int, group: int, kinds=("independent",)) -> list[dict]:
    """The trial's shots registered, three and four of them, from a start that puts the CT's
    L3 on the patient's L4 and on its L2 (the levels that look alike): rows (stderr) that the
    acceptance must refuse."""
    from benchmarks.independent_scene import build_scene
    from robot.transforms import make_transform

    scene = build_scene()
    level = {r.name: np.asarray(r.truth["T_ct_level"])[:3, 3] for r in scene.phantom.levels}
    shots = trial_inputs(scene, group, trial, EXTRA_VIEWS)[0]
    rows = []
    for name, kind, n in itertools.product(("L4", "L2"), kinds, SHOT_SETS):
        start = scene.T_ref_ct @ make_transform(np.eye(3), level[name] - level["L3"])
        row = {"trial": trial, "group": group, "start_at": name, "kind": kind, "n_shots": n}
        row |= {"start_mm": float(np.linalg.norm(level[name] - level["L3"])), "start_deg": 0.0}
        rows.append(row | register_recorded(scene, shots[kind][:n], start))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def product(group: int, trial: int, sets: list[tuple[str, int]]) -> list[dict]:
    """The trial's registrations of ``sets`` ((kind, number of shots), ...) by the product
    itself (its whole acceptance and its restarts, ``--max-tre-mm 1``): what a row that
    :func:`decided` refuses after the capture checks passed would have become (stderr)."""
    from benchmarks.bench_fluoro_independent import _trial
    from benchmarks.independent_scene import build_scene

    scene = build_scene()
    shots, start, mm, deg, _ = trial_inputs(scene, group, trial, EXTRA_VIEWS)
    rows = []
    for kind, n in sets:
        tre, accepted, sim, (wall, cpu), seen = _trial(scene, shots[kind][:n], start, 1.0)
        row = {"trial": trial, "group": group, "kind": kind, "n_shots": n, "product_run": True}
        row |= {"start_mm": mm, "start_deg": deg, "tre_mm": tre, "accepted": accepted}
        row |= {"similarity": sim, "seconds": wall, "cpu_seconds": cpu, **seen}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def decided(row: dict, limit_mm: float) -> bool:
    """The product's acceptance of a recorded row: its images' checks
    (:func:`navigation.imaging.fluoro_registration.check_fluoro_result` on the recorded
    figures, each shot's view kind from its beam in the CT) and the predicted TRE's 95 % value
    within ``limit_mm`` (``--max-tre-mm``)."""
    from navigation.imaging.fluoro_registration import (
        FluoroRegistrationError,
        FluoroResult,
        check_fluoro_result,
    )
    from navigation.imaging.fluoro_uncertainty import TrackerBudget, predicted_tre_refusal

    if not row["captured"]:
        return False
    found = FluoroResult(
        np.eye(4),
        row["similarity"],
        0,
        tuple(row["shot_similarity"]),
        np.eye(4),
        view_similarity=tuple(row["view_similarity"]),
        view_disagreement_mm=tuple(row["view_disagreement_mm"]),
        beams_ct=tuple(tuple(b) for b in row["beams_ct"]),
    )
    try:
        check_fluoro_result(found, row["moved_mm"])
    except FluoroRegistrationError:
        return False
    predicted = row.get("predicted_tre_mm")
    predicted = float("nan") if predicted is None else predicted  # none: refused
    return not predicted_tre_refusal(predicted, TrackerBudget(), limit_mm)


# A view's nominal beam in the CT (LPS), for rows that recorded none (bench_fluoro_three_shots).
NOMINAL_BEAMS = {"ap": (0.0, 1.0, 0.0), "lateral": (1.0, 0.0, 0.0)}
NOMINAL_BEAMS["oblique:45"] = (np.sqrt(0.5), np.sqrt(0.5), 0.0)
THREE_SHOT_PREDICTED_MM = 0.914  # the largest three-shot prediction on those rows (0.887-0.914)


def redecided_three_shots(path: str, limit_mm: float) -> dict:
    """``bench_fluoro_three_shots``' rows (s6-35) decided by this acceptance: each view's beam
    its nominal one; a row the images refused there has no prediction, taken as the largest
    three-shot one. Those rows ran the former acceptance's restarts, so this is what the rule
    makes of the same optima, not a run. Success to 15 mm and false accepts, per kind."""
    out = {}
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.startswith("{")]
    for r in rows:
        row = dict(r, captured=r.get("view_similarity") is not None)
        row["beams_ct"] = [NOMINAL_BEAMS[v] for v in r["shots"]]
        row["predicted_tre_mm"] = r.get("predicted_tre_mm") or THREE_SHOT_PREDICTED_MM
        acc, o = decided(row, limit_mm), out.setdefault(r["kind"], [0, 0, []])
        o[0] += int(acc and r["tre_mm"] <= 1.0 and r["start_mm"] < 15.0)
        o[1] += int(r["start_mm"] < 15.0)
        o[2] += [(r["trial"], round(r["tre_mm"], 3))] if acc and r["tre_mm"] > 1.0 else []
    for kind, (ok, n, fa) in out.items():
        print(f"{kind}: within 1 mm to 15 mm {ok} of {n}; false accepts {fa}")
    return out


def summary_of(rows: list[dict], limit_mm: float) -> dict:
    """Per shot set and kind, at ``--max-tre-mm limit_mm``: success to 15 mm and by start
    distance, false accepts, TRE of the accepted (mean, p95, max), refusals, time."""
    out = {}
    for n, kind in dict.fromkeys((r["n_shots"], r["kind"]) for r in rows):
        rs = [r for r in rows if r["n_shots"] == n and r["kind"] == kind]
        tre, dist = np.array([r["tre_mm"] for r in rs]), np.array([r["start_mm"] for r in rs])
        acc = np.array([decided(r, limit_mm) for r in rs])
        captured = np.array([r["captured"] for r in rs])
        ok, to15 = acc & (tre <= 1.0), dist < 15.0
        bins = {}
        for a, b in itertools.pairwise(DISTANCE_BINS_MM):
            sel = (dist >= a) & (dist < b)
            bins[f"{a:g}-{b:g}"] = [int(ok[sel].sum()), int(sel.sum())]
        t = tre[acc]
        out[f"{n} shots, {kind}"] = {
            "trials": len(rs),
            "success_to_15mm": [int((ok & to15).sum()), int(to15.sum())],
            "success": [int(ok.sum()), len(rs)],
            "false_accepts": int((acc & (tre > 1.0)).sum()),
            "false_accept_trials": [
                r["trial"] for r, a, e in zip(rs, acc, tre, strict=True) if a and e > 1.0
            ],
            "tre_accepted_mean_p95_max_mm": _stats(t),
            "refused_captured_within_1mm": int((captured & ~acc & (tre <= 1.0)).sum()),
            "refused_captured_over_1mm": int((captured & ~acc & (tre > 1.0)).sum()),
            "not_captured": int((~captured).sum()),
            "cpu_seconds_median_p90": _median_p90([r["cpu_seconds"] for r in rs]),
            "wall_seconds_median_p90": _median_p90([r["seconds"] for r in rs]),
            "success_by_start_mm": bins,
        }
    return out


def _stats(t: np.ndarray) -> list[float] | None:
    return [float(t.mean()), float(np.percentile(t, 95)), float(t.max())] if t.size else None


def _median_p90(v) -> list[float]:
    return [float(np.median(v)), float(np.percentile(v, 90))]


def read_rows(path: str) -> list[dict]:
    """A run's rows (one JSON row per line), only trials whose every registration finished."""
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.startswith("{")]
    per = {}
    for r in rows:
        per.setdefault(r["trial"], []).append(r)
    full = len({(r["kind"], r["n_shots"]) for r in rows})  # the registrations a trial makes
    return [r for t in sorted(per) if len(per[t]) == full for r in per[t]]


def plot(summary: dict, path: str, note: str) -> None:
    """Success rate against start distance, one line per shot set and kind, n per bin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    mids = [(a + b) / 2 for a, b in itertools.pairwise(DISTANCE_BINS_MM)]
    for i, (name, s) in enumerate(summary.items()):
        k = [v[0] for v in s["success_by_start_mm"].values()]
        n = [v[1] for v in s["success_by_start_mm"].values()]
        rate = [100.0 * a / b if b else np.nan for a, b in zip(k, n, strict=True)]
        style = "-" if "independent" in name else "--"
        x = np.asarray(mids) + 0.25 * (i - 1.5)  # side by side: the lines often coincide
        label = f"{name}: to 15 mm {s['success_to_15mm'][0]}/{s['success_to_15mm'][1]}"
        ax.plot(x, rate, style, marker="o", label=f"{label}, false accepts {s['false_accepts']}")
    first = next(iter(summary.values()))["success_by_start_mm"].values()
    for m, v in zip(mids, first, strict=True):
        ax.annotate(f"n={v[1]}", (m, 3), ha="center", fontsize=8)
    ax.axhline(95, color="grey", lw=0.8, ls=":")
    ax.set(xlabel="start distance (mm, 0-20; 0-10 deg)", ylabel="accepted within 1 mm (%)")
    ax.set(ylim=(0, 105), title=note)
    ax.legend(fontsize=7, loc="center left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def summary(rows_path: str, limit_mm: float, out=None, png=None) -> dict:
    """The rows decided at ``limit_mm``: printed; the summary (``out``) and the plot (``png``)."""
    with open(rows_path) as f:
        starts = [json.loads(line) for line in f if '"start_at"' in line]
    for r in starts:  # the neighbouring vertebra's rows: each must be refused
        verdict = "ACCEPTED" if decided(r, limit_mm) else "refused"
        print(f"start at {r['start_at']}, {r['n_shots']} shots, {r['kind']}: {verdict}", end="")
        print(f" (TRE {r['tre_mm']:.1f} mm, alone {np.round(r['view_similarity'], 3).tolist()})")
    if starts:
        return {}
    rows = read_rows(rows_path)
    s = summary_of(rows, limit_mm)
    groups = sorted({r["group"] for r in rows})
    trials = len({r["trial"] for r in rows})
    print(f"{trials} trials, groups {groups}, --max-tre-mm {limit_mm:g}")
    for name, v in s.items():
        print(name, json.dumps(v))
    if out:
        with open(out, "w") as f:
            json.dump({"groups": groups, "limit_mm": limit_mm, "summary": s}, f, indent=1)
    if png:
        plot(s, png, f"{trials} trials, seeds [35, {groups[0]}, k], --max-tre-mm {limit_mm:g}")
    return s


if __name__ == "__main__":
    a = sys.argv[1:]
    if a and a[0] == "run":  # run TRIALS GROUP [FIRST [KIND]]
        first, kinds = (int(a[3]) if len(a) > 3 else 0), (a[4:5] or None)
        run(int(a[1]), int(a[2]), first, kinds)
    elif a and a[0] == "product":  # product GROUP TRIAL KIND:N [KIND:N ...]
        product(int(a[1]), int(a[2]), [(k, int(n)) for k, n in (x.split(":") for x in a[3:])])
    elif a and a[0] == "redecide":  # redecide THREE_SHOT_ROWS LIMIT
        redecided_three_shots(a[1], float(a[2]))
    elif a and a[0] == "neighbours":  # neighbours TRIAL GROUP
        neighbours(int(a[1]), int(a[2]))
    elif a and a[0] == "summary":  # summary ROWS LIMIT [OUT [PNG]]
        summary(a[1], float(a[2]), *(a[3:5]))
    else:
        sys.exit(__doc__)
