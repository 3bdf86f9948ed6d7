"""The simulated study world: phantoms, plans, as-built robots and their calibrations, cached.

Building a six-level phantom takes ~6 s and planning it ~2 s, so both are cached on disk (in
the same cache folder as the learned FK seeds) keyed by seed; a repeated study starts at once.
The observability-optimal calibration poses depend only on the nominal robot and are cached
likewise.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from calibration.formats import read_measurements, read_poses, write_measurements, write_poses
from calibration.identify import identify_lm
from calibration.iso9283 import ISO_CYCLES, accuracy_repeatability, cube_points
from calibration.pipeline import build_data, tool_fixed
from calibration.poses import optimal_poses
from common.cache import building, discard, load_or_build, note_corrupt
from common.files import atomic_write, write_json
from common.processes import parallel_map
from navigation.formats.mesh import load_mesh
from navigation.formats.plan import load_plan, save_plan
from navigation.planning.autoplan import PlanSettings, plan_safe_screws
from navigation.planning.raycast import raycasting_scene
from navigation.screws import Trajectory
from navigation.tolerances import TOL
from phantoms.as_built import make_as_built
from phantoms.calibration_bench import run_bench
from phantoms.error_sources import ErrorSources, segmented
from phantoms.formats import read_truth
from phantoms.laser_tracker import random_placement
from phantoms.spine import build_phantom, write_phantom
from phantoms.streams import ErrorStreams
from phantoms.vertebra import DEFAULT_LEVELS
from robot.kinematics import inverse_kinematics
from robot.learned_seed import cache_dir, robot_key
from robot.model import StewartRobot
from robot.transforms import invert_transform, transform_points
from workflow.formats import read_unplannable, write_unplannable


@dataclass
class PhantomCase:
    """One phantom with its plans and signed-distance scenes (ct frame).

    ``unplannable`` names each pedicle the planner found no safe screw for, with the reason;
    ``screw_names`` lists every pedicle, planned or not, in level order.
    """

    folder: Path
    truth: dict
    outer: dict[str, trimesh.Trimesh]
    scenes: dict
    plans: list[Trajectory]
    unplannable: dict[str, str]
    screw_names: list[str]


def _plan_level(
    job: tuple[trimesh.Trimesh, str, float],
) -> tuple[list[Trajectory], dict[str, str]]:
    """Plans and unplannable pedicles of one level's segmented surface (with the margin)."""
    surface, level, margin_mm = job
    _, plans, unplannable = plan_safe_screws(surface, level, PlanSettings(margin_mm=margin_mm))
    return plans, unplannable


def _plan_phantom(
    folder: Path,
    levels: tuple[str, ...],
    seed: int,
    segmentation: float,
    margin_mm: float = TOL.margin_mm,
) -> None:
    """Plan every pedicle of a written phantom on its segmented surface: ``plan.json`` and
    ``unplannable.json`` (the pedicles without a safe screw, and why). The segmentations are
    drawn in level order from one seeded stream, then the levels are planned in two processes
    (the same plans as one by one: planning is deterministic)."""

    rng = np.random.default_rng(seed + 7919)
    # Planned on the segmentation (with its error), graded later on the true cortex.
    jobs = [
        (segmented(load_mesh(folder / f"{level}_outer.stl"), rng, segmentation), level, margin_mm)
        for level in levels
    ]
    results = parallel_map(_plan_level, jobs)
    plans, unplannable = [], {}
    for level_plans, level_unplannable in results:
        plans += level_plans
        unplannable.update(level_unplannable)
    if plans:
        save_plan(plans, folder / "plan.json")
    write_unplannable(folder / "unplannable.json", unplannable)


def planned_phantom_code() -> str:
    """The fingerprint of the code and data a planned phantom comes from: the phantom's
    builder and the planner (with what they import: tolerances, sizing, margins), the shipped
    catalogue, and this module's own text (how the case is built and stored)."""
    from common.cache import code_fingerprint
    from navigation.formats.catalogue import DEFAULT_CATALOGUE

    return code_fingerprint(
        ("phantoms.spine", "navigation.planning.autoplan", "navigation.formats.plan"),
        (DEFAULT_CATALOGUE, Path(__file__)),
    )


def phantom_case(
    seed: int,
    levels: tuple[str, ...] = DEFAULT_LEVELS,
    folder: Path | None = None,
    progress=None,
    segmentation_mm: float | None = None,
    margin_mm: float = TOL.margin_mm,
) -> PhantomCase:
    """A phantom and its automatic plans, built once per seed and cached: planned on a
    segmentation of RMS error ``segmentation_mm`` (the world's :class:`ErrorSources` unless
    given) with the planning margin ``margin_mm``.

    The cache entry is built in a temporary folder and renamed into place, so processes (study
    workers) building the same phantom at once never see half of one.
    """
    segmentation = ErrorSources().segmentation_mm if segmentation_mm is None else segmentation_mm
    margin = "" if margin_mm == TOL.margin_mm else f"-margin{margin_mm:g}"
    folder = folder or cache_dir() / (
        f"phantom-{seed}-{levels[0]}-{levels[-1]}-seg{segmentation:g}{margin}-"
        f"{planned_phantom_code()}"
    )
    case = _cached_case(folder, levels)
    if case is not None:
        return case
    with building(folder):  # another process building it: waited for, then read
        return _cached_case(folder, levels) or _build_case(
            folder, levels, seed, progress, segmentation, margin_mm
        )


def _cached_case(folder: Path, levels: tuple[str, ...]) -> PhantomCase | None:
    """The complete cache entry ``folder`` read back, or ``None`` (a corrupt one discarded)."""
    if (folder / "unplannable.json").exists():
        try:
            return _load_case(folder, levels)
        except Exception as exc:
            note_corrupt(folder, exc)
            discard(folder)
    return None


def _build_case(folder, levels, seed, progress, segmentation, margin_mm) -> PhantomCase:
    """The phantom built and planned in a temporary folder, renamed into ``folder``."""
    if progress:
        progress(f"building phantom (seed {seed}, {len(levels)} levels)")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        write_phantom(build_phantom(list(levels), seed), tmp)
        _plan_phantom(tmp, levels, seed, segmentation, margin_mm)
        # An older, incomplete entry goes; a complete one (another process won the race, its
        # unplannable.json written last) is kept and this copy discarded below.
        if folder.exists() and not (folder / "unplannable.json").exists():
            shutil.rmtree(folder, ignore_errors=True)
        with contextlib.suppress(OSError):  # another process may have won the race
            tmp.rename(folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return _load_case(folder, levels)


def _load_case(folder: Path, levels: tuple[str, ...]) -> PhantomCase:
    """A cached phantom entry read back (every file checked by its reader)."""
    truth = read_truth(folder / "truth.json")
    outer = {lvl: load_mesh(folder / f"{lvl}_outer.stl") for lvl in levels}
    unplannable = read_unplannable(folder / "unplannable.json")
    plans = load_plan(folder / "plan.json") if (folder / "plan.json").exists() else []
    return PhantomCase(
        folder,
        truth,
        outer,
        {k: raycasting_scene(m) for k, m in outer.items()},
        plans,
        unplannable,
        [f"{lvl} {side}" for lvl in levels for side in ("left", "right")],
    )


def calibration_poses(nominal: StewartRobot, count: int = 60) -> np.ndarray:
    """Observability-optimal poses for a nominal robot, cached (atomically; a corrupt entry
    is rebuilt)."""
    path = cache_dir() / f"optimal-poses-{robot_key(nominal)}-{count}.npy"

    def load(p: Path) -> np.ndarray:
        with open(p, "rb") as f:
            poses = np.load(f, allow_pickle=False)
        if poses.shape != (count + 1, 6) or not np.all(np.isfinite(poses)):
            raise ValueError(f"shape {poses.shape}, expected {(count + 1, 6)} finite")
        return poses

    return load_or_build(
        path,
        load,
        lambda: optimal_poses(nominal, count, seed=0),
        lambda p, poses: atomic_write(p, lambda f: np.save(f, poses), binary=True),
    )


@dataclass
class RobotCase:
    """An as-built robot and what calibrating it gave."""

    as_built: object
    calibrated: StewartRobot


def simulate_session(
    nominal: StewartRobot, seed: int, poses: np.ndarray, folder: Path, unmodeled=None
) -> tuple[object, Path, Path]:
    """A seeded as-built robot and its laser-tracker session written as the real CSV files
    (``poses.csv``, ``measurements.csv``, hidden ``truth.json``) in ``folder``."""
    from robot.formats import robot_to_dict

    if unmodeled is None:  # the simulated world's setting
        unmodeled = ErrorSources().unmodeled()
    # The robot and the laser session draw from streams of their own (they were one).
    as_built = make_as_built(nominal, ErrorStreams.seed_of(seed, "robot"), unmodeled=unmodeled)
    rng = np.random.default_rng(ErrorStreams.seed_of(seed, "laser"))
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
    return RobotCase(as_built, tool_fixed(nominal, fit.robot))


def iso9283_session(
    nominal: StewartRobot,
    models: dict[str, StewartRobot],
    as_built,
    rng: np.random.Generator,
    half_side_mm: float = 10.0,
    cycles: int = ISO_CYCLES,
) -> dict[str, dict]:
    """ISO 9283 AP and RP of the tool point on the simulated bench, per guiding model.

    The targets are tool motions in the fixture frame (physical, gauge-free): each model turns
    them into legs through its own fixture transform and IK; the as-built robot moves, its
    tool point is where the true fixture carries the design tip.
    """
    tip = transform_points(nominal.params.T_fixture_platform(), nominal.guide.tip_platform[None])[0]
    F_true = as_built.truth.params.T_fixture_platform()
    points = cube_points(half_side_mm)
    out = {}
    for name, model in models.items():
        F = model.params.T_fixture_platform()
        M_target = np.tile(np.eye(4), (len(points), 1, 1))
        M_target[:, :3, 3] = points
        Y = invert_transform(F) @ M_target @ F
        q = inverse_kinematics(model, Y)
        attained = []
        for _ in range(cycles):
            T0 = as_built.achieved(np.zeros((1, 6)), rng)[0]
            Tq = as_built.achieved(q, rng)
            M = F_true @ invert_transform(T0) @ Tq @ invert_transform(F_true)
            attained.append(np.einsum("kij,j->ki", M[:, :3, :3], tip) + M[:, :3, 3])
        ap, rp = accuracy_repeatability(tip + points, np.stack(attained, axis=1))
        out[name] = {"AP_mm": ap.tolist(), "RP_mm": rp.tolist()}
    return out
