"""The 2D/3D registration's predicted TRE against what the benchmark's tracked C-arm did (issue
35): for each trial of ``bench_fluoro_independent``'s rows, the first-order map
(:func:`navigation.imaging.fluoro_uncertainty.target_sensitivity`) applied to the simulator's
*realised* marker error of that trial's two shots (the truth, known here only: the product
never sees it) against the TRE each registration reached; and the default budget's 95 % value
(what the product decides on) for the same shots.

    python -m benchmarks.fluoro_tracker_check ROWS.jsonl GROUP
    python -m benchmarks.fluoro_tracker_check views

A check of the model, not of the decision: if the first-order map is right, the realised
error through it explains the registrations' TRE (their image-side error added).
"""

from __future__ import annotations

import json
import sys

import numpy as np


def trial_poses(scene, group: int, trial: int, shots=("ap", "lateral")) -> list[tuple]:
    """The trial's C-arms as ``bench_fluoro_independent.trial_inputs`` draws them (``rng``'s
    draws in the same order for the AP and the lateral; each further view ``i`` from its own
    seed ``[35, group, trial, 3 + i]``, as there; nothing rendered): per shot (the product's
    C-arm, its true ``T_ct_carm`` (4, 4), the ``T_ct_carm`` its tracked marker records)."""
    from benchmarks.independent_scene import PIXELS, tracked_carm

    rng = np.random.default_rng([35, group, trial])
    centre = scene.targets_ct.mean(axis=0)
    extra = [np.random.default_rng([35, group, trial, 3 + i]) for i in range(len(shots) - 2)]
    return [
        tracked_carm(view, centre + r.normal(0.0, 5.0, 3), r, PIXELS)
        for view, r in zip(shots, [rng, rng, *extra], strict=True)
    ]


def _trial_geometry(scene, group: int, trial: int, shots=("ap", "lateral")):
    """The trial's shots (:func:`trial_poses`): K, recorded ``T_ref_carm``, the marker, and each
    shot's realised marker error (translation mm, rotation vector rad, C-arm frame)."""
    from scipy.spatial.transform import Rotation

    from navigation.imaging.carm import projection
    from navigation.imaging.fluoro_registration import FluoroShot
    from robot.transforms import invert_transform

    K, T, m, e = [], [], [], []
    for carm, true, recorded in trial_poses(scene, group, trial, shots):
        shot = FluoroShot(
            np.zeros((carm.pixels, carm.pixels)), projection(carm, scene.T_ref_ct @ recorded), carm
        )
        marker = np.array([0.0, 0.0, carm.sid_mm])
        E = invert_transform(true) @ recorded
        R = E[:3, :3]
        e.append(np.r_[E[:3, 3] - (marker - R @ marker), Rotation.from_matrix(R).as_rotvec()])
        K.append(shot.carm.intrinsics())
        T.append(shot.T_ref_carm())
        m.append(marker)
    return K, T, m, np.concatenate(e)


def check(rows_path: str, group: int) -> dict:
    """Per trial: the realised error's TRE at L3's pedicles through the map, each kind's TRE,
    the budget's 95 % value at the targets; then their correlation and differences (accepted
    by the images)."""
    from benchmarks.independent_scene import build_scene
    from navigation.imaging.fluoro_uncertainty import (
        TrackerBudget,
        bone_points_ct,
        predicted_tre_mm,
        target_sensitivity,
    )
    from robot.transforms import transform_points

    scene = build_scene()
    T0 = scene.T_ref_ct
    bone = transform_points(
        T0, bone_points_ct(scene.ct.hu, scene.ct.affine, scene.targets_ct, 25.0)
    )
    with open(rows_path) as f:
        rows = [json.loads(line) for line in f if line.startswith("{")]
    seen = {(r["trial"], r["kind"]): r for r in rows}
    pairs, budget_values = [], []
    for trial in sorted({r["trial"] for r in rows}):
        views = tuple(next(r for r in rows if r["trial"] == trial).get("shots", ("ap", "lateral")))
        K, T, m, e = _trial_geometry(scene, group, trial, views)
        at_pedicles = target_sensitivity(K, T, m, bone, transform_points(T0, scene.pedicles_ct))
        realised = float(np.linalg.norm((at_pedicles @ e).reshape(-1, 3), axis=1).max())
        at_targets = target_sensitivity(K, T, m, bone, transform_points(T0, scene.targets_ct))
        budget_values.append(predicted_tre_mm(at_targets, TrackerBudget()))
        line = [f"trial {trial}: realised error through the map {realised:.3f} mm"]
        for kind in ("independent", "product DRR"):
            r = seen.get((trial, kind))
            if r is None:
                continue
            line.append(f"{kind} TRE {r['tre_mm']:.3f}")
            if r.get("image_accepted", r["accepted"]):
                pairs.append((realised, r["tre_mm"]))
        print("; ".join(line) + f"; budget's 95 % value {budget_values[-1]:.3f}")
    p, t = np.array(pairs).T
    out = {
        "registrations": len(pairs),
        "correlation": float(np.corrcoef(p, t)[0, 1]),
        "mean_difference_mm": float(np.mean(t - p)),
        "rms_difference_mm": float(np.sqrt(np.mean((t - p) ** 2))),
        "budget_p95_mm_range": [float(min(budget_values)), float(max(budget_values))],
    }
    print(json.dumps(out))
    return out


VIEW_SETS = (
    ("ap", "lateral"),
    ("ap", "lateral", "oblique:45"),
    ("ap", "lateral", "oblique:45", "oblique:-45"),
    ("oblique:-30", "oblique:30"),
)
BUDGET_SCALES = (1.0, 0.9, 0.5)


def views() -> dict:
    """The default budget's 95 % value (and at 0.9 and 0.5 of it) on the benchmark's scene for
    sets of exactly aimed shots: what a third shot, or a better tracker, buys."""
    from benchmarks.independent_scene import PIXELS, build_scene
    from navigation.imaging.carm import CArm, projection, shot_at
    from navigation.imaging.fluoro_registration import FluoroShot
    from navigation.imaging.fluoro_uncertainty import TrackerBudget, shots_predicted_tre_mm

    scene = build_scene()
    centre = scene.targets_ct.mean(axis=0)
    out = {}
    for names in VIEW_SETS:
        shots = []
        for view in names:
            carm = CArm(pixels=PIXELS)
            P = projection(carm, scene.T_ref_ct @ shot_at(carm, view, centre).T_ct_carm)
            shots.append(FluoroShot(np.zeros((PIXELS, PIXELS)), P, carm))
        d = TrackerBudget()
        values = [
            shots_predicted_tre_mm(
                scene.T_ref_ct,
                scene.ct.hu,
                scene.ct.affine,
                shots,
                scene.targets_ct,
                25.0,
                TrackerBudget(f * d.sigma_mm, f * d.sigma_deg),
            )
            for f in BUDGET_SCALES
        ]
        out[" + ".join(names)] = values
        print(
            f"{' + '.join(names)}: "
            + ", ".join(
                f"{v:.3f} mm at {f:g} x the default budget"
                for v, f in zip(values, BUDGET_SCALES, strict=True)
            )
        )
    return out


def tails(limit_mm: float = 1.0) -> dict:
    """For each set of exactly aimed shots (``VIEW_SETS``) under the default budget: the share
    of registrations the model puts over ``limit_mm`` at the worst target (the same seeded
    draws as the product's prediction), its 95 %, 99 % and 99.9 % values, and the budget's
    scale at which the 99 % value is ``limit_mm`` (the values scale with the budget: the map
    is linear)."""
    from benchmarks.independent_scene import PIXELS, build_scene
    from navigation.imaging.carm import CArm, projection, shot_at
    from navigation.imaging.fluoro_registration import FluoroShot
    from navigation.imaging.fluoro_uncertainty import (
        DRAWS,
        TrackerBudget,
        bone_points_ct,
        target_sensitivity,
    )
    from robot.transforms import transform_points

    scene = build_scene()
    centre, T0, b = scene.targets_ct.mean(axis=0), scene.T_ref_ct, TrackerBudget()
    bone = transform_points(
        T0, bone_points_ct(scene.ct.hu, scene.ct.affine, scene.targets_ct, 25.0)
    )
    out = {}
    for names in VIEW_SETS:
        shots = []
        for view in names:
            c = CArm(pixels=PIXELS)
            P = projection(c, T0 @ shot_at(c, view, centre).T_ct_carm)
            shots.append(FluoroShot(np.zeros((PIXELS, PIXELS)), P, c))
        A = target_sensitivity(
            [s.carm.intrinsics() for s in shots],
            [s.T_ref_carm() for s in shots],
            [np.array([0.0, 0.0, s.carm.sid_mm]) for s in shots],
            bone,
            transform_points(T0, scene.targets_ct),
        )
        sigma = np.tile(
            np.r_[np.full(3, b.sigma_mm), np.full(3, np.radians(b.sigma_deg))], len(names)
        )
        e = np.random.default_rng(0).normal(size=(DRAWS * 25, 6 * len(names))) * sigma
        worst = np.linalg.norm((e @ A.T).reshape(len(e), -1, 3), axis=2).max(axis=1)
        q = {f"{100 * p:g}": float(np.quantile(worst, p)) for p in (0.95, 0.99, 0.999)}
        out[" + ".join(names)] = {
            "over_limit": float(np.mean(worst > limit_mm)),
            "quantiles_mm": q,
            "budget_scale_for_99_at_limit": limit_mm / q["99"],
        }
        print(f"{' + '.join(names)}: {json.dumps(out[' + '.join(names)])}")
    return out


if __name__ == "__main__":
    if sys.argv[1:2] == ["tails"]:
        tails(float(sys.argv[2]) if len(sys.argv) > 2 else 1.0)
    elif sys.argv[1:2] == ["views"]:
        views()
    else:
        check(sys.argv[1], int(sys.argv[2]))
