"""Calibration outputs: the ``calibration`` block of the robot file and the Markdown report."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np

from calibration.identifiability import all_parameter_names, identifiable_fraction
from calibration.pipeline import CalibrationOutcome, tool_point
from common.files import atomic_write, write_text


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(a) ** 2)))


def _stats(a: np.ndarray) -> dict[str, float]:
    return {"rms": _rms(a), "mean": float(np.mean(a)), "max": float(np.max(a))}


def _validation(outcome: CalibrationOutcome) -> dict:
    """k-fold and independent validation side by side; the headline is the independent one
    when there is one (k-fold on the calibration's own pattern understates the workspace)."""
    out = {
        "kfold_tip_mm": {
            "before": _stats(outcome.heldout_before_mm),
            "after": _stats(outcome.heldout_after_mm),
        },
        "headline": "independent" if outcome.independent else "k-fold",
    }
    if outcome.independent:
        v = outcome.independent
        out["independent"] = {
            "poses": len(v["pose_id"]),
            "excluded": v["excluded"],
            "tip_mm": {"before": _stats(v["before_mm"]), "after": _stats(v["after_mm"])},
            "orientation_deg": {"before": _stats(v["before_deg"]), "after": _stats(v["after_deg"])},
        }
    return out


def _uncertainty(outcome: CalibrationOutcome) -> dict:
    """The ``uncertainty`` block: the tool point's combined uncertainty (the figure a user
    sees), its two terms and which dominates, the parameters' correlation."""
    unc = outcome.uncertainty
    tp = tool_point(outcome)
    return {
        "method": f"ball noise propagated through the measurement scheme (the shared home "
        f"included), {unc.draws} draws, combined with the model inadequacy the "
        f"{tp.source} show; validated against a Monte Carlo of the simulator with none, "
        "typical and paper-like unmodeled errors",
        "tool_point_sd_mm": _stats(tp.total_mm) | {"p95": float(np.percentile(tp.total_mm, 95))},
        "propagated_sd_mm": _stats(unc.tip_sd_mm)
        | {"p95": float(np.percentile(unc.tip_sd_mm, 95))},
        "model_inadequacy_mm": tp.inadequacy_mm,
        "inadequacy_source": tp.source,
        "inadequacy_residual_rms_mm": tp.residual_rms_mm,
        "inadequacy_expected_rms_mm": tp.expected_rms_mm,
        "inadequacy_extrapolation": tp.extrapolation,
        "dominant": tp.dominant,
        "combination_correlation": np.round(unc.combination_correlation, 4).tolist(),
    }


def calibration_block(outcome: CalibrationOutcome, sha256: str, inputs: dict[str, str]) -> dict:
    """The ``calibration`` block of a calibrated ``stewart-robot/1`` file."""
    fit = outcome.identification
    names = all_parameter_names(fit.extended)
    unc = outcome.uncertainty
    sd_source = fit.parameter_sd if unc is None else unc.parameter_sd
    sd = {} if sd_source is None else {n: float(s) for n, s in zip(names, sd_source, strict=True)}
    return {
        "method": {
            "lm": "levenberg-marquardt (robust soft-L1, gauge fixed minimum-norm)",
            "pso": "particle swarm (paper eq. 21-22, loop of Fig. 8)",
        }[fit.method],
        "model": "54 (48 + per-leg actuator scale)" if fit.extended else "48",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "data_sha256": sha256,
        "inputs": inputs,
        "poses_used": [int(p) for p in outcome.measured.pose_id],
        "poses_excluded": [
            {"pose_id": e.pose_id, "reason": e.reason} for e in outcome.measured.excluded
        ],
        "warnings": list(outcome.measured.warnings),
        "rank": int(fit.rank),
        "parameters": 54 if fit.extended else 48,
        "gauge": "minimum-norm: no change along the 12 gauge directions"
        if fit.method == "lm"
        else "none (bounded search, as the paper)",
        "observability_o1": outcome.identifiability.observability_o1,
        "condition_number": outcome.identifiability.condition_number,
        "residual_rms_sigma": fit.residual_rms,
        "convergence": {
            "converged": fit.converged,
            "evaluations": fit.iterations,
            "termination": fit.termination,
        },
        "fit_check": outcome.fit_check,
        "uncertainty": {} if unc is None else _uncertainty(outcome),
        "validation": _validation(outcome),
        "heldout_tip_error_mm": {
            "before": _stats(outcome.heldout_before_mm),
            "after": _stats(outcome.heldout_after_mm),
        },
        "heldout_orientation_error_deg": {
            "before": _stats(outcome.heldout_before_deg),
            "after": _stats(outcome.heldout_after_deg),
        },
        "noise_floor": {
            "tip_mm": outcome.noise_tip_mm,
            "orientation_deg": outcome.noise_rotation_deg,
            "ball_sigma_mm": outcome.measured.ball_sigma_mm,
        },
        "extended_model": outcome.extended_tried,
        "parameter_sd": sd,
        "parameter_sd_note": "1-sigma, in the minimum-norm gauge (mm, rad); gauge-dependent",
        "seconds": fit.seconds,
    }


def write_calibrated_robot(
    outcome: CalibrationOutcome,
    path: str | Path,
    sha256: str,
    inputs: dict[str, str],
    report_dir: str | Path | None = None,
) -> dict:
    """Write the calibrated ``stewart-robot/1`` file with its ``calibration`` block (and the
    Markdown report when ``report_dir`` is given); returns the block."""
    from common.files import write_json
    from robot.formats import robot_to_dict

    block = calibration_block(outcome, sha256, inputs)
    data = robot_to_dict(outcome.robot)
    data["calibration"] = block
    if report_dir is not None:
        write_report(outcome, report_dir, block)
    write_json(path, data)
    return block


def _plot(
    path: Path,
    before: np.ndarray,
    after: np.ndarray,
    floor: float,
    ylabel: str,
    title: str,
    pose_id: np.ndarray,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    x = np.arange(len(before))
    ax.plot(x, before, "o-", ms=3, lw=1, color="tab:red", label="before (nominal model)")
    ax.plot(x, after, "o-", ms=3, lw=1, color="tab:blue", label="after calibration")
    ax.axhline(floor, color="gray", ls="--", lw=1, label="measurement-noise floor (RMS)")
    ax.set_xlabel("held-out pose (pose_id)")
    ticks = x[:: max(1, len(x) // 20)]
    ax.set_xticks(ticks, [str(pose_id[k]) for k in ticks])
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_yscale("log")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png"), binary=True)
    plt.close(fig)


def _uncertainty_map(path: Path, o: CalibrationOutcome) -> None:
    """The tool point's combined uncertainty over the workspace: translation (x, y) coloured
    by it, and it against the tilt."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pose = o.workspace_pose
    sd = tool_point(o).total_mm
    tilt = np.degrees(np.linalg.norm(pose[:, 3:], axis=1))
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6), dpi=100)
    sc = a.scatter(pose[:, 0], pose[:, 1], c=sd * 1e3, cmap="viridis", s=18)
    fig.colorbar(sc, ax=a, label="tool-point SD (um)")
    a.set_xlabel("x (mm)")
    a.set_ylabel("y (mm)")
    a.set_title("over the workspace", fontsize=9)
    b.scatter(tilt, sd * 1e3, s=12)
    b.set_xlabel("tilt from home (deg)")
    b.set_ylabel("tool-point SD (um)")
    b.set_title("against the tilt", fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png"), binary=True)
    plt.close(fig)


def write_report(outcome: CalibrationOutcome, folder: str | Path, block: dict) -> Path:
    """Markdown report with the paper's Fig. 10-11 style plots, in ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _figures(outcome, folder)
    lines = _summary_lines(block)
    if outcome.uncertainty is not None:
        lines += _uncertainty_lines(block["uncertainty"], len(outcome.uncertainty.tip_sd_mm))
    if block["extended_model"]:
        e = block["extended_model"]
        lines += [
            "## Extended model (per-leg actuator scale)",
            "",
            f"Held-out tip RMS: 48 parameters {e['heldout_tip_rms_mm_48']:.4f} mm, "
            f"54 parameters {e['heldout_tip_rms_mm_54']:.4f} mm; kept: {e['kept']}.",
            "",
        ]
    lines += ["## Excluded poses", ""]
    lines += [f"- pose {e['pose_id']}: {e['reason']}" for e in block["poses_excluded"]] or ["none"]
    lines += ["", "## Warnings", ""]
    lines += [f"- {w}" for w in block["warnings"]] or ["none"]
    lines += _identifiability_lines(outcome)
    return write_text(folder / "report.md", "\n".join(lines) + "\n")


def _figures(o: CalibrationOutcome, folder: Path) -> None:
    """The held-out error plots (the paper's Fig. 10 and 11) and the uncertainty map."""
    _plot(
        folder / "translation_error.png",
        o.heldout_before_mm,
        o.heldout_after_mm,
        o.noise_tip_mm,
        "tool-tip error (mm)",
        "Held-out translation error (cf. paper Fig. 10)",
        o.heldout_pose_id,
    )
    _plot(
        folder / "orientation_error.png",
        o.heldout_before_deg,
        o.heldout_after_deg,
        o.noise_rotation_deg,
        "orientation error (deg)",
        "Held-out orientation error (cf. paper Fig. 11)",
        o.heldout_pose_id,
    )
    if o.uncertainty is not None:
        _uncertainty_map(folder / "tool_point_uncertainty.png", o)


def _summary_lines(block: dict) -> list[str]:
    """The report's head: the session, the identifiability, the held-out error table."""
    t = block["heldout_tip_error_mm"]
    r = block["heldout_orientation_error_deg"]
    reduction = 1.0 - t["after"]["rms"] / t["before"]["rms"]
    return [
        "# Calibration report",
        "",
        f"- method: {block['method']}; model: {block['model']}; date: {block['date']}",
        f"- data sha256: `{block['data_sha256']}`",
        f"- poses used: {len(block['poses_used'])}; excluded: {len(block['poses_excluded'])}",
        f"- identifiable rank: {block['rank']} of {block['parameters']} parameters; "
        f"O1 = {block['observability_o1']:.4g}, condition number "
        f"{block['condition_number']:.4g}; gauge: {block['gauge']}",
        f"- residual RMS: {block['residual_rms_sigma']:.2f} noise standard deviations",
        "",
        "## Held-out error (k-fold: poses not used for identification)",
        "",
        "| quantity | before RMS | after RMS | after max | noise floor RMS |",
        "|---|---|---|---|---|",
        f"| tool-tip translation (mm) | {t['before']['rms']:.4f} | {t['after']['rms']:.4f} | "
        f"{t['after']['max']:.4f} | {block['noise_floor']['tip_mm']:.4f} |",
        f"| orientation (deg) | {r['before']['rms']:.4f} | {r['after']['rms']:.4f} | "
        f"{r['after']['max']:.4f} | {block['noise_floor']['orientation_deg']:.4f} |",
        "",
        f"Tool-tip error reduced by {100 * reduction:.1f} %.",
        "",
        "![translation](translation_error.png)",
        "",
        "![orientation](orientation_error.png)",
        "",
    ]


def _uncertainty_lines(b: dict, poses: int) -> list[str]:
    """The uncertainty section: the tool point's SD over ``poses`` workspace poses, its parts."""
    u, p = b["tool_point_sd_mm"], b["propagated_sd_mm"]
    scaled = (
        f"; scaled x{np.sqrt(b['inadequacy_extrapolation']):.2f} to the workspace, "
        "beyond the calibration poses"
        if b["inadequacy_extrapolation"] > 1.0
        else ""
    )
    why = (
        " The robot's errors the model does not represent (joint play, lead error, "
        "compliance) limit its accuracy more than the measurement did; more poses will "
        "not lower it."
        if b["dominant"] == "model inadequacy"
        else " More poses or shots would lower it."
    )
    return [
        "## Uncertainty",
        "",
        f"Tool-point uncertainty over {poses} workspace poses: "
        f"mean {u['mean']:.4f} mm, 95th percentile {u['p95']:.4f} mm, max "
        f"{u['max']:.4f} mm ({b['method']}).",
        "",
        f"- propagated measurement noise: mean {p['mean']:.4f} mm, max {p['max']:.4f} mm",
        f"- model inadequacy (what the model cannot explain): {b['model_inadequacy_mm']:.4f} "
        f"mm, from the {b['inadequacy_source']} (residual RMS "
        f"{b['inadequacy_residual_rms_mm']:.4f} mm where noise and parameter uncertainty "
        f"alone give {b['inadequacy_expected_rms_mm']:.4f} mm" + scaled + ")",
        f"- **{b['dominant']} dominates.**" + why,
        "",
        "Parameter SDs and the correlation matrix of the identifiable combinations are in "
        "the robot file.",
        "",
        "![tool-point uncertainty](tool_point_uncertainty.png)",
        "",
    ]


def _identifiability_lines(o: CalibrationOutcome) -> list[str]:
    """The gauge table and each parameter's identifiable fraction (two columns)."""
    lines = [
        "",
        "## Gauge (unobservable with relative measurements)",
        "",
        "| symmetry | fraction in the null space |",
        "|---|---|",
    ]
    lines += [f"| {name} | {frac:.6f} |" for name, frac in o.gauge]
    fractions = identifiable_fraction(o.identifiability, False)
    lines += [
        "",
        "## Identifiable parts of each parameter",
        "",
        "Fraction of each parameter (scaled) inside the identifiable subspace: 1 means the",
        "parameter alone is identifiable; below 1 only combinations are.",
        "",
        "| parameter | identifiable fraction | parameter | identifiable fraction |",
        "|---|---|---|---|",
    ]
    items = list(fractions.items())
    half = (len(items) + 1) // 2
    for (n1, f1), (n2, f2) in zip(items[:half], items[half:] + [("", float("nan"))], strict=False):
        lines.append(f"| {n1} | {f1:.3f} | {n2} | {'' if not n2 else f'{f2:.3f}'} |")
    return lines
