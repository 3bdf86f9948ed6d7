"""The demo's report (``report.md``) and its printed summary."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.files import write_text
from phantoms.error_sources import ErrorSources


def _table(rows: list[dict]) -> list[str]:
    lines = [
        "| screw | size | entry mm | tip mm | angle deg | tracked before / after mm | "
        "margin mm, planned / achieved | grade |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["status"] != "placed":
            lines.append(
                f"| {r['trajectory']} | - | - | - | - | - | - | {r['status']}: {r['reason']} |"
            )
            continue
        lines.append(
            f"| {r['trajectory']} | {r['screw']} | {r['entry_error_mm']:.2f} | "
            f"{r['tip_error_mm']:.2f} | {r['angle_error_deg']:.2f} | "
            f"{r['tracked_entry_error_before_mm']:.2f} / "
            f"{r['tracked_entry_error_after_mm']:.2f} | {r['planned_margin_mm']:.2f} / "
            f"{r['margin_mm']:.2f} | {_grade(r)} |"
        )
    return lines


def _grade(row: dict) -> str:
    """The grade, saying why when a grade-A screw keeps less than the required margin: the grade
    counts breaches (none), the margin is the plan's requirement, and the difference is the
    placement's error."""
    required = row["required_margin_mm"]
    if row["grade"] == "A" and row["margin_mm"] < required:
        return (
            f"A (no breach; {row['margin_mm']:.2f} mm from the cortex, under the required "
            f"{required:.1f} mm: the placement's error, planned {row['planned_margin_mm']:.2f})"
        )
    return row["grade"]


def write_report(
    out: Path, robot_info, cal, reg, rows, seconds, sections=(), live=None, postop=None, preop=None
) -> None:
    """The demo's ``report.md``: the robot, the calibration, the registration, the error
    sources, the screws, then the C-arm stages, the live session and the sections."""
    placed = [r for r in rows if r["status"] == "placed"]
    lines = _head_lines(robot_info, cal, reg, seconds)
    lines += _table(rows)
    if placed:
        lines += [
            "",
            f"Grade A: {sum(r['grade'] == 'A' for r in placed)}/{len(placed)}; "
            f"mean tip error {np.mean([r['tip_error_mm'] for r in placed]):.3f} mm.",
            "",
        ]
    lines += ["3D review: [review.html](review.html) (open offline in a browser).", ""]
    if preop:
        lines += _preop_lines(preop)
    if postop:
        lines += _postop_lines(postop)
    if live:
        lines += _live_lines(live)
    if sections:
        lines += [
            "## Sections through each screw",
            "",
            "Axial and sagittal sections through the planned axis on the true cortex: the plan "
            "(blue, the required margin dashed) and the screw as placed (green outline).",
            "",
        ]
        for a, b in zip(sections[::2], sections[1::2], strict=True):
            lines.append(f"![{a.stem}](sections/{a.name}) ![{b.stem}](sections/{b.name})")
        lines.append("")
    write_text(out / "report.md", "\n".join(lines) + "\n")


def _head_lines(robot_info: dict, cal: dict, reg, seconds: float) -> list[str]:
    """The report's sections before the screws' table."""
    return [
        "# spine-nav demo",
        "",
        f"Run time {seconds:.1f} s.",
        "",
        "## Robot",
        "",
        f"FK(IK) round trip on {robot_info['poses']} workspace poses: max error "
        f"{robot_info['round_trip_max_mm']:.2e} mm. A 35 deg trajectory is refused: "
        f"{robot_info['refused_35deg']}.",
        "",
        "## Calibration",
        "",
        f"{cal['poses']} observability-optimal poses, rank {cal['rank']} of "
        f"{cal['parameters']}, model {cal['model']}. Held-out tool-tip error RMS "
        f"{cal['tip_before_mm']:.3f} -> "
        f"{cal['tip_after_mm']:.4f} mm (noise floor {cal['noise_floor_mm']:.4f} mm), "
        f"orientation {cal['deg_before']:.3f} -> {cal['deg_after']:.4f} deg. Details: "
        "[calibration/report.md](calibration/report.md).",
        "",
        "ISO 9283 on the simulated bench (5 poses on a 20 mm cube, 30 cycles; tool point; "
        "AP pose accuracy, RP pose repeatability, mm):",
        "",
        "| model | AP P1..P5 | RP P1..P5 |",
        "|---|---|---|",
        *[
            f"| {name} | {' / '.join(f'{v:.4f}' for v in r['AP_mm'])} | "
            f"{' / '.join(f'{v:.4f}' for v in r['RP_mm'])} |"
            for name, r in cal["iso9283"].items()
        ],
        "",
        "## Registration",
        "",
        f"FRE {reg.fre_mm:.3f} mm over {len(reg.names)} fiducials; predicted TRE at the "
        f"screw tips up to {max(reg.targets.values()):.3f} mm.",
        "",
        "## Simulated error sources",
        "",
        "| source | value | from |",
        "|---|---|---|",
        *[f"| `{n}` | {v} | {src} |" for n, v, src in ErrorSources().table()],
        "",
        "The tools were calibrated through the simulated tracker (pointer pivot, then the "
        "pointer slid down the tube): `tool.json`.",
        "",
        "## Screws (calibrated robot, one tracked correction)",
        "",
    ]


def _preop_lines(preop: dict) -> list[str]:
    """The report's pre-operative C-arm section (``preop/``: calibration, shots, 2D/3D)."""
    if preop["fluoro_status"] == "registered":
        fluoro = (
            f"2D/3D registration (`preop/registration.json`): gradient correlation "
            f"{preop['similarity']:.3f}, error at {preop['level']}'s planned screws "
            f"{preop['fluoro_tre_mm']:.2f} mm (largest; the truth is the simulator's)"
        )
    else:
        fluoro = f"2D/3D registration refused: {preop['refusal']}"
    return [
        "## Pre-operative C-arm (2D/3D registration)",
        "",
        "The tracked C-arm calibrated on three shots of its bead phantom "
        f"(`preop/carm_calibration.json`: reprojection RMS {preop['calibration_rms_px']:.3f} px, "
        f"SID {preop['sid_mm']:.1f} mm); an AP and a lateral of the patient before any screw "
        "(`preop/ap.png`, `preop/lateral.png`: P from the calibration and the tracked poses), "
        "registered from the fiducial registration. The commands, as run: `preop/log.txt`.",
        "",
        f"- fiducial registration: error at {preop['level']}'s planned screws "
        f"{preop['fiducial_tre_mm']:.2f} mm (largest)",
        f"- {fluoro}",
        "",
    ]


def _postop_lines(postop: dict) -> list[str]:
    """The report's post-operative section (``postop/``: the CT, the shots, the check)."""
    from navigation.tolerances import TOL

    measured = [r for r in postop["rows"] if r["status"] == "measured"]
    lines = [
        "## Post-operative check (C-arm)",
        "",
        "As the seed's pig experiment ended: AP and lateral shots of the placed screws from a "
        "tracked C-arm (`postop/ap.png`, `postop/lateral.png`, carm-shot/1 in ref) of the "
        "phantom's CT (`postop/ct.nii.gz`), each screw measured on them by `spine-nav postop` "
        "(the shots less the CT's DRR, each screw's shadows fitted; brought into the CT by this "
        "registration) and compared with its plan: `postop/postop.json`. On plan: entry within "
        f"{TOL.postop_entry_mm:g} mm and axis within {TOL.postop_angle_deg:g} deg. The "
        "measurement's own error is against where the demo knows each screw went.",
        "",
        "| screw | measured: entry / tip from plan (mm), axis (deg) | on plan | measurement error: "
        "head / tip (mm), axis (deg) |",
        "|---|---|---|---|",
    ]
    for r in postop["rows"]:
        if r["status"] != "measured":
            lines.append(f"| {r['name']} | {r['status']} | | |")
            continue
        lines.append(
            f"| {r['name']} | {r['entry_deviation_mm']:.2f} / {r['tip_deviation_mm']:.2f}, "
            f"{r['angle_deg']:.2f} | {'yes' if r['on_plan'] else '**no**'} | "
            f"{r['head_error_mm']:.2f} / {r['tip_error_mm']:.2f}, {r['axis_error_deg']:.2f} |"
        )
    if measured:
        worst = max(max(r["head_error_mm"], r["tip_error_mm"]) for r in measured)
        lines += [
            "",
            f"{sum(r['on_plan'] for r in measured)}/{len(measured)} measured screws on plan; "
            f"the measurement within {worst:.2f} mm of the truth at every end.",
        ]
    lines += [
        "",
        *(f"![{p.stem}](postop/{p.name})" for p in postop["previews"]),
        "",
    ]
    return lines


def _live_lines(live: dict) -> list[str]:
    """The report's live-session section (``live/``: status and events logs, summary)."""
    states = ", ".join(f"{k} {v}" for k, v in sorted(live["statuses_by_state"].items()))
    lat = live["latency_ms"]
    return [
        "## Live navigation (OpenIGTLink)",
        "",
        f"`spine-nav tracker-sim` streamed this world at 60 Hz and `spine-nav navigate` followed "
        f"it for {live['end_s']:.1f} s: {live['frames']} tracker frames, statuses {states}; "
        f"{live['corrections']} robot correction(s) computed within the limits; latency from a "
        f"frame's arrival to its status sent p50 {lat['p50']} ms, p99 {lat['p99']} ms. Logs: "
        "[live/status.jsonl](live/status.jsonl), [live/events.jsonl](live/events.jsonl).",
        "",
        "![the tube's deviation from the plan, live](live/trace.png)",
        "",
    ]


def summary_text(
    robot_info, cal, reg, rows, out: Path, seconds: float, postop=None, preop=None
) -> str:
    placed = [r for r in rows if r["status"] == "placed"]
    lines = [
        f"robot: FK(IK) round trip max {robot_info['round_trip_max_mm']:.1e} mm over "
        f"{robot_info['poses']} poses; 35 deg trajectory refused "
        f"({robot_info['refused_35deg']})",
        f"calibration: held-out tool-tip error {cal['tip_before_mm']:.3f} -> "
        f"{cal['tip_after_mm']:.4f} mm (noise floor {cal['noise_floor_mm']:.4f}), rank "
        f"{cal['rank']} of {cal['parameters']}",
        f"registration: FRE {reg.fre_mm:.3f} mm, predicted TRE <= "
        f"{max(reg.targets.values()):.3f} mm",
        f"{'screw':<10} {'size':<14} {'entry mm':>8} {'tip mm':>7} {'angle':>6} "
        f"{'margin':>7} grade",
    ]
    for r in rows:
        if r["status"] != "placed":
            lines.append(f"{r['trajectory']:<10} {r['status']}: {r['reason']}")
            continue
        lines.append(
            f"{r['trajectory']:<10} {r['screw']:<14} {r['entry_error_mm']:>8.3f} "
            f"{r['tip_error_mm']:>7.3f} {r['angle_error_deg']:>6.2f} {r['margin_mm']:>7.2f} "
            f"{r['grade']}"
        )
    if preop:
        fluoro = (
            f"{preop['fluoro_tre_mm']:.2f} mm"
            if preop["fluoro_status"] == "registered"
            else "refused"
        )
        lines.append(
            f"pre-operative C-arm: calibrated (RMS {preop['calibration_rms_px']:.3f} px); "
            f"at {preop['level']}'s screws 2D/3D {fluoro}, fiducials "
            f"{preop['fiducial_tre_mm']:.2f} mm"
        )
    if postop:
        measured = [r for r in postop["rows"] if r["status"] == "measured"]
        worst = max((max(r["head_error_mm"], r["tip_error_mm"]) for r in measured), default=0.0)
        lines.append(
            f"post-operative C-arm check: {len(measured)} screws measured on AP + lateral, "
            f"{sum(r['on_plan'] for r in measured)} on plan; measured within {worst:.2f} mm of "
            "the truth"
        )
    lines.append(
        f"{len(placed)}/{len(rows)} screws placed, grade A "
        f"{sum(r['grade'] == 'A' for r in placed)}/{len(placed)}; wrote {out}/report.md, "
        f"screws.csv, plan.json, plan.mrk.json, review.html in {seconds:.1f} s"
    )
    return "\n".join(lines)
