"""Calibration benchmarks (issue 3): LM vs the paper's PSO, optimal vs paper poses, unmodeled.

Every figure is a held-out one: each as-built robot is also measured on 100 random workspace
poses that no identification sees (the same tracker, the same noise), and the tool-tip error
is reported both against those measurements (what a metrology engineer sees, noise included)
and against the hidden truth (the model's own error, noise-free).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import print_table
from calibration.error_model import motion_model, predicted_fixture_motion
from calibration.formats import read_measurements, read_poses, write_measurements, write_poses
from calibration.identify import identify_lm, identify_pso
from calibration.pipeline import build_data
from calibration.poses import optimal_poses, paper_poses
from calibration.validation import model_errors, tool_tip_fixture
from phantoms.as_built import UnmodeledErrors, make_as_built
from phantoms.calibration_bench import run_bench
from phantoms.laser_tracker import random_placement
from robot.default import default_robot
from robot.learned_seed import workspace_samples
from robot.transforms import transform_points

SEEDS = (11, 12, 13)


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def measured_data(robot, as_built, tracker, poses, rng, folder: Path, name: str):
    bench = run_bench(robot, as_built, tracker, poses, rng)
    p = write_poses(folder / f"{name}_poses.csv", bench.pose_id, bench.pose)
    m = write_measurements(folder / f"{name}_measurements.csv", bench.rows)
    return build_data(robot, read_poses(p), read_measurements(m))


def true_tip_error(nominal, truth, model_robot, pose) -> np.ndarray:
    """Tool-tip error of a model against the hidden truth on poses, mm (noise-free)."""
    model = motion_model(nominal, pose)
    tip = tool_tip_fixture(nominal)
    M_true = predicted_fixture_motion(truth, model)
    M_model = predicted_fixture_motion(model_robot, model)
    return np.linalg.norm(
        np.stack([transform_points(a, tip[None])[0] for a in M_true])
        - np.stack([transform_points(b, tip[None])[0] for b in M_model]),
        axis=1,
    )


def _fit_set(nominal, tip, as_built, val, val_pose, data, seed, regime, set_name, add) -> None:
    """LM (48 and, with unmodeled errors, 54 parameters) and, on the clean paper set, PSO: each
    fit's held-out error, measured and true, and its time."""
    for extended in (False, True) if regime == "paper-like" else (False,):
        if regime == "paper-like" and set_name == "paper":
            continue
        fit = identify_lm(nominal, data, extended=extended)
        tag = f"{regime}_{set_name}_lm{'54' if extended else ''}"
        add(f"{tag}_mm", _rms(model_errors(fit.robot, val, tip)[0]))
        add(f"{tag}_true_mm", _rms(true_tip_error(nominal, as_built.truth, fit.robot, val_pose)))
        add(f"{tag}_deg", _rms(model_errors(fit.robot, val, tip)[1]))
        add(f"{tag}_s", fit.seconds)
    if regime == "clean" and set_name == "paper":
        pso = identify_pso(
            nominal, data, np.random.default_rng(seed), particles=150, iterations=3000
        )
        add("clean_paper_pso_mm", _rms(model_errors(pso.robot, val, tip)[0]))
        add(
            "clean_paper_pso_true_mm",
            _rms(true_tip_error(nominal, as_built.truth, pso.robot, val_pose)),
        )
        add("clean_paper_pso_s", pso.seconds)


def _robot(nominal, tip, pose_sets, seed, regime, unmodeled, folder: Path, add) -> None:
    """One as-built robot (``seed``, ``regime``): measured on 100 held-out poses and on each
    pose set, identified from each set, every figure passed to ``add``."""
    as_built = make_as_built(nominal, seed, unmodeled=unmodeled)
    rng = np.random.default_rng(seed)
    tracker = random_placement(rng)
    val_pose, _ = workspace_samples(nominal, 100, np.random.default_rng(seed + 50))
    val, _, floor_mm, _ = measured_data(
        nominal, as_built, tracker, np.vstack([np.zeros(6), val_pose]), rng, folder, "val"
    )
    add(f"{regime}_floor_mm", floor_mm)
    add(f"{regime}_nominal_mm", _rms(model_errors(nominal, val, tip)[0]))
    add(
        f"{regime}_nominal_true_mm",
        _rms(true_tip_error(nominal, as_built.truth, nominal, val_pose)),
    )
    for set_name, poses in pose_sets:
        data, _, _, _ = measured_data(nominal, as_built, tracker, poses, rng, folder, set_name)
        _fit_set(nominal, tip, as_built, val, val_pose, data, seed, regime, set_name, add)
    add(f"{regime}_nominal_deg", _rms(model_errors(nominal, val, tip)[1]))


def _table(m: dict[str, float]) -> None:
    red = lambda a, b: f"{100 * (1 - m[a] / m[b]):.1f} %"  # noqa: E731
    print_table(
        "Calibration (issue 3): held-out tool-tip error, 100 unseen poses, median of 3 robots",
        [
            (
                "nominal model (mm, measured / true)",
                f"{m['clean_nominal_mm']:.3f} / {m['clean_nominal_true_mm']:.3f}",
                "",
                "",
            ),
            (
                "LM, paper poses (mm, measured / true)",
                f"{m['clean_paper_lm_mm']:.4f} / {m['clean_paper_lm_true_mm']:.4f}",
                f"noise floor {m['clean_floor_mm']:.4f}",
                f"-{red('clean_paper_lm_mm', 'clean_nominal_mm')} (>= 90 %)",
            ),
            (
                "PSO (paper), paper poses (mm, measured / true)",
                f"{m['clean_paper_pso_mm']:.4f} / {m['clean_paper_pso_true_mm']:.4f}",
                f"-{red('clean_paper_pso_mm', 'clean_nominal_mm')}",
                "paper: 50 %",
            ),
            (
                "LM time / PSO time (s)",
                f"{m['clean_paper_lm_s']:.3f} / {m['clean_paper_pso_s']:.2f}",
                f"x{m['clean_paper_pso_s'] / m['clean_paper_lm_s']:.0f}",
                "LM >= 50x faster",
            ),
            (
                "LM, optimal poses (mm, measured / true)",
                f"{m['clean_optimal_lm_mm']:.4f} / {m['clean_optimal_lm_true_mm']:.4f}",
                f"true error -{red('clean_optimal_lm_true_mm', 'clean_paper_lm_true_mm')} vs paper",
                ">= 30 % lower",
            ),
            (
                "orientation (deg): nominal / LM paper / LM optimal",
                f"{m['clean_nominal_deg']:.3f} / {m['clean_paper_lm_deg']:.4f} / "
                f"{m['clean_optimal_lm_deg']:.4f}",
                "",
                "",
            ),
            (
                "unmodeled (paper-like): nominal (mm)",
                f"{m['paper-like_nominal_mm']:.3f}",
                "",
                "about 1 mm",
            ),
            (
                "unmodeled: LM 48 / LM 54, optimal poses (mm)",
                f"{m['paper-like_optimal_lm_mm']:.3f} / {m['paper-like_optimal_lm54_mm']:.3f}",
                f"48: -{red('paper-like_optimal_lm_mm', 'paper-like_nominal_mm')}, "
                f"54: -{red('paper-like_optimal_lm54_mm', 'paper-like_nominal_mm')}",
                "about 0.5 mm",
            ),
            ("LM on 60 poses (s)", f"{m['clean_optimal_lm_s']:.3f}", "", "<= 2 s"),
        ],
    )


def run() -> dict[str, float]:
    nominal = default_robot()
    tip = tool_tip_fixture(nominal)
    paper = paper_poses(nominal)
    pose_sets = (("paper", paper), ("optimal", optimal_poses(nominal, len(paper) - 1, seed=0)))
    res: dict[str, list[float]] = {}

    def add(key: str, value: float) -> None:
        res.setdefault(key, []).append(value)

    with tempfile.TemporaryDirectory() as tmp:
        for seed in SEEDS:
            for regime, unmodeled in (
                ("clean", UnmodeledErrors()),
                ("paper-like", UnmodeledErrors.paper_like()),
            ):
                _robot(nominal, tip, pose_sets, seed, regime, unmodeled, Path(tmp), add)

    m = {k: float(np.median(v)) for k, v in res.items()}
    _table(m)
    return m


if __name__ == "__main__":
    run()
