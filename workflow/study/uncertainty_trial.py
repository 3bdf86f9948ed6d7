"""One Monte Carlo trial of the calibration's reported uncertainty against the truth.

A seeded as-built robot with none, typical or paper-like unmodeled errors
(:class:`phantoms.as_built.UnmodeledErrors`) is measured as a laser-tracker session would be
and calibrated by the product (:func:`calibration.pipeline.calibrate`, its defaults); what the
product reports (:func:`calibration.pipeline.tool_point`) is set beside what the calibrated
model really gets wrong at the report's own workspace poses: the tool tip it predicts against
what the as-built robot does there, joint play and compliance included. Each error source
draws from its own stream (``SeedSequence.spawn``). Used by ``benchmarks/bench_uncertainty``
and its test.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from calibration.error_model import motion_model, predicted_fixture_motion
from calibration.formats import read_measurements, read_poses, write_measurements, write_poses
from calibration.pipeline import calibrate, independent_validation, tool_point
from calibration.poses import optimal_poses, paper_poses, validation_poses
from calibration.validation import tool_tip_fixture
from phantoms.as_built import UnmodeledErrors, make_as_built
from phantoms.calibration_bench import run_bench
from phantoms.laser_tracker import random_placement
from robot.default import default_robot


def _tip(M: np.ndarray, tip: np.ndarray) -> np.ndarray:
    return np.einsum("kij,j->ki", M[:, :3, :3], tip) + M[:, :3, 3]


def _session(robot, as_built, tracker, poses, rng, folder: Path, name: str):
    bench = run_bench(robot, as_built, tracker, poses, rng)
    p = write_poses(folder / f"{name}_poses.csv", bench.pose_id, bench.pose)
    m = write_measurements(folder / f"{name}_measurements.csv", bench.rows)
    return read_poses(p), read_measurements(m)


def uncertainty_trial(job: tuple[str, str, int]) -> dict[str, float | str]:
    """One calibration, ``job = (regime, pattern, seed)`` with ``pattern`` ``optimal`` (40
    poses) or ``paper``: the mean squares (mm^2) over the workspace poses of the true tool-tip
    error (``true``), of the propagated noise (``propagated``) and of the reported uncertainty
    with the inadequacy from the k-fold (``kfold``) and from an independent validation session
    of 40 poses (``validation``); which term dominated the k-fold report (``kfold_dominant``)."""
    regime, pattern, seed = job
    robot = default_robot()
    streams = np.random.SeedSequence(seed).spawn(4)  # robot, tracker, noise, truth's play
    as_built = make_as_built(
        robot,
        int(streams[0].generate_state(1)[0]),
        unmodeled=UnmodeledErrors.preset(regime),
    )
    tracker = random_placement(np.random.default_rng(streams[1]))
    noise = np.random.default_rng(streams[2])
    poses = optimal_poses(robot, 40, seed=seed) if pattern == "optimal" else paper_poses(robot)
    with tempfile.TemporaryDirectory() as tmp:
        cal = _session(robot, as_built, tracker, poses, noise, Path(tmp), "cal")
        val = _session(
            robot,
            as_built,
            tracker,
            validation_poses(robot, 40, seed + 1000),
            noise,
            Path(tmp),
            "v",
        )
    out = calibrate(robot, *cal)
    tip = tool_tip_fixture(robot)
    truth = as_built.fixture_motion(robot, out.workspace_pose, np.random.default_rng(streams[3]))
    model = predicted_fixture_motion(out.robot, motion_model(robot, out.workspace_pose))
    err2 = float(np.mean(np.sum((_tip(truth, tip) - _tip(model, tip)) ** 2, axis=1)))
    kfold = tool_point(out)
    out.independent = independent_validation(robot, out.robot, *val)
    validated = tool_point(out)
    return {
        "true": err2,
        "propagated": float(np.mean(kfold.propagated_mm**2)),
        "kfold": float(np.mean(kfold.total_mm**2)),
        "validation": float(np.mean(validated.total_mm**2)),
        "kfold_dominant": kfold.dominant,
    }
