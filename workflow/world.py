"""The simulated study world: phantoms, plans, as-built robots and their calibrations, cached.

Building a six-level phantom takes ~6 s and planning it ~2 s, so both are cached on disk (in
the same cache folder as the learned FK seeds) keyed by seed; a repeated study starts at once.
The observability-optimal calibration poses depend only on the nominal robot and are cached
likewise.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from calibration.data import read_measurements, read_poses, write_measurements, write_poses
from calibration.identify import identify_lm
from calibration.pipeline import build_data, tool_fixed
from calibration.poses import optimal_poses
from navigation.autoplan import PLANNER_VERSION, plan_vertebra
from navigation.mesh_io import load_mesh, raycasting_scene
from navigation.screws import Trajectory, load_plan, save_plan
from phantoms.as_built import make_as_built
from phantoms.calibration_bench import run_bench
from phantoms.error_sources import ErrorSources, segmented
from phantoms.laser_tracker import random_placement
from phantoms.spine import build_phantom, write_phantom
from phantoms.vertebra import LEVELS
from robot.files import write_json
from robot.learned_seed import cache_dir, robot_key
from robot.model import StewartRobot


@dataclass
class PhantomCase:
    """One phantom with its plans and signed-distance scenes (ct frame)."""

    folder: Path
    truth: dict
    outer: dict[str, trimesh.Trimesh]
    scenes: dict
    plans: list[Trajectory]


def phantom_case(
    seed: int, levels: tuple[str, ...] = LEVELS, folder: Path | None = None, progress=None
) -> PhantomCase:
    """A phantom and its automatic plans, built once per seed and cached."""
    segmentation = ErrorSources().segmentation_mm
    folder = folder or cache_dir() / (
        f"phantom-{seed}-{levels[0]}-{levels[-1]}-planner{PLANNER_VERSION}-seg{segmentation}"
    )
    if not (folder / "truth.json").exists() or not (folder / "plan.json").exists():
        if progress:
            progress(f"building phantom (seed {seed}, {len(levels)} levels)")
        folder.mkdir(parents=True, exist_ok=True)
        write_phantom(build_phantom(list(levels), seed), folder)
        plans = []
        rng = np.random.default_rng(seed + 7919)
        for level in levels:
            # Planned on the segmentation (with its error), graded later on the true cortex.
            surface = segmented(load_mesh(folder / f"{level}_outer.stl"), rng, segmentation)
            plans += plan_vertebra(surface, level)
        save_plan(plans, folder / "plan.json")
    truth = json.loads((folder / "truth.json").read_text())
    outer = {lvl: load_mesh(folder / f"{lvl}_outer.stl") for lvl in levels}
    return PhantomCase(
        folder,
        truth,
        outer,
        {k: raycasting_scene(m) for k, m in outer.items()},
        load_plan(folder / "plan.json"),
    )


def calibration_poses(nominal: StewartRobot, count: int = 60) -> np.ndarray:
    """Observability-optimal poses for a nominal robot, cached."""
    path = cache_dir() / f"optimal-poses-{robot_key(nominal)}-{count}.npy"
    if path.exists():
        return np.load(path)
    poses = optimal_poses(nominal, count, seed=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, poses)
    return poses


@dataclass
class RobotCase:
    """An as-built robot and what calibrating it gave."""

    as_built: object
    calibrated: StewartRobot
    calibration_seconds: float


def simulate_session(
    nominal: StewartRobot, seed: int, poses: np.ndarray, folder: Path, unmodeled=None
) -> tuple[object, Path, Path]:
    """A seeded as-built robot and its laser-tracker session written as the real CSV files
    (``poses.csv``, ``measurements.csv``, hidden ``truth.json``) in ``folder``."""
    from robot.io import robot_to_dict

    as_built = make_as_built(nominal, seed, unmodeled=unmodeled)
    rng = np.random.default_rng(seed)
    bench = run_bench(nominal, as_built, random_placement(rng), poses, rng)
    folder.mkdir(parents=True, exist_ok=True)
    p = write_poses(folder / "poses.csv", bench.pose_id, bench.pose)
    m = write_measurements(folder / "measurements.csv", bench.rows)
    write_json(folder / "truth.json", robot_to_dict(as_built.truth))
    return as_built, p, m


def robot_case(
    nominal: StewartRobot, seed: int, poses: np.ndarray, folder: Path, unmodeled=None
) -> RobotCase:
    """Simulate the laser-tracker session of an as-built robot and calibrate it (LM)."""
    as_built, p, m = simulate_session(nominal, seed, poses, folder, unmodeled)
    data, _, _, _ = build_data(nominal, read_poses(p), read_measurements(m))
    fit = identify_lm(nominal, data)
    return RobotCase(as_built, tool_fixed(nominal, fit.robot), fit.seconds)
