"""Shared fixtures: a hermetic cache for learned FK seeds, the default and a perturbed robot."""

from __future__ import annotations

# First, before numpy loads: importing `workflow` sets OpenBLAS's idle threads to sleep at once
# (OPENBLAS_THREAD_TIMEOUT, as the `spine-nav` command has it), here for the tests' own numpy.
import workflow  # noqa: F401

# isort: split
import fcntl
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from robot.default import default_robot
from robot.model import KinematicParameters, StewartRobot


@pytest.fixture(scope="session", autouse=True)
def _hermetic_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    """One empty cache for the run (learned FK seeds, calibration poses, planned phantoms).
    Under xdist the workers share it, as the tests of one process do (and as the study's own
    worker processes share the user's cache: every entry is written atomically, and a race
    to build one is won by either, with the same content); otherwise each worker would train
    and plan again what the other has already built."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        cache = tmp_path_factory.mktemp("spine-nav-cache")
    else:
        cache = tmp_path_factory.getbasetemp().parent / "spine-nav-cache"
        cache.mkdir(exist_ok=True)
    os.environ["SPINE_NAV_CACHE"] = str(cache)
    # A bug inside a command is shown as a traceback in the tests (users see one line).
    os.environ["SPINE_NAV_DEBUG"] = "1"


@pytest.fixture(scope="session")
def robot() -> StewartRobot:
    return default_robot()


def perturb(robot: StewartRobot, seed: int, joint_mm: float = 0.5) -> StewartRobot:
    """A robot with seeded joint, leg-offset and fixture errors (about ``joint_mm``)."""
    rng = np.random.default_rng(seed)
    p = robot.params
    return robot.with_params(
        KinematicParameters(
            base_joints=p.base_joints + rng.normal(0, joint_mm, (6, 3)),
            platform_joints=p.platform_joints + rng.normal(0, joint_mm, (6, 3)),
            leg_length_at_zero=p.leg_length_at_zero + rng.normal(0, joint_mm, 6),
            fixture_euler_zyx=p.fixture_euler_zyx + rng.normal(0, np.deg2rad(0.3), 3),
            fixture_offset=p.fixture_offset + rng.normal(0, joint_mm, 3),
        )
    )


@pytest.fixture(scope="session")
def perturbed_robot(robot: StewartRobot) -> StewartRobot:
    return perturb(robot, seed=7)


def built_once(factory: pytest.TempPathFactory, name: str, build: Callable[[Path], None]) -> Path:
    """A folder ``build`` fills, built once per test run. In one process: a folder of its own.
    Under xdist: the first worker to ask builds it (in its own folder, then renamed into the
    run's folder), the others wait on a lock and read the same files, as tests in one process
    share a session fixture. The tests read these folders and never write into them."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        folder = factory.mktemp(name)
        build(folder)
        return folder
    shared = factory.getbasetemp().parent  # the run's folder, above each worker's own
    done = shared / f"shared-{name}"
    with open(shared / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also on a failure
        if not done.exists():
            folder = factory.mktemp(name)
            build(folder)
            folder.rename(done)
    return done


@pytest.fixture(scope="session")
def phantom_dir(tmp_path_factory):
    """A six-level phantom written by ``spine-nav phantom`` (seed 7), with its ground truth."""
    from phantoms.formats import read_truth
    from workflow.cli import main

    def build(out: Path) -> None:
        assert main(["phantom", "--out", str(out), "--seed", "7"]) == 0

    out = built_once(tmp_path_factory, "phantom", build)
    return out, read_truth(out / "truth.json")


@pytest.fixture(scope="session")
def scanned_phantom(tmp_path_factory):
    """A two-level phantom (L3-L4, seed 2) with its CT and label map (``phantom --ct``)."""
    from workflow.cli import main

    def build(folder: Path) -> None:
        out = str(folder / "phantom")
        assert main(["phantom", "--out", out, "--levels", "L3-L4", "--ct", "--seed", "2"]) == 0

    return built_once(tmp_path_factory, "ct", build) / "phantom"


@pytest.fixture(scope="session")
def live_world(phantom_dir, tmp_path_factory):
    """The live tests' world on the six-level phantom (``write_world``: L4's plan, the exact
    registration, the tube, the pointer, the default robot), built once per run (planning L4
    is seconds of CPU): the live, view, PLUS, sequence-file and Slicer tests only read it."""
    from phantoms.tracker_stream import write_world

    return built_once(tmp_path_factory, "live-world", lambda f: write_world(phantom_dir[0], f))


# The files that take longest (``pytest --durations``; docs/results.md), longest first.
# On two cores (Makefile XDIST: ``-n 2 --dist loadfile --no-loadscope-reorder``) a file runs
# whole in one worker (but for SPREAD's tests); handing the longest out first keeps one long
# file from starting last while the other worker idles. A file's own tests keep their order;
# one process (no xdist) is not reordered.
LONGEST_FIRST = (
    "test_fluoro_registration.py",
    "test_workflow.py",
    "test_porcine_phantom.py",
    "test_navigation_anatomy.py",
    "test_study.py",
    "test_postop.py",
    "test_live_link.py",
    "test_phantom.py",
    "test_examples.py",
    "test_outputs.py",
    "test_calibration_model.py",
    "test_phantom_ct.py",
    "test_study_fluoro.py",  # the longest of make test-fast's files with the next three
    "test_exact_check_estimate.py",
    "test_hostile_files.py",
    "test_hostile.py",
)

# ``--dist loadfile``: a file's tests run in one worker, in order (module fixtures built once,
# test_hostile's report after its probes), except the tests named here, each a unit of its
# own that either worker takes, so that one long file does not bound the run. They need
# nothing of the file's other tests (a module fixture they use is built again in the worker
# that runs them, as it is for a test run alone).
SPREAD = {
    "test_fluoro_registration.py": (
        "test_a_neighbouring_vertebra_on_independent_shots_is_refused_by_the_shots_alone",
        "test_a_start_at_the_neighbouring_vertebra_is_refused",
        "test_register_fluoro_without_init_starts_itself",
        "test_shots_that_disagree_and_cts_turned_are_refused",
        "test_a_start_off_across_the_patient_is_found_with_the_cut_edge_kept_out",
    ),
    "test_workflow.py": ("test_evaluate_three_arms",),
    "test_study.py": (
        "test_studies_of_other_seeds_complete",
        "test_unplannable_and_refused_screws_are_rows_not_the_end",
        "test_placement_beyond_the_limits_is_refused_by_limits",
    ),
}


def spread_unit(nodeid: str) -> str | None:
    """The node id itself when its test is one of ``SPREAD``'s (a unit of its own), else
    ``None`` (its file's unit)."""
    path, _, name = nodeid.partition("::")
    return nodeid if name.split("[")[0] in SPREAD.get(Path(path).name, ()) else None


@pytest.hookimpl(optionalhook=True)  # the controller's, before xdist's own (trylast)
def pytest_xdist_make_scheduler(config: pytest.Config, log):
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class SpreadFileScheduling(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return spread_unit(nodeid) or super()._split_scope(nodeid)

    return SpreadFileScheduling(config, log)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not hasattr(config, "workerinput"):  # not an xdist worker
        return
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order kept
