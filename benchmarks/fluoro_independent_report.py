"""The summary, table and capture-range picture of :mod:`benchmarks.bench_fluoro_independent`'s
rows (one per trial and kind of shot: ``independent``, ``product DRR``)."""

from __future__ import annotations

import itertools

import numpy as np

DISTANCE_BINS_MM = (0.0, 5.0, 10.0, 15.0, 20.0)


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


def _fmt(s: dict, key: str) -> str:
    v = s[key]
    return "-" if v is None else f"{v:.2f}"


def _summary_rows(ind: dict, own: dict) -> list[tuple]:
    """The table's lines of the two kinds' summaries (independent, product DRR) before the
    start-distance bands."""
    return _final_rows(ind, own) + _image_and_time_rows(ind, own)


def _final_rows(ind: dict, own: dict) -> list[tuple]:
    """The final acceptance's lines: success, TRE when accepted, false accepts and refusals."""
    return [
        (
            "success (accepted, TRE <= 1 mm)",
            f"{100 * ind['success_rate']:.0f} %",
            f"product DRR: {100 * own['success_rate']:.0f} %",
            ">= 95 % to 15 mm",
        ),
        (
            "TRE at L3's pedicles, accepted: mean; p95; max (mm)",
            "; ".join(
                _fmt(ind, k)
                for k in ("tre_accepted_mean_mm", "tre_accepted_p95_mm", "tre_accepted_max_mm")
            ),
            "product DRR: "
            + "; ".join(
                _fmt(own, k)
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
    ]


def _image_and_time_rows(ind: dict, own: dict) -> list[tuple]:
    """The images' acceptance alone, the success to 15 mm, grid starts and the time."""
    return [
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


def report(summary: dict, trials: int, group: int) -> None:
    """The table of :func:`summarise`'s summary: each figure, the independent shots beside the
    product DRR's, then the success by start distance."""
    from benchmarks.bench_fluoro_independent import MAX_START_DEG, MAX_START_MM
    from benchmarks.common import print_table

    ind, own = summary["independent"], summary["product DRR"]
    rows = _summary_rows(ind, own)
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
