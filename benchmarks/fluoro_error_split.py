"""The 2D/3D registration's error split into the tracked C-arm's part and the images' part
(issue 35, item 4: "every failure refused"), and the predicted TRE's calibration.

    python -m benchmarks.fluoro_error_split tracker ROWS.jsonl GROUP

for each row of :mod:`benchmarks.bench_fluoro_shot_sets` (three and four shots): the
simulator's *realised* marker error of the trial's shots (known here only: the product never
sees it) through the first-order map
(:func:`navigation.imaging.fluoro_uncertainty.target_sensitivity`) at L3's pedicles, against
the TRE the registration reached; where the row records its optimum (``T_ref_ct``), the
error's vector at each pedicle split: ``actual = tracker (linear) + the rest`` (the images',
the optimiser's and the map's non-linearity). No registration is run.

    python -m benchmarks.fluoro_error_split rerun GROUP TRIAL N [N ...]

re-registers a trial's independent shots (the first ``N`` of AP, lateral, oblique:45,
oblique:-45; :mod:`benchmarks.bench_fluoro_shot_sets`' capture checks) four ways: the recorded
C-arm poses (as the shots were tracked) and the exact ones (no tracker error), each from the
trial's start and from the true pose. Its rows (stderr) give the error's parts: exact poses
from the true pose is the images' bias at convergence; exact poses from the start adds the
optimiser's; recorded from the true pose adds the tracker's.

    python -m benchmarks.fluoro_error_split calibration ROWS.jsonl LIMIT_MM

the predicted TRE against the actual over a group's rows, as the product computes it now
(:func:`navigation.imaging.fluoro_uncertainty.shots_predicted_tre_mm` at the row's optimum
and shots): how many of the registrations the images accept reach an error over their
predicted 95 % value (a calibrated prediction: about 5 % at the worst target, fewer at the
pedicles), and the decisions at ``--max-tre-mm LIMIT_MM``.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from benchmarks.bench_fluoro_shot_sets import SHOT_SETS, read_rows


def _pedicle_moves(scene, T: np.ndarray) -> np.ndarray:
    """(2, 3) L3's pedicle centres' error (ref mm) under ``T`` (4, 4) against the truth."""
    from robot.transforms import transform_points

    return transform_points(T, scene.pedicles_ct) - transform_points(
        scene.T_ref_ct, scene.pedicles_ct
    )


def _worst_target_mm(scene, T: np.ndarray) -> float:
    """The largest error (mm) at the planned entries and tips under ``T`` (4, 4): where the
    prediction is made."""
    from robot.transforms import transform_points

    d = transform_points(T, scene.targets_ct) - transform_points(scene.T_ref_ct, scene.targets_ct)
    return float(np.linalg.norm(d, axis=1).max())


def tracker_split(scene, group: int, row: dict) -> dict:
    """One row's error: the realised marker error through the map at the pedicles (mm, the
    larger), and with the row's optimum, the rest (actual - tracker, per pedicle, the larger)
    and the cosine between the two parts' vectors."""
    from benchmarks.fluoro_tracker_check import _trial_geometry
    from navigation.imaging.fluoro_uncertainty import (
        bone_points_ct,
        image_sensitivity,
        target_sensitivity,
    )
    from robot.transforms import transform_points

    T0 = scene.T_ref_ct
    bone = transform_points(
        T0, bone_points_ct(scene.ct.hu, scene.ct.affine, scene.targets_ct, 25.0)
    )
    K, T, m, e = _trial_geometry(scene, group, row["trial"], tuple(row["shots"]))
    pedicles = transform_points(T0, scene.pedicles_ct)
    trk = (target_sensitivity(K, T, m, bone, pedicles) @ e).reshape(-1, 3)
    out = {"trial": row["trial"], "n_shots": row["n_shots"], "tre_mm": row["tre_mm"]}
    out |= {"tracker_mm": float(np.linalg.norm(trk, axis=1).max())}
    if "T_ref_ct" in row:
        act = _pedicle_moves(scene, np.asarray(row["T_ref_ct"]))
        rest = act - trk
        out["rest_mm"] = float(np.linalg.norm(rest, axis=1).max())
        out["rest_ref_mm"] = rest.tolist()
        out["tracker_ref_mm"] = trk.tolist()
        out["cos"] = float(np.sum(act * trk) / (np.linalg.norm(act) * np.linalg.norm(trk)))
        B = image_sensitivity(K, T, bone, pedicles)  # (6, 2S): per mm of image shift
        out["image_trace_mm2"] = float(np.sum(B**2))  # E|rest|^2 / sigma^2 at the pedicles
    return out


def image_sigma_mm(splits: list[dict]) -> float:
    """The image-match error per shot (mm per axis at the targets' centre) that explains the
    rest (:func:`tracker_split`): sum |rest|^2 / sum trace(B B^T) over the pedicles of the
    rows given (the moment estimate under :func:`image_sensitivity`'s model)."""
    rest2 = sum(float(np.sum(np.asarray(s["rest_ref_mm"]) ** 2)) for s in splits)
    return float(np.sqrt(rest2 / sum(s["image_trace_mm2"] for s in splits)))


def tracker(rows_path: str, group: int) -> list[dict]:
    """:func:`tracker_split` of every row (printed); then per shot set the rest's RMS."""
    from benchmarks.independent_scene import build_scene

    scene = build_scene()
    out = []
    for row in read_rows(rows_path):
        s = tracker_split(scene, group, row) | {"captured": row["captured"]}
        out.append(s)
        print(json.dumps({k: v for k, v in s.items() if k != "rest_ref_mm"}))
    for n in sorted({s["n_shots"] for s in out}):
        sel = [
            s
            for s in out
            if s["n_shots"] == n and s["captured"] and "rest_mm" in s and s["tre_mm"] < 5.0
        ]
        if sel:
            rest = np.concatenate([np.asarray(s["rest_ref_mm"]) for s in sel])
            trk = np.concatenate([np.asarray(s["tracker_ref_mm"]) for s in sel])
            gain = float(np.sum(rest * trk) / np.sum(trk**2))  # the rest along the tracker's
            print(f"{n} shots: {len(sel)} captured at this level; the rest (ref mm): mean", end=" ")
            print(rest.mean(axis=0).round(3).tolist(), "RMS", end=" ")
            print(np.sqrt(np.mean(rest**2, axis=0)).round(3).tolist(), end="; ")
            print(f"its regression on the tracker's part {gain:.3f};", end=" ")
            print(f"image sigma {image_sigma_mm(sel):.3f} mm per axis per shot")
    return out


WEIGHTS = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.25, 0.2, 0.15, 0.1, 0.05)


def _fit_rows(sources: list[tuple[str, int]]) -> list[dict]:
    """The rows of ``sources`` ((ROWS.jsonl, GROUP), ...) a fit uses: registrations the
    images' capture checks passed that reached this level (TRE under 3 mm), two shots or more
    (:mod:`benchmarks.bench_fluoro_shot_sets`' and ``bench_fluoro_three_shots``' rows)."""
    out = []
    for path, group in sources:
        with open(path) as f:
            rows = [json.loads(line) for line in f if line.startswith("{")]
        for r in rows:
            ok = r.get("captured", r.get("image_accepted", r.get("accepted")))
            if ok and r["tre_mm"] < 3.0 and "start_at" not in r and "product_run" not in r:
                out.append(r | {"group": group, "shots": r.get("shots", ["ap", "lateral"])})
    return out


def fit(sources: list[tuple[str, int]]) -> dict:
    """The obliques' weight in the match (:func:`navigation.imaging.fluoro_uncertainty.
    shot_weights`) that best explains the rows' TRE at the pedicles (the larger) from their
    realised marker errors through the weighted map, per weight of :data:`WEIGHTS`: the RMS
    and mean of TRE - mapped, by shot count; and the image-match error per shot that the
    rest's mean square leaves (:func:`image_sensitivity`'s trace at the pedicles)."""
    from benchmarks.fluoro_tracker_check import _trial_geometry
    from benchmarks.independent_scene import build_scene
    from navigation.imaging.fluoro_uncertainty import (
        bone_points_ct,
        image_sensitivity,
        target_sensitivity,
    )
    from robot.transforms import transform_points

    scene = build_scene()
    T0 = scene.T_ref_ct
    bone = transform_points(
        T0, bone_points_ct(scene.ct.hu, scene.ct.affine, scene.targets_ct, 25.0)
    )
    ped = transform_points(T0, scene.pedicles_ct)
    rows = _fit_rows(sources)
    geo = {}
    for r in rows:
        key = (r["group"], r["trial"], tuple(r["shots"]))
        geo.setdefault(key, _trial_geometry(scene, *key))
    out = {"rows": len(rows), "by_weight": {}}
    for w in WEIGHTS:
        per = {}
        for r in rows:
            K, T, m, e = geo[(r["group"], r["trial"], tuple(r["shots"]))]
            ws = [w if v.startswith("oblique") else 1.0 for v in r["shots"]]
            mapped = np.linalg.norm(
                (target_sensitivity(K, T, m, bone, ped, ws) @ e).reshape(-1, 3), axis=1
            ).max()
            trace = float(np.sum(image_sensitivity(K, T, bone, ped, ws) ** 2)) / 2.0
            per.setdefault(len(r["shots"]), []).append((r["tre_mm"], float(mapped), trace))
        res = {}
        for n, v in sorted(per.items()):
            t, mp, tr = np.array(v).T
            d = t - mp
            sigma2 = (np.mean(t**2) - np.mean(mp**2)) / np.mean(tr)
            res[n] = {
                "rows": len(v),
                "rms_mm": float(np.sqrt(np.mean(d**2))),
                "mean_mm": float(np.mean(d)),
                "rms_ratio": float(np.sqrt(np.mean(t**2) / np.mean(mp**2))),
                "image_sigma_mm": float(np.sqrt(max(sigma2, 0.0))),
            }
        out["by_weight"][w] = res
        print(f"oblique weight {w:g}: {json.dumps(res)}", flush=True)
    return out


def calibrate(sources: list[tuple[str, int]]) -> dict:
    """The predicted TRE's calibration on rows that recorded no optimum (``_fit_rows``): each
    row's shots re-made from its seeds (:func:`benchmarks.fluoro_tracker_check.trial_poses`),
    the prediction at the true pose (it moves by hundredths of a mm over an accepted
    optimum's error), by the equal-weight tracker map alone (before) and by the product's
    ``shots_predicted_tre_mm`` now; per shot count, how many TREs (at the pedicles) exceed
    each row's 95 % value, and the values' range."""
    from benchmarks.fluoro_tracker_check import trial_poses
    from benchmarks.independent_scene import build_scene
    from navigation.imaging.carm import projection
    from navigation.imaging.fluoro_registration import ROI_PAD_MM, FluoroShot
    from navigation.imaging.fluoro_uncertainty import (
        TrackerBudget,
        bone_points_ct,
        predicted_tre_mm,
        shots_predicted_tre_mm,
        target_sensitivity,
    )
    from robot.transforms import transform_points

    scene = build_scene()
    T0, hu, affine = scene.T_ref_ct, scene.ct.hu, scene.ct.affine
    bone = transform_points(T0, bone_points_ct(hu, affine, scene.targets_ct, 25.0))
    targets = transform_points(T0, scene.targets_ct)
    cache, per = {}, {}
    for r in _fit_rows(sources):
        key = (r["group"], r["trial"], tuple(r["shots"]))
        if key not in cache:
            shots = [
                FluoroShot(np.zeros((c.pixels, c.pixels)), projection(c, T0 @ rec), c)
                for c, _, rec in trial_poses(scene, *key)
            ]
            K, T = [s.carm.intrinsics() for s in shots], [s.T_ref_carm() for s in shots]
            m = [np.array([0.0, 0.0, s.carm.sid_mm]) for s in shots]
            before = predicted_tre_mm(target_sensitivity(K, T, m, bone, targets), TrackerBudget())
            now = shots_predicted_tre_mm(
                T0, hu, affine, shots, scene.targets_ct, ROI_PAD_MM[128], TrackerBudget()
            )
            cache[key] = (before, now)
        per.setdefault(len(r["shots"]), []).append((r["tre_mm"], *cache[key]))
    out = {}
    for n, v in sorted(per.items()):
        t, before, now = np.array(v).T
        out[n] = {
            "rows": len(v),
            "over_p95_before": int(np.sum(t > before)),
            "over_p95_now": int(np.sum(t > now)),
            "p95_before_mm": [float(before.min()), float(before.max())],
            "p95_now_mm": [float(now.min()), float(now.max())],
            "over_1mm": int(np.sum(t > 1.0)),
        }
        print(f"{n} shots: {json.dumps(out[n])}", flush=True)
    return out


def predictions(pairs: list[tuple[float, float]], limit_mm: float = 1.0) -> dict:
    """For each (oblique weight, image sigma mm) of ``pairs`` and each set of exactly aimed
    shots (``fluoro_tracker_check.VIEW_SETS``' first three) on the benchmark's scene under the
    default budget: the 95 % and 99 % values of the worst target's error and the share over
    ``limit_mm`` (100,000 seeded draws through the weighted maps)."""
    from benchmarks.fluoro_tracker_check import VIEW_SETS
    from benchmarks.independent_scene import PIXELS, build_scene
    from navigation.imaging.carm import CArm, shot_at
    from navigation.imaging.fluoro_uncertainty import (
        TrackerBudget,
        bone_points_ct,
        image_sensitivity,
        target_sensitivity,
    )
    from robot.transforms import transform_points

    scene = build_scene()
    T0, b = scene.T_ref_ct, TrackerBudget()
    centre = scene.targets_ct.mean(axis=0)
    bone = transform_points(
        T0, bone_points_ct(scene.ct.hu, scene.ct.affine, scene.targets_ct, 25.0)
    )
    targets = transform_points(T0, scene.targets_ct)
    out = {}
    for names in VIEW_SETS[:3]:
        carm = CArm(pixels=PIXELS)
        T = [T0 @ shot_at(carm, v, centre).T_ct_carm for v in names]
        K = [carm.intrinsics()] * len(names)
        m = [np.array([0.0, 0.0, carm.sid_mm])] * len(names)
        for w, sigma in pairs:
            ws = [w if v.startswith("oblique") else 1.0 for v in names]
            A = target_sensitivity(K, T, m, bone, targets, ws)
            B = image_sensitivity(K, T, bone, targets, ws)
            rng = np.random.default_rng(0)
            s6 = np.r_[np.full(3, b.sigma_mm), np.full(3, np.radians(b.sigma_deg))]
            e = rng.normal(size=(100_000, A.shape[1])) * np.tile(s6, len(names))
            moves = e @ A.T + (rng.normal(size=(100_000, B.shape[1])) * sigma) @ B.T
            worst = np.linalg.norm(moves.reshape(len(e), -1, 3), axis=2).max(axis=1)
            key = f"{' + '.join(names)}, weight {w:g}, image {sigma:g} mm"
            out[key] = {
                "p95_mm": float(np.quantile(worst, 0.95)),
                "p99_mm": float(np.quantile(worst, 0.99)),
                "over_limit": float(np.mean(worst > limit_mm)),
            }
            print(f"{key}: {json.dumps(out[key])}", flush=True)
    return out


def exact_shots(scene, group: int, trial: int, shots: list) -> list:
    """The trial's shots (``FluoroShot``, their images) with each C-arm's exact pose."""
    from benchmarks.fluoro_tracker_check import trial_poses
    from navigation.imaging.carm import projection
    from navigation.imaging.fluoro_registration import FluoroShot

    views = SHOT_SETS[4][: len(shots)]
    poses = trial_poses(scene, group, trial, views)
    return [
        FluoroShot(s.line_integrals, projection(carm, scene.T_ref_ct @ true), carm)
        for s, (carm, true, _) in zip(shots, poses, strict=True)
    ]


def rerun(group: int, trial: int, counts: list[int]) -> list[dict]:
    """:func:`exact_shots` and the recorded ones, from the trial's start and from the truth,
    for each shot count in ``counts``: rows (stderr) with the pedicles' error vectors."""
    from benchmarks.bench_fluoro_independent import trial_inputs
    from benchmarks.bench_fluoro_shot_sets import EXTRA_VIEWS, register_recorded
    from benchmarks.independent_scene import build_scene

    scene = build_scene()
    shots, start, mm, deg, _ = trial_inputs(scene, group, trial, EXTRA_VIEWS)
    recorded = shots["independent"]
    exact = exact_shots(scene, group, trial, recorded)
    rows = []
    for n in counts:
        for poses, kind_shots in (("recorded", recorded[:n]), ("exact", exact[:n])):
            for start_name, T in (("start", start), ("truth", scene.T_ref_ct)):
                t0 = time.process_time()
                r = register_recorded(scene, kind_shots, T)
                row = {"group": group, "trial": trial, "n_shots": n, "poses": poses}
                row |= {"from": start_name, "start_mm": mm, "start_deg": deg}
                row |= {"tre_mm": r["tre_mm"], "captured": r["captured"]}
                row |= {"pedicle_error_ref_mm": _pedicle_moves(scene, np.asarray(r["T_ref_ct"]))}
                row["pedicle_error_ref_mm"] = row["pedicle_error_ref_mm"].tolist()
                row |= {"cpu_seconds": time.process_time() - t0}
                row |= {"predicted_tre_mm": r.get("predicted_tre_mm")}
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def repredicted(scene, row: dict) -> float:
    """The predicted TRE (mm, 95 % value) the product's code computes now for the row's
    optimum and shots (``T_ref_ct``, ``P_ref``: the same figure ``register_fluoro`` would)."""
    from benchmarks.independent_scene import PIXELS
    from navigation.imaging.carm import CArm
    from navigation.imaging.fluoro_registration import ROI_PAD_MM, FluoroShot
    from navigation.imaging.fluoro_uncertainty import TrackerBudget, shots_predicted_tre_mm

    shots = [
        FluoroShot(np.zeros((PIXELS, PIXELS)), np.asarray(P), CArm(pixels=PIXELS))
        for P in row["P_ref"]
    ]
    T = np.asarray(row["T_ref_ct"])
    args = (scene.ct.hu, scene.ct.affine, shots, scene.targets_ct, ROI_PAD_MM[128])
    return shots_predicted_tre_mm(T, *args, TrackerBudget())


def calibration(rows_path: str, limit_mm: float, out_path: str | None = None) -> dict:
    """Per shot set: the captured registrations (the images' capture checks passed) whose TRE
    at the pedicles exceeds their predicted 95 % value (re-computed: :func:`repredicted`), the
    predicted values' range, and the product's decisions on the rows with those values
    (:func:`benchmarks.bench_fluoro_shot_sets.summary_of`)."""
    from benchmarks.bench_fluoro_shot_sets import summary_of
    from benchmarks.independent_scene import build_scene

    scene = build_scene()
    rows = read_rows(rows_path)
    for r in rows:
        r["predicted_tre_mm_recorded"] = r.get("predicted_tre_mm")
        if r["captured"]:
            r["predicted_tre_mm"] = repredicted(scene, r)
            r["tre_targets_mm"] = _worst_target_mm(scene, np.asarray(r["T_ref_ct"]))
    out = {"rows": rows_path, "limit_mm": limit_mm, "sets": {}}
    for n in sorted({r["n_shots"] for r in rows}):
        cap = [r for r in rows if r["n_shots"] == n and r["captured"]]
        near = [r for r in cap if r["moved_mm"] <= 18.0 and r["tre_mm"] <= 5.0]  # this level
        over = [
            (r["trial"], round(r["tre_mm"], 3), round(r["predicted_tre_mm"], 3))
            for r in near
            if r["tre_mm"] > r["predicted_tre_mm"]
        ]
        pred = [r["predicted_tre_mm"] for r in near]
        out["sets"][n] = {
            "captured_at_this_level": len(near),
            "over_predicted": over,
            "share_over_predicted": len(over) / max(1, len(near)),
            "predicted_min_max_mm": [min(pred), max(pred)] if pred else None,
            "tre_max_mm": max((r["tre_mm"] for r in near), default=None),
            "over_predicted_at_targets": [
                (r["trial"], round(r["tre_targets_mm"], 3))
                for r in near
                if r["tre_targets_mm"] > r["predicted_tre_mm"]
            ],
        }
        print(f"{n} shots: {json.dumps(out['sets'][n])}")
    out["summary"] = summary_of(rows, limit_mm)
    for name, v in out["summary"].items():
        print(name, json.dumps(v))
    if out_path:
        with open(out_path, "w") as f:
            json.dump(out, f, indent=1)
    return out


def two_shots(group: int, first: int, count: int) -> list[dict]:
    """Trials ``first``.. of ``group``: the AP and the lateral alone (independent shots, the
    same images as the shot sets' first two), by :mod:`benchmarks.bench_fluoro_shot_sets`'
    capture run: rows (stderr) with each registration's CPU seconds, beside the shot sets'."""
    from benchmarks.bench_fluoro_independent import trial_inputs
    from benchmarks.bench_fluoro_shot_sets import register_recorded
    from benchmarks.independent_scene import build_scene

    scene = build_scene()
    rows = []
    for trial in range(first, first + count):
        shots, start, mm, deg, _ = trial_inputs(scene, group, trial)
        row = {"trial": trial, "group": group, "kind": "independent", "n_shots": 2}
        row |= {"shots": ["ap", "lateral"], "start_mm": mm, "start_deg": deg}
        rows.append(row | register_recorded(scene, shots["independent"], start))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


if __name__ == "__main__":
    a = sys.argv[1:]
    if a[:1] == ["tracker"]:
        tracker(a[1], int(a[2]))
    elif a[:1] == ["calibration"]:
        calibration(a[1], float(a[2]), *(a[3:4]))
    elif a[:1] == ["fit"]:  # fit ROWS GROUP [ROWS GROUP ...]
        fit([(a[i], int(a[i + 1])) for i in range(1, len(a) - 1, 2)])
    elif a[:1] == ["calibrate"]:  # calibrate ROWS GROUP [ROWS GROUP ...]
        calibrate([(a[i], int(a[i + 1])) for i in range(1, len(a) - 1, 2)])
    elif a[:1] == ["predict"]:  # predict W:SIGMA [W:SIGMA ...]
        predictions([tuple(float(x) for x in p.split(":")) for p in a[1:]])
    elif a[:1] == ["two"]:  # two GROUP FIRST COUNT
        two_shots(int(a[1]), int(a[2]), int(a[3]))
    elif a[:1] == ["rerun"]:
        rerun(int(a[1]), int(a[2]), [int(n) for n in a[3:]])
    else:
        sys.exit(__doc__)
