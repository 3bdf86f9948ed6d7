"""The accuracy study's report: Markdown and HTML tables beside the clinical figures, plots."""

from __future__ import annotations

import html
from collections import Counter
from pathlib import Path

import numpy as np

from common.files import atomic_write, write_text
from phantoms.error_sources import ErrorSources
from workflow.study.results import ARMS, STATUSES, ScrewResult

CLINICAL = (
    "Clinical reference (docs/design.md section 8): robot-assisted placement 94-98 % grade A+B "
    "(meta-analysis of 25,054 screws); TiRobot RCT 95.3 % grade A, deviation "
    "1.5 +/- 0.8 mm."
)


def _savefig(fig, path: Path) -> None:
    atomic_write(path, lambda f: fig.savefig(f, format="png"), binary=True)


def plots(results: list[ScrewResult], folder: Path) -> list[str]:
    """Error distributions per arm; tip error against level and against tilt."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    placed = [r for r in results if r.status == "placed"]
    names = []
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), dpi=100)
    for ax, (key, label) in zip(
        axes,
        (
            ("entry_error_mm", "entry error (mm)"),
            ("tip_error_mm", "tip error (mm)"),
            ("angle_error_deg", "angular error (deg)"),
        ),
        strict=True,
    ):
        data = [[getattr(r, key) for r in placed if r.arm == arm] for arm in ARMS]
        ax.boxplot(data, tick_labels=list(ARMS), showfliers=True)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle("Error distributions per arm")
    fig.tight_layout()
    _savefig(fig, folder / "errors_by_arm.png")
    plt.close(fig)
    names.append("errors_by_arm.png")
    levels = sorted({r.level for r in placed})
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.6), dpi=100)
    for arm, color in zip(ARMS, ("tab:red", "tab:blue", "tab:green"), strict=True):
        rows = [r for r in placed if r.arm == arm]
        means = [
            np.mean([r.tip_error_mm for r in rows if r.level == lv] or [np.nan]) for lv in levels
        ]
        axes[0].plot(levels, means, "o-", color=color, label=arm)
        axes[1].scatter(
            [r.tilt_deg for r in rows],
            [r.tip_error_mm for r in rows],
            s=8,
            color=color,
            alpha=0.5,
            label=arm,
        )
    axes[0].set_ylabel("mean tip error (mm)")
    axes[0].set_xlabel("level")
    axes[1].set_xlabel("robot tilt from home (deg)")
    axes[1].set_ylabel("tip error (mm)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    _savefig(fig, folder / "errors_by_level_and_tilt.png")
    plt.close(fig)
    names.append("errors_by_level_and_tilt.png")
    return names


def table_rows(summary: dict) -> list[list[str]]:
    rows = []
    for arm in ARMS:
        s = summary[arm]
        cells = [arm, str(s["screws"]), str(s["refused"])]
        for key in ("entry_error_mm", "tip_error_mm", "angle_error_deg"):
            v = s[key]
            cells.append(
                f"{v['mean']:.2f} +/- {v['sd']:.2f} (p95 {v['p95']:.2f}, max {v['max']:.2f})"
                if v
                else "-"
            )
        cells += [
            f"{100 * s[k]:.1f} %" if np.isfinite(s[k]) else "-" for k in ("grade_a", "grade_ab")
        ]
        rows.append(cells)
    return rows


STATUS_HEADER = ["arm", *STATUSES]
RARE_HEADER = [
    "arm",
    "breaches / placed",
    "breach rate",
    "Wilson 95 % interval",
    "placements for the stated precision",
]


def status_rows(summary: dict) -> list[list[str]]:
    return [[arm, *(str(summary[arm]["status"][k]) for k in STATUSES)] for arm in ARMS]


def reason_rows(results: list[ScrewResult]) -> list[list[str]]:
    """Why screws were not placed: each reason once, with its count (most frequent first)."""
    counts = Counter((r.status, r.reason) for r in results if r.status != "placed")
    return [[st, reason, str(n)] for (st, reason), n in counts.most_common(12)]


def rare_rows(summary: dict) -> list[list[str]]:
    rows = []
    for arm in ARMS:
        b = summary[arm]["breach"]
        if not b["placed"]:
            rows.append([arm, "0 / 0", "-", "-", "-"])
            continue
        rows.append(
            [
                arm,
                f"{b['breaches']} / {b['placed']}",
                f"{100 * b['rate']:.2f} %",
                f"{100 * b['wilson_low']:.2f} - {100 * b['wilson_high']:.2f} %",
                f"{b['placements_needed']:,} ({b['precision']})",
            ]
        )
    return rows


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *["| " + " | ".join(c.replace("|", "/") for c in r) + " |" for r in rows],
    ]


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    cells = "".join("<th>" + html.escape(h) + "</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><tr>{cells}</tr>{body}</table>"


HEADER = [
    "arm",
    "screws",
    "refused",
    "entry error mm: mean +/- SD (p95, max)",
    "tip error mm",
    "angle error deg",
    "grade A",
    "grade A+B",
]


_REGISTRATION_NAMES = {
    "fiducial": "by paired fiducials touched with the tracked pointer",
    "2d3d": "by 2D/3D registration of its CT to tracked AP and lateral C-arm shots",
}


def write_report(
    folder: str | Path, results: list[ScrewResult], summary: dict, meta: dict
) -> tuple[Path, Path]:
    """``report.md`` and ``report.html`` with the table, the clinical figures and the plots."""
    folder = Path(folder)
    images = plots(results, folder)
    rows = table_rows(summary)
    md = [
        "# Phantom accuracy study",
        "",
        f"{meta['trials']} trials, {meta['placements']} screw placements "
        f"({meta['seconds']:.1f} s on this machine, {meta['date']}); seed {meta['seed']}; "
        f"phantoms {meta['phantoms']}; planned with a {meta.get('planning_margin_mm', 1.0):g} "
        "mm margin to the cortex (grade A is graded on the true cortex); the patient registered "
        + _REGISTRATION_NAMES[meta.get("registration", "fiducial")]
        + ".",
        "",
        "Error sources (one `ErrorSources`, `phantoms/error_sources.py`):",
        "",
        "| source | value | from |",
        "|---|---|---|",
        *[f"| `{n}` | {v} | {src} |" for n, v, src in ErrorSources().table()],
        "",
        *_md_table(HEADER, rows),
        "",
        CLINICAL,
        "",
        "Arms: `nominal` guided with the uncalibrated model, `calibrated` "
        "with the calibrated model, `corrected` with one tracked correction step. Errors "
        "are against the plan; breach and grade against the phantom's true cortex.",
        "",
        "## Every screw, placed or not",
        "",
        *_md_table(STATUS_HEADER, status_rows(summary)),
        "",
    ]
    reasons = reason_rows(results)
    if reasons:
        md += [*_md_table(["status", "reason", "screws"], reasons), ""]
    md += [
        "## Rare events: breach probability",
        "",
        "A breach is any grade past A (the screw's surface beyond the cortex past its "
        "full-entry station). Wilson score intervals; the last column is the placements "
        "(screws per arm) a study needs for the stated precision at the observed rate.",
        "",
        *_md_table(RARE_HEADER, rare_rows(summary)),
        "",
    ]
    md += [f"![{name}]({name})" for name in images]
    md_path = write_text(folder / "report.md", "\n".join(md) + "\n")
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>spine-nav accuracy study"
        f"</title><style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}"
        f"td,th{{border:1px solid #ccc;padding:4px 8px}}table{{border-collapse:collapse}}"
        f"</style></head><body><h1>Phantom accuracy study</h1><p>{html.escape(md[2])}</p>"
        f"{_html_table(HEADER, rows)}<p>{html.escape(CLINICAL)}</p>"
        f"<h2>Every screw, placed or not</h2>{_html_table(STATUS_HEADER, status_rows(summary))}"
        + (_html_table(["status", "reason", "screws"], reasons) if reasons else "")
        + f"<h2>Rare events: breach probability</h2>{_html_table(RARE_HEADER, rare_rows(summary))}"
        + "".join(f"<p><img src='{n}' width='100%'></p>" for n in images)
        + "</body></html>"
    )
    return md_path, write_text(folder / "report.html", page)
