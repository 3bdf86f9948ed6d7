"""The 2D/3D registration's peer (issue 35, item 5): ITK's two-projection registration
(``itk-twoprojectionregistration``: J. Wu, "ITK-based implementation of two-projection 2D/3D
registration method with an application in patient setup for external beam radiotherapy",
Insight Journal 2010, http://hdl.handle.net/10380/3245) on the very AP and lateral shots, CT,
starts and truth of :mod:`benchmarks.bench_fluoro_independent` (its ``independent`` shots: the
seeds ``[35, GROUP, trial]``, group 1 the reported trials), set up as the module's example
``TwoProjection2D3DRegistration`` does (Euler3DTransform about the isocentre, a Siddon-Jacobs
ray-cast interpolator per shot, normalized correlation with the mean subtracted, Powell with
the example's settings): nothing here is tuned.

ITK's model of the product's geometry: :mod:`benchmarks.itk_geometry`; ITK's wiring:
:mod:`benchmarks.itk_registration`.

What cannot be expressed: nothing of the geometry (each shot's ``P`` is taken whole); ITK has
no 3D region of interest (the product renders the CT about the targets) and no acceptance.
Per trial: TRE at L3's pedicles (the larger isthmus centre's error, as
``bench_fluoro_independent._trial``), wall and CPU s, Powell's stop, beside the product's row of
the same trial (``docs/measured/fluoro_independent_rows_s4-35.jsonl``; not re-run).

    nice python -m benchmarks.bench_itk_twoprojection TRIALS [GROUP [OUT [FIRST [PADS [WORKERS]]]]]
    python -m benchmarks.bench_itk_twoprojection rows OUT.jsonl [GROUP]
    python -m benchmarks.bench_itk_twoprojection check TRIAL [GROUP]
    python -m benchmarks.bench_itk_twoprojection truths TRIALS [GROUP [FIRST]]

``PADS``: ``whole`` (the whole images, the example's) and/or mm (ITK's metric on each shot's
region about the start's targets), comma-separated; ``WORKERS`` forked processes share a scene.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from benchmarks.common import usage_if_asked
from benchmarks.itk_geometry import (
    fixed_image,
    itk_geometry,
    itk_volume,
    load_itk,
    ray_lengths,
    target_region,
)
from benchmarks.itk_registration import itk_drr, metric_at, register_itk

PRODUCT_ROWS = "docs/measured/fluoro_independent_rows_s4-35.jsonl"


def pedicle_tre(scene, T_ref_ct: np.ndarray) -> float:
    """The larger of L3's two isthmus centres' errors (mm) at ``T_ref_ct``, as
    ``bench_fluoro_independent._trial`` measures it."""
    from robot.transforms import transform_points

    err = transform_points(T_ref_ct, scene.pedicles_ct) - transform_points(
        scene.T_ref_ct, scene.pedicles_ct
    )
    return float(np.linalg.norm(err, axis=1).max())


def trial_inputs(scene, group: int, trial: int):
    """A trial's independent shots and start, drawn as ``bench_fluoro_independent.run`` draws
    them (:func:`benchmarks.bench_fluoro_independent.trial_inputs`), and the start's
    distances (mm, deg)."""
    from benchmarks.bench_fluoro_independent import trial_inputs as drawn

    shots, start, mm, deg, _ = drawn(scene, group, trial)
    return shots["independent"], start, mm, deg


def product_rows(path: str = PRODUCT_ROWS) -> dict:
    """The product's committed rows of its independent shots, by trial."""
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.startswith("{")]
    return {r["trial"]: r for r in rows if r["kind"] == "independent"}


def run_trial(scene, volume, T_ct_W, group: int, trial: int, product: dict, pad_mm=None) -> dict:
    """ITK's registration of one trial beside the product's committed row: on the whole
    images (``pad_mm`` None, the example's), or on the region about the start's targets."""
    from robot.transforms import transform_points

    shots, start, mm, deg = trial_inputs(scene, group, trial)
    mine = product.get(trial)
    if mine is not None and abs(mine["start_mm"] - mm) > 1e-9:
        raise SystemExit(f"{PRODUCT_ROWS}: trial {trial}'s start_mm is not group {group}'s")
    geo = itk_geometry(shots, start, scene.targets_ct)
    fixed = [fixed_image(s.line_integrals, geo, i) for i, s in enumerate(shots)]
    regions = None
    if pad_mm is not None:
        targets_ref = transform_points(start, scene.targets_ct)
        regions = [target_region(s, geo, targets_ref, pad_mm) for s in shots]
    res = register_itk(volume, T_ct_W, fixed, geo, start, regions)
    row = {"trial": trial, "group": group, "region_pad_mm": pad_mm}
    row |= {"start_mm": mm, "start_deg": deg}
    row |= {
        "start_pedicle_mm": pedicle_tre(scene, start),
        "itk_tre_mm": pedicle_tre(scene, res["T_ref_ct"]),
    }
    row |= {k: res[k] for k in ("metric", "iterations", "stop", "seconds", "cpu_seconds")}
    row["itk_converged"] = converged(row)
    if mine is not None:
        row |= {"product_tre_mm": mine["tre_mm"], "product_accepted": mine["accepted"]}
        row |= {"product_seconds": mine["seconds"], "product_cpu_seconds": mine["cpu_seconds"]}
    return row


_FORKED: dict = {}  # what run()'s forked workers share (the scene, the volume)


def _forked_trial(job: tuple) -> dict:
    trial, pad_mm = job
    f = _FORKED
    return run_trial(f["scene"], f["volume"], f["T_ct_W"], f["group"], trial, f["product"], pad_mm)


def run(
    trials: int = 5,
    group: int = 1,
    out: str | None = None,
    first: int = 0,
    pads: tuple = (None,),
    workers: int = 1,
    rows: str = PRODUCT_ROWS,
):
    """ITK on trials ``first .. first + trials - 1`` of ``group``, for each of ``pads`` (None:
    the whole images; mm: the region about the targets), ``workers`` forked processes sharing
    one scene; each row to stderr as it ends (and appended to ``out``, JSON lines); the
    tables at the end."""
    import multiprocessing

    from benchmarks.independent_scene import build_scene
    from navigation.imaging.carm import attenuation

    load_itk()
    scene = build_scene()
    volume, T_ct_W = itk_volume(attenuation(scene.ct.hu), scene.ct.affine)
    _FORKED.update(scene=scene, volume=volume, T_ct_W=T_ct_W, group=group)
    _FORKED["product"] = product_rows(rows)
    jobs = [(t, p) for p in pads for t in range(first, first + trials)]
    done = []
    with multiprocessing.get_context("fork").Pool(workers) as pool:
        for row in pool.imap_unordered(_forked_trial, jobs):
            done.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
            if out:
                with open(out, "a") as f:
                    f.write(json.dumps(row) + "\n")
    for p in pads:
        report(
            sorted((r for r in done if r["region_pad_mm"] == p), key=lambda r: r["trial"]), group
        )
    return done


def check(trial: int = 0, group: int = 1) -> dict:
    """The mapping checked on a trial's scene: ITK's DRR at the true pose against the
    product's DRR of the same CT and recorded C-arm (correlation, median ratio), and each
    against the trial's independent shot; ITK's metric at the truth and at the start."""
    from benchmarks.independent_scene import build_scene
    from navigation.imaging.carm import Shot, attenuation, projection, render_drr
    from robot.transforms import invert_transform

    itk = load_itk()
    scene = build_scene()
    mu = attenuation(scene.ct.hu)
    volume, T_ct_W = itk_volume(mu, scene.ct.affine)
    shots, start, _, _ = trial_inputs(scene, group, trial)
    geo = itk_geometry(shots, start, scene.targets_ct)
    fixed = [fixed_image(s.line_integrals, geo, v) for v, s in enumerate(shots)]
    out = {"trial": trial, "D_mm": geo.D, "theta_deg": np.degrees(geo.theta).tolist()}
    for v, shot in enumerate(shots):
        T_ct_carm = invert_transform(scene.T_ref_ct) @ shot.T_ref_carm()
        drr = Shot(shot.carm, projection(shot.carm, T_ct_carm), T_ct_carm, "check")
        ours = render_drr(mu, scene.ct.affine, drr, pixels=geo.pixels) / ray_lengths(geo, v)
        theirs = itk_drr(volume, T_ct_W, geo, v, scene.T_ref_ct)
        seen = itk.array_from_image(fixed[v])[0]
        inside = ours > 1e-4
        out[f"view{v}"] = {
            "corr_itk_product_drr": float(np.corrcoef(ours.ravel(), theirs.ravel())[0, 1]),
            "median_ratio_itk_product": float(np.median(theirs[inside] / ours[inside])),
            "corr_itk_drr_shot": float(np.corrcoef(theirs.ravel(), seen.ravel())[0, 1]),
            "corr_product_drr_shot": float(np.corrcoef(ours.ravel(), seen.ravel())[0, 1]),
        }
    out["metric_truth"] = metric_at(volume, T_ct_W, fixed, geo, scene.T_ref_ct)
    out["metric_start"] = metric_at(volume, T_ct_W, fixed, geo, start)
    print(json.dumps(out, indent=1))
    return out


def truths(trials: int, group: int = 1, first: int = 0, pads: tuple = (None, 25.0)) -> list:
    """ITK's metric at each trial's truth and start (printed, JSON lines), for each of
    ``pads``: beside a run's row (its metric at the pose ITK found), whether the truth scores
    better than what ITK found."""
    from benchmarks.independent_scene import build_scene
    from navigation.imaging.carm import attenuation
    from robot.transforms import transform_points

    load_itk()
    scene = build_scene()
    volume, T_ct_W = itk_volume(attenuation(scene.ct.hu), scene.ct.affine)
    out = []
    for trial in range(first, first + trials):
        shots, start, _, _ = trial_inputs(scene, group, trial)
        geo = itk_geometry(shots, start, scene.targets_ct)
        fixed = [fixed_image(s.line_integrals, geo, v) for v, s in enumerate(shots)]
        for pad in pads:
            regions = None
            if pad is not None:
                targets_ref = transform_points(start, scene.targets_ct)
                regions = [target_region(s, geo, targets_ref, pad) for s in shots]
            row = {"trial": trial, "region_pad_mm": pad}
            row["metric_truth"] = metric_at(volume, T_ct_W, fixed, geo, scene.T_ref_ct, regions)
            row["metric_start"] = metric_at(volume, T_ct_W, fixed, geo, start, regions)
            out.append(row)
            print(json.dumps(row), flush=True)
    return out


def from_rows(path: str, group: int = 1) -> list[dict]:
    """The table of rows a run wrote (JSON lines: its ``out`` or its stderr)."""
    with open(path) as f:
        done = [json.loads(line) for line in f if line.startswith("{")]
    report(done, group)
    return done


def converged(row: dict) -> bool:
    """Powell stopped by its tolerances, not by the example's iteration cap."""
    return "Maximum number of iterations" not in row["stop"]


def _trial_line(r: dict) -> tuple[str, str, str, str]:
    """A trial's line of the table: its start, the product's row, ITK's."""
    ours = "-"
    if "product_tre_mm" in r:
        verdict = "accepted" if r["product_accepted"] else "refused"
        ours = f"{r['product_tre_mm']:.2f} mm {verdict}, {r['product_seconds']:.0f} s / "
        ours += f"{r['product_cpu_seconds']:.0f} s CPU"
    peer = f"ITK {r['itk_tre_mm']:.2f} mm, {r['seconds']:.0f} s / {r['cpu_seconds']:.0f} s CPU, "
    peer += f"{r['iterations']} it" + ("" if converged(r) else " (the iteration cap)")
    start = f"trial {r['trial']}: start {r['start_mm']:.1f} mm / {r['start_deg']:.1f} deg"
    return (f"{start} ({r['start_pedicle_mm']:.1f} mm at the pedicles)", ours, peer, "")


def report(rows: list[dict], group: int) -> None:
    """The table: each trial's line, then success, median TRE and time, product beside ITK."""
    from benchmarks.common import print_table

    table = [_trial_line(r) for r in rows]
    tre = np.array([r["itk_tre_mm"] for r in rows])
    mine = [r for r in rows if "product_tre_mm" in r]
    ptre = np.array([r["product_tre_mm"] for r in mine])
    ok = [r["product_accepted"] and r["product_tre_mm"] <= 1.0 for r in mine]
    table.append(
        (
            "success (product: accepted and TRE <= 1 mm; ITK, which refuses nothing: TRE <= 1 mm)",
            f"{sum(ok)} of {len(mine)}" if mine else "-",
            f"ITK {int(np.sum(tre <= 1.0))} of {len(rows)}",
            "",
        )
    )
    table.append(
        (
            "TRE at L3's pedicles, median (mm); time, median (s): wall; CPU",
            f"{np.median(ptre):.2f}; {np.median([r['product_seconds'] for r in mine]):.0f}; "
            f"{np.median([r['product_cpu_seconds'] for r in mine]):.0f}"
            if mine
            else "-",
            f"ITK {np.median(tre):.2f}; {np.median([r['seconds'] for r in rows]):.0f}; "
            f"{np.median([r['cpu_seconds'] for r in rows]):.0f}",
            "",
        )
    )
    print_table(
        f"ITK's two-projection registration beside the product's (issue 35): seeds "
        f"[35, {group}, k], the independent shots, "
        + (
            "the whole images"
            if rows[0].get("region_pad_mm") is None
            else "the region about the targets"
        ),
        table,
    )


if __name__ == "__main__":
    a = sys.argv[1:]
    usage_if_asked(a, __doc__)
    if a and a[0] == "check":  # check TRIAL [GROUP]
        check(int(a[1]) if len(a) > 1 else 0, int(a[2]) if len(a) > 2 else 1)
        sys.exit(0)
    if a and a[0] == "truths":  # truths TRIALS [GROUP [FIRST]]
        truths(int(a[1]), int(a[2]) if len(a) > 2 else 1, int(a[3]) if len(a) > 3 else 0)
        sys.exit(0)
    if a and a[0] == "rows":  # rows ROWS.jsonl [GROUP]
        from_rows(a[1], int(a[2]) if len(a) > 2 else 1)
        sys.exit(0)
    run(  # TRIALS [GROUP [OUT [FIRST [PADS [WORKERS]]]]]; PADS: whole,25 (comma-separated)
        int(a[0]) if a else 5,
        int(a[1]) if len(a) > 1 else 1,
        a[2] if len(a) > 2 else None,
        int(a[3]) if len(a) > 3 else 0,
        tuple(None if p == "whole" else float(p) for p in a[4].split(","))
        if len(a) > 4
        else (None,),
        int(a[5]) if len(a) > 5 else 1,
    )
