"""Helpers for calibration tests: simulated benches written as the real CSV files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibration.formats import read_measurements, read_poses, write_measurements, write_poses
from phantoms.as_built import make_as_built
from phantoms.calibration_bench import run_bench
from phantoms.laser_tracker import LaserTracker, random_placement


def simulate(
    robot, poses, folder: Path, seed: int = 5, noise: bool = True, shots: int = 3, unmodeled=None
):
    """Write poses.csv and measurements.csv of a simulated as-built robot; return (truth, paths)."""
    as_built = make_as_built(robot, seed, unmodeled=unmodeled)
    rng = np.random.default_rng(seed + 100)
    tracker = random_placement(rng)
    if not noise:
        tracker = LaserTracker(tracker.T_laser_base, mpe_constant_mm=0.0, mpe_per_m_mm=0.0)
    bench = run_bench(robot, as_built, tracker, poses, rng, shots=shots)
    folder.mkdir(parents=True, exist_ok=True)
    p = write_poses(folder / "poses.csv", bench.pose_id, bench.pose)
    m = write_measurements(folder / "measurements.csv", bench.rows, decimals=6 if noise else 10)
    return as_built, p, m


def load(p, m):
    return read_poses(p), read_measurements(m)


def slicer_schema_path() -> Path:
    """The shared Slicer markups schema (``../shared/schemas``), else the packaged copy."""
    shared = (
        Path(__file__).resolve().parents[2]
        / "shared"
        / "schemas"
        / "slicer-markups-schema-v1.0.3.json"
    )
    packaged = (
        Path(__file__).resolve().parents[1]
        / "navigation"
        / "data"
        / "slicer-markups-schema-v1.0.3.json"
    )
    if shared.exists():
        assert shared.read_bytes() == packaged.read_bytes(), "the packaged schema is stale"
        return shared
    return packaged
