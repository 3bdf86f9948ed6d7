"""2D/3D registration benchmark (issue 22): the phantom's CT registered to AP and lateral shots
of known pose from starts 10 mm / 5 deg off, over seeded trials, beside paired-point fiducial
registration on the same trials."""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def _world():
    """The phantom L2-L4's CT (seed 1, noise seed 0), L3's planned entries and tips (N, 3, CT
    frame, mm) and the true T_ref_ct."""
    from navigation.planning.autoplan import plan_vertebra_full
    from phantoms.ct import phantom_ct
    from phantoms.spine import build_phantom
    from robot.transforms import invert_transform

    phantom = build_phantom(["L2", "L3", "L4"], 1)
    levels = [(r.name, r.outer, r.inner) for r in phantom.levels]
    plate = phantom.truth["base_plate"]["top_y_mm"]
    ct = phantom_ct(levels, phantom.fiducials, plate, np.random.default_rng(0))
    l3 = next(r for r in phantom.levels if r.name == "L3")
    plan = plan_vertebra_full(l3.outer, "L3").trajectories
    targets = np.array([p for t in plan for p in (t.entry_ct, t.tip_ct)])
    return phantom, ct, targets, invert_transform(phantom.T_ct_ref)


def _paired_tre(phantom, targets, T_ref_ct, rng) -> np.ndarray:
    """The same trial's paired-point registration: fiducials at FLE 0.25 mm (RMS) in the CT and
    with the pointer; its TRE (mm) at each target, or [nan] when refused (a row, not a crash)."""
    from common.errors import SpineNavError
    from navigation.registration.paired_points import register
    from navigation.tolerances import TOL
    from robot.transforms import transform_points

    fle = TOL.fle_mm / np.sqrt(3)
    fixed = {n: p + rng.normal(0, fle, 3) for n, p in phantom.fiducials.items()}
    moving = {
        n: transform_points(T_ref_ct, p[None])[0] + rng.normal(0, fle, 3)
        for n, p in phantom.fiducials.items()
    }
    try:  # stated as the two localisations' combined FLE
        paired = register(fixed, moving, TOL.fle_mm * np.sqrt(2.0))
    except SpineNavError:
        return np.array([np.nan])
    return np.linalg.norm(
        transform_points(paired.T_moving_fixed, targets) - transform_points(T_ref_ct, targets),
        axis=1,
    )


def _trial(phantom, ct, targets, T_ref_ct, trial: int) -> dict:
    """One seeded trial: shots, a start 10 mm / 5 deg off, the registration (a refusal carries
    what it refused) and its TRE at the targets, beside paired points."""
    from navigation.imaging.fluoro_registration import FluoroRegistrationError, register_fluoro
    from phantoms.fluoroscopy import coarse_start, registration_shots
    from robot.transforms import transform_points

    rng = np.random.default_rng([22, trial])
    shots = registration_shots(ct, targets, rng, T_ref_ct)
    start = coarse_start(T_ref_ct, rng)
    t0, c0 = time.perf_counter(), time.process_time()
    refused = False
    try:  # the product as a user runs it
        res = register_fluoro(ct.hu, ct.affine, shots, start, targets)
    except FluoroRegistrationError as e:
        res, refused = e.result, True
    T, sim = (start, float("nan")) if res is None else (res.T_ref_ct, res.similarity)
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    tre = np.linalg.norm(transform_points(T, targets) - transform_points(T_ref_ct, targets), axis=1)
    tre_pp = _paired_tre(phantom, targets, T_ref_ct, rng)
    return {
        "trial": trial,
        "tre_mm": float(tre.mean()),
        "tre_max_mm": float(tre.max()),
        "similarity": sim,
        "refused": refused,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "evaluations": None if res is None else res.evaluations,
        "paired_tre_mm": float(tre_pp.mean()),
    }


def _summary(rows: list[dict], trials: int) -> dict[str, float]:
    tre = np.array([r["tre_mm"] for r in rows])
    ok = tre <= 1.0
    accepted = ~np.array([r["refused"] for r in rows])
    return {
        "trials": trials,
        "success_rate": float(ok.mean()),
        "tre_mean_success_mm": float(tre[ok].mean()) if ok.any() else float("nan"),
        "tre_median_mm": float(np.median(tre)),
        "failures_detected": int(np.sum(~ok & ~accepted)),
        "failures": int(np.sum(~ok)),
        "false_refusals": int(np.sum(ok & ~accepted)),
        "seconds_median": float(np.median([r["seconds"] for r in rows])),
        "cpu_seconds_median": float(np.median([r["cpu_seconds"] for r in rows])),
        "paired_tre_mean_mm": float(np.nanmean([r["paired_tre_mm"] for r in rows])),
    }


def _table(m: dict[str, float], trials: int) -> None:
    from benchmarks.common import print_table

    print_table(
        f"2D/3D registration (issue 22): AP + lateral, {trials} trials from 10 mm / 5 deg off",
        [
            (
                "success (mean TRE at the L3 screws <= 1.0 mm)",
                f"{100 * m['success_rate']:.0f} %",
                "",
                ">= 95 %",
            ),
            (
                "TRE at the screws, successes: mean; all: median (mm)",
                f"{m['tre_mean_success_mm']:.3f}; {m['tre_median_mm']:.3f}",
                f"paired-point fiducials, FLE 0.25 mm: {m['paired_tre_mean_mm']:.3f}",
                "",
            ),
            (
                "failures refused; good ones refused",
                f"{m['failures_detected']} of {m['failures']}; {m['false_refusals']}",
                "",
                "all failures detected",
            ),
            (
                "time per registration, median: wall; CPU (s)",
                f"{m['seconds_median']:.1f}; {m['cpu_seconds_median']:.1f}",
                "",
                "<= 5 s",
            ),
        ],
    )


def run(trials: int = 50, out: str | None = None, first: int = 0) -> dict[str, float]:
    phantom, ct, targets, T_ref_ct = _world()
    rows = []
    for trial in range(first, trials):
        rows.append(_trial(phantom, ct, targets, T_ref_ct, trial))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    m = _summary(rows, trials)
    _table(m, trials)
    if out:
        with open(out, "w") as f:
            json.dump({"summary": m, "trials": rows}, f, indent=1)
    return m


if __name__ == "__main__":
    run(
        int(sys.argv[1]) if len(sys.argv) > 1 else 50,
        sys.argv[2] if len(sys.argv) > 2 else None,
        int(sys.argv[3]) if len(sys.argv) > 3 else 0,
    )
