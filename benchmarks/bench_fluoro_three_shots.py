"""2D/3D registration from three tracked shots (issue 35, item 4): the AP and the lateral of
:mod:`benchmarks.bench_fluoro_independent`'s trials (the same poses, tracking errors, images and
starts: each trial's seeds ``[35, GROUP, trial]`` draw them as there) and a third shot, an
``oblique:45`` (the AP turned 45 deg about the cranial axis; its pose, tracking error and aim
from its own seeds ``[35, GROUP, trial, 3]``). The tracked C-arm's error averages over the three
shots' directions: the product's predicted TRE (:mod:`navigation.imaging.fluoro_uncertainty`,
default budget ``TOL.carm_tracking_sigma_*``) is ~0.90 mm against ~1.04 mm for two.

    python -m benchmarks.bench_fluoro_three_shots run TRIALS GROUP [FIRST [MAX_TRE_MM]]

prints one JSON row per registration (both kinds of shot, as ``bench_fluoro_independent``'s,
plus ``shots`` and ``max_tre_mm``), registered with the predicted TRE's limit ``MAX_TRE_MM``
(default 1: the issue's 1 mm). The summary beside the two-shot rows of the same trials:

    python -m benchmarks.bench_fluoro_three_shots compare THREE.jsonl TWO.jsonl GROUP LIMIT_MM \\
        [OUT.json [PLOT.png]]

decides every row's acceptance at the predicted TRE's limit ``LIMIT_MM`` (:func:`accepted_at`:
the images' acceptance, then the prediction's 95 % value against the limit, as
``register --fluoro --max-tre-mm LIMIT_MM`` decides), so rows registered at another limit are
compared at the same one. Success: accepted and TRE at L3's pedicles within 1 mm; a false
accept: accepted and over 1 mm.
"""

from __future__ import annotations

import itertools
import json
import sys
import time

import numpy as np

from benchmarks.bench_fluoro_independent import _trial, trial_inputs
from benchmarks.fluoro_independent_report import DISTANCE_BINS_MM

THIRD_VIEW = "oblique:45"
SHOTS = ("ap", "lateral", THIRD_VIEW)


def run(trials: int, group: int, first: int = 0, max_tre_mm: float = 1.0) -> list[dict]:
    """Trials ``first``.. of ``group``, three shots each, both kinds; rows printed (stderr)."""
    from benchmarks.independent_scene import build_scene

    scene = build_scene()
    rows = []
    for trial in range(first, first + trials):
        t0 = time.perf_counter()
        shots, start, mm, deg, start_err = trial_inputs(scene, group, trial, (THIRD_VIEW,))
        render_s = time.perf_counter() - t0
        for kind, kind_shots in shots.items():
            tre, accepted, sim, (seconds, cpu), seen = _trial(scene, kind_shots, start, max_tre_mm)
            row = {"trial": trial, "group": group, "kind": kind, "shots": list(SHOTS)}
            row |= {"max_tre_mm": max_tre_mm, "start_mm": mm, "start_deg": deg}
            row |= {"start_pedicle_mm": float(start_err), "tre_mm": tre, "accepted": accepted}
            row |= {"similarity": sim, "seconds": seconds, "cpu_seconds": cpu}
            row |= {"render_seconds_all_kinds": render_s, **seen}
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def accepted_at(row: dict, limit_mm: float) -> bool:
    """The acceptance ``register --fluoro --max-tre-mm limit_mm`` gives a recorded row: the
    images accepted (``image_accepted``) and the predicted TRE's 95 % value within the limit
    (:func:`navigation.imaging.fluoro_uncertainty.predicted_tre_refusal`'s test)."""
    from navigation.imaging.fluoro_uncertainty import TrackerBudget, predicted_tre_refusal

    if not row.get("image_accepted"):
        return False
    return not predicted_tre_refusal(row["predicted_tre_mm"], TrackerBudget(), limit_mm)


def summary_of(rows: list[dict], limit_mm: float) -> dict:
    """Per kind, at the limit: success, TRE of the accepted (mean, p95, max), false accepts,
    refusals (by the images; by the predicted TRE), predicted against realised TRE, time, and
    success by start distance (``DISTANCE_BINS_MM``) and to 15 mm."""
    out = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        rs = [r for r in rows if r["kind"] == kind]
        tre = np.array([r["tre_mm"] for r in rs])
        seen = np.array([bool(r.get("image_accepted")) for r in rs])
        acc = np.array([accepted_at(r, limit_mm) for r in rs])
        ok, dist = acc & (tre <= 1.0), np.array([r["start_mm"] for r in rs])
        pred = np.array([r.get("predicted_tre_mm") or np.nan for r in rs], dtype=float)
        bins = {}
        for a, b in itertools.pairwise(DISTANCE_BINS_MM):
            sel = (dist >= a) & (dist < b)
            bins[f"{a:g}-{b:g}"] = [int(ok[sel].sum()), int(sel.sum())]
        t = tre[acc]
        to15 = dist < 15.0
        out[kind] = {
            "trials": len(rs),
            "success": [int(ok.sum()), len(rs)],
            "success_to_15mm": [int((ok & to15).sum()), int(to15.sum())],
            "false_accepts": int((acc & (tre > 1.0)).sum()),
            "false_accepts_to_15mm": int((acc & (tre > 1.0) & to15).sum()),
            "tre_accepted_mean_p95_max_mm": _stats(t),
            "refused_by_images": int((~seen).sum()),
            "refused_by_predicted_tre": int((seen & ~acc).sum()),
            "refused_by_predicted_tre_within_1mm": int((seen & ~acc & (tre <= 1.0)).sum()),
            "image_success_to_15mm": [int((seen & (tre <= 1.0) & to15).sum()), int(to15.sum())],
            "image_false_accepts": int((seen & (tre > 1.0)).sum()),
            "image_tre_mean_p95_max_mm": _stats(tre[seen]),
            "predicted_tre_min_max_mm": _range(pred[seen]),
            "realised_over_predicted": int((seen & (tre > pred)).sum()),
            "realised_vs_predicted_correlation": _correlation(pred[seen], tre[seen]),
            "cpu_seconds_median_p90": _median_p90([r.get("cpu_seconds", np.nan) for r in rs]),
            "wall_seconds_median_p90": _median_p90([r["seconds"] for r in rs]),
            "success_by_start_mm": bins,
        }
    return out


def _stats(t: np.ndarray) -> list[float] | None:
    return [float(t.mean()), float(np.percentile(t, 95)), float(t.max())] if t.size else None


def _range(t: np.ndarray) -> list[float] | None:
    return [float(t.min()), float(t.max())] if t.size else None


def _median_p90(v) -> list[float]:
    return [float(np.median(v)), float(np.percentile(v, 90))]


def _correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    return float(np.corrcoef(a, b)[0, 1]) if a.size > 2 else None


def read_rows(path: str) -> list[dict]:
    """A run's rows (its stderr: one JSON row per line), only trials with both kinds."""
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.startswith("{")]
    kinds = {r["kind"] for r in rows}
    done = set.intersection(*({r["trial"] for r in rows if r["kind"] == k} for k in kinds))
    return [r for r in rows if r["trial"] in done]


def compare(three: str, two: str, group: int, limit_mm: float, out=None, plot=None) -> dict:
    """Three-shot rows beside the two-shot rows of the same trials, both decided at
    ``limit_mm``: the table (printed), the summary (``out``) and the capture plot (``plot``)."""
    rows3 = read_rows(three)
    trials = {r["trial"] for r in rows3}
    rows2 = [r for r in read_rows(two) if r["trial"] in trials]
    summary = {"three shots": summary_of(rows3, limit_mm), "two shots": summary_of(rows2, limit_mm)}
    _report(summary, len(trials), group, limit_mm)
    if out:
        with open(out, "w") as f:
            json.dump({"group": group, "limit_mm": limit_mm, "summary": summary}, f, indent=1)
    if plot:
        note = f"{len(trials)} trials, seeds [35, {group}, k]"
        plot_capture({"three shots": rows3, "two shots": rows2}, limit_mm, plot, note)
    return summary


def _report(summary: dict, trials: int, group: int, limit_mm: float) -> None:
    from benchmarks.common import print_table

    lines = []
    for setup, kinds in summary.items():
        for kind, s in kinds.items():
            lines += [(f"{setup}, {kind}: {c[0]}", *c[1:], t) for c, t in _cells(s)]
    print_table(
        f"2D/3D registration, three shots beside two (issue 35): {trials} trials, seeds "
        f"[35, {group}, k], accepted at --max-tre-mm {limit_mm:g}",
        lines,
    )


def _cells(s: dict) -> list[tuple]:
    """One set-up's and kind's rows of the table: ((measure, to 15 mm / first, all / second),
    target)."""

    def f3(v):
        return "-" if v is None else "; ".join(f"{x:.2f}" for x in v)

    (k, n), (k15, n15) = s["success"], s["success_to_15mm"]
    r = s["realised_vs_predicted_correlation"]
    bins = ", ".join(f"{b}: {a}/{m}" for b, (a, m) in s["success_by_start_mm"].items())
    return [
        (("success: to 15 mm; all", f"{k15} of {n15}", f"{k} of {n}"), ">= 95 %"),
        (("false accepts: to 15 mm; all", s["false_accepts_to_15mm"], s["false_accepts"]), "0"),
        (("TRE accepted: mean; p95; max (mm)", f3(s["tre_accepted_mean_p95_max_mm"]), ""), ""),
        (
            (
                "refused: by the images; by the predicted TRE (of them <= 1 mm)",
                s["refused_by_images"],
                f"{s['refused_by_predicted_tre']} ({s['refused_by_predicted_tre_within_1mm']})",
            ),
            "",
        ),
        (
            (
                "predicted TRE min; max (mm); realised over it; correlation",
                f3(s["predicted_tre_min_max_mm"]),
                f"{s['realised_over_predicted']}; {'-' if r is None else f'{r:.2f}'}",
            ),
            "",
        ),
        (
            (
                "CPU; wall s: median; p90",
                f3(s["cpu_seconds_median_p90"]),
                f3(s["wall_seconds_median_p90"]),
            ),
            "<= 5 s",
        ),
        (("success by start (mm)", bins, ""), ""),
    ]


def plot_capture(rows_by_setup: dict, limit_mm: float, path: str, note: str) -> None:
    """Success rate (accepted, TRE <= 1 mm) against start distance (PNG): each set-up and kind
    of shot accepted at ``limit_mm``; beside them, the two shots at the product's default limit
    ``TOL.max_tre_mm`` (what a user who does not ask for 1 mm gets)."""
    import matplotlib

    from navigation.tolerances import TOL

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    edges = np.array(DISTANCE_BINS_MM)
    mids = 0.5 * (edges[1:] + edges[:-1])
    curves = [
        ("three shots", "independent", limit_mm, "o-"),
        ("three shots", "product DRR", limit_mm, "s--"),
        ("two shots", "independent", limit_mm, "v:"),
        ("two shots", "product DRR", limit_mm, "^:"),
        ("two shots", "independent", TOL.max_tre_mm, "o-."),
        ("two shots", "product DRR", TOL.max_tre_mm, "s-."),
    ]
    for k, (setup, kind, limit, style) in enumerate(curves):
        rs = [r for r in rows_by_setup[setup] if r["kind"] == kind]
        dist = np.array([r["start_mm"] for r in rs])
        ok = np.array([accepted_at(r, limit) and r["tre_mm"] <= 1.0 for r in rs])
        rate, counts = [], []
        for a, b in itertools.pairwise(edges):
            sel = (dist >= a) & (dist < b)
            rate.append(100.0 * ok[sel].mean() if sel.any() else np.nan)
            counts.append(int(sel.sum()))
        label = f"{setup}, {kind}, --max-tre-mm {limit:g}"
        x_k = mids + 0.2 * (k - 2.5)  # side by side: the curves often coincide
        ax.plot(x_k, rate, style, label=label, alpha=1.0 if setup[0] == "t" else 0.55)
        if setup == "three shots" and kind == "independent":
            for x, y, n in zip(x_k, rate, counts, strict=True):
                ax.annotate(f"n={n}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.axhline(95.0, color="grey", lw=0.8, ls="-.")
    ax.set_xlabel("start's translation off the truth (mm; rotation uniform 0-10 deg)")
    ax.set_ylabel("success: accepted, TRE at the pedicles <= 1 mm (%)")
    ax.set_ylim(-5, 105)
    ax.set_xticks(edges)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="lower left")
    ax.set_title(f"2D/3D capture: AP + lateral + oblique:45 vs AP + lateral ({note})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    a = sys.argv[1:]
    if a and a[0] == "run":  # run TRIALS GROUP [FIRST [MAX_TRE_MM]]
        run(
            int(a[1]), int(a[2]), int(a[3]) if len(a) > 3 else 0, float(a[4]) if len(a) > 4 else 1.0
        )
    elif a and a[0] == "compare":  # compare THREE TWO GROUP LIMIT [OUT [PNG]]
        compare(a[1], a[2], int(a[3]), float(a[4]), *(a[5:7]))
    else:
        sys.exit(__doc__)
