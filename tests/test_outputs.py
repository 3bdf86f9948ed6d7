"""Issue 19: outputs that never destroy or mix, caches that survive corruption, children that
die with their parent (workflow.outputs, common.cache, common.processes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.cache import load_or_build
from common.errors import InputError
from workflow.cli import main
from workflow.outputs import (
    HTML_PAGE,
    MARKER_NAME,
    SLICER_MARKUPS,
    check_file_output,
    check_output_folder,
    output_folder,
)

ROOT = Path(__file__).resolve().parents[1]


# ---- file outputs ---------------------------------------------------------------------------


def test_a_file_output_never_replaces_what_the_command_did_not_write(tmp_path):
    new = tmp_path / "plan.json"
    assert check_file_output(new, "--out", "screw-plan/1") == new
    (tmp_path / "empty.json").touch()
    check_file_output(tmp_path / "empty.json", "--out", "screw-plan/1")  # nothing to lose
    previous = tmp_path / "previous.json"
    previous.write_text('{"format": "screw-plan/1", "trajectories": []}')
    check_file_output(previous, "--out", "screw-plan/1")  # a previous plan: replaced
    with pytest.raises(InputError, match="a file of something else"):
        check_file_output(previous, "--out", "registration/1")
    notes = tmp_path / "notes.json"
    notes.write_text("my notes, not JSON")
    with pytest.raises(InputError, match="a file of something else"):
        check_file_output(notes, "--out", "screw-plan/1")
    with pytest.raises(InputError, match="an existing folder"):
        check_file_output(tmp_path, "--out", "screw-plan/1")
    with pytest.raises(InputError, match="the --mesh file"):
        check_file_output(previous, "--out", "screw-plan/1", {"--mesh": previous})
    link = tmp_path / "link.json"
    link.symlink_to(previous)
    with pytest.raises(InputError, match="the --plan file"):
        check_file_output(link, "--out", "screw-plan/1", {"--plan": previous})
    with pytest.raises(InputError, match="other than --slicer"):
        check_file_output(new, "--out", "screw-plan/1", others={"--slicer": new})
    page = tmp_path / "review.html"
    page.write_text("<!DOCTYPE html><html><title>MeshCat</title> meshcat </html>")
    check_file_output(page, "--html", HTML_PAGE)
    markups = tmp_path / "p.mrk.json"
    markups.write_text('{"@schema": "https://.../markups-schema-v1.0.3.json#", "markups": []}')
    check_file_output(markups, "--slicer", SLICER_MARKUPS)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
@pytest.mark.parametrize(
    "argv",
    [
        ["phantom", "--out", "/proc/x"],  # an output folder where nothing can be written
        ["robot", "default", "--out", "/proc/x.json"],  # an output file there
        ["demo", "--out", "/proc/x/y"],  # a folder whose parent cannot be made
        # Refused before the work (no phantom built, no plan made: nothing else on stderr).
        ["evaluate", "--trials", "1", "--workers", "1", "--out", "/proc/x"],
        ["plan", "--mesh", "no-such-mesh.stl", "--auto", "--out", "/proc/x.json"],
    ],
)
def test_an_unwritable_out_is_refused_in_one_line(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "/proc/x" in err[0] and "internal error" not in err[0], err
    assert "can be written" in err[0] or "writable" in err[0], err


def test_the_writable_check_leaves_nothing_and_looks_up_to_an_existing_folder(tmp_path):
    """The probe is a file of our own, removed at once; a folder not made yet is judged by its
    nearest existing parent."""
    from common.errors import InputError
    from workflow.outputs import check_writable

    mtime = tmp_path.stat().st_mtime_ns
    check_writable(tmp_path / "not" / "made" / "yet", "x", "--out")
    assert list(tmp_path.iterdir()) == [] and tmp_path.stat().st_mtime_ns == mtime
    with pytest.raises(InputError, match="can be written"):
        check_writable(Path("/proc/x/y"), "/proc/x/y/z", "--out")


def test_special_files_are_never_outputs(tmp_path):
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="a FIFO"):
        check_file_output(fifo, "--out", "screw-plan/1")
    with pytest.raises(InputError, match="a device"):
        check_file_output("/dev/null", "--out", "screw-plan/1")


def test_commands_refuse_an_output_that_is_an_input_a_fifo_or_a_folder(phantom_dir, tmp_path):
    out, _ = phantom_dir
    mesh = tmp_path / "L3.stl"
    mesh.write_bytes((out / "L3_outer.stl").read_bytes())
    before = mesh.read_bytes()
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    for target in (mesh, fifo, tmp_path):
        assert main(["plan", "--mesh", str(mesh), "--auto", "--out", str(target)]) == 2
    assert mesh.read_bytes() == before and fifo.exists()
    fid = out / "fiducials_ct.csv"
    assert main(["register", "--fixed", str(fid), "--moving", str(fid), "--out", str(fid)]) == 2
    assert main(["robot", "default", "--out", "/dev/null"]) == 2


# ---- folder outputs -------------------------------------------------------------------------


def _build(out: Path, command: str = "phantom", overwrite: bool = False, files=("a.txt",)):
    with output_folder(out, command, overwrite=overwrite) as work:
        for name in files:
            (work / name).parent.mkdir(parents=True, exist_ok=True)
            (work / name).write_text(name)
    return out


def test_an_output_folder_is_marked_and_replaced_only_when_it_is_ours(tmp_path):
    out = _build(tmp_path / "out", files=("a.txt", "sub/b.txt"))
    marker = json.loads((out / MARKER_NAME).read_text())
    assert marker["command"] == "phantom" and marker["complete"]
    assert marker["files"] == ["a.txt", "sub/b.txt"]
    assert oct(out.stat().st_mode & 0o777) != oct(0o700)  # the usual mode, not mkdtemp's
    with pytest.raises(InputError, match="--overwrite"):
        _build(out)
    with pytest.raises(InputError, match="the output of spine-nav phantom"):
        _build(out, "demo", overwrite=True)
    _build(out, overwrite=True, files=("c.txt",))
    assert sorted(p.name for p in out.iterdir()) == [MARKER_NAME, "c.txt"]  # nothing mixed
    (out / "notes.txt").write_text("the user's")
    with pytest.raises(InputError, match=r"notes\.txt, which it did not write"):
        _build(out, overwrite=True)
    assert (out / "notes.txt").read_text() == "the user's"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folder left


def test_never_the_current_folder_a_parent_of_an_input_or_an_unknown_folder(tmp_path, monkeypatch):
    user = tmp_path / "user"
    user.mkdir()
    (user / "data.csv").write_text("the user's data")
    with pytest.raises(InputError, match="no marker"):
        check_output_folder(user, "evaluate", overwrite=True)
    with pytest.raises(InputError, match="it holds --poses"):
        check_output_folder(user, "calibrate", {"--poses": user / "data.csv"}, True)
    monkeypatch.chdir(user)
    for here in (".", str(user), str(tmp_path)):
        with pytest.raises(InputError, match="current folder or one that holds it"):
            check_output_folder(here, "evaluate", overwrite=True)
    with pytest.raises(InputError, match="root or home"):
        check_output_folder(Path.home(), "evaluate", overwrite=True)
    (user / "empty").mkdir()
    check_output_folder(user / "empty", "evaluate")  # an empty folder is fine
    assert main(["evaluate", "--trials", "1", "--out", ".", "--overwrite"]) == 2
    assert (user / "data.csv").read_text() == "the user's data"


def test_a_failed_run_leaves_the_previous_output(tmp_path):
    out = _build(tmp_path / "out")
    with pytest.raises(RuntimeError), output_folder(out, "phantom", overwrite=True) as work:
        (work / "half.txt").write_text("half")
        raise RuntimeError("failed half way")
    assert sorted(p.name for p in out.iterdir()) == [MARKER_NAME, "a.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    with pytest.raises(RuntimeError), output_folder(tmp_path / "new", "phantom") as work:
        raise RuntimeError("failed at once")
    assert not (tmp_path / "new").exists()


@pytest.mark.slow  # end to end: real sockets or processes, seconds of wall clock
def test_a_killed_phantom_leaves_the_previous_one_and_its_temporary_is_cleaned(tmp_path):
    out = tmp_path / "ph"
    assert main(["phantom", "--out", str(out), "--levels", "L3", "--seed", "2"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # One level and its CT: the files take ~1 s to write, the window the kill lands in.
    cmd = [sys.executable, "-m", "workflow.cli", "phantom", "--out", str(out), "--overwrite"]
    cmd += ["--levels", "L2", "--ct"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".ph.spine-nav-*")) and time.monotonic() < deadline:
        time.sleep(0.05)  # until it is writing its temporary folder
    proc.kill()
    assert proc.wait() == -signal.SIGKILL  # killed while writing, not ended before
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the previous phantom
    # The next run removes the killed run's temporary folder (its marker: incomplete, dead pid).
    assert main(["phantom", "--out", str(out), "--levels", "L4", "--overwrite"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ph"]
    truth = json.loads((out / "truth.json").read_text())
    assert [lvl["level"] for lvl in truth["levels"]] == ["L4"]
    assert not list(out.glob("L3_*"))  # the old level is gone with the old phantom


def test_phantom_into_an_existing_phantom_needs_overwrite_and_never_mixes(tmp_path, capsys):
    out = tmp_path / "ph"
    assert main(["phantom", "--out", str(out), "--levels", "L2"]) == 0
    capsys.readouterr()
    assert main(["phantom", "--out", str(out), "--levels", "L5"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "L2_outer.stl").exists() and not (out / "L5_outer.stl").exists()


# ---- caches ---------------------------------------------------------------------------------


def test_a_corrupt_cache_entry_is_rebuilt_with_a_note(tmp_path, capsys):
    path = tmp_path / "entry.npy"
    built = []

    def build():
        built.append(1)
        return np.arange(6.0)

    def save(p, value):
        from common.files import atomic_write

        atomic_write(p, lambda f: np.save(f, value), binary=True)

    assert np.array_equal(load_or_build(path, np.load, build, save), np.arange(6.0))
    assert np.array_equal(load_or_build(path, np.load, build, save), np.arange(6.0))
    assert len(built) == 1  # the second time from the cache
    path.write_bytes(path.read_bytes()[:40])  # truncated
    capsys.readouterr()
    assert np.array_equal(load_or_build(path, np.load, build, save), np.arange(6.0))
    assert len(built) == 2 and "is corrupt" in capsys.readouterr().err
    assert np.array_equal(np.load(path), np.arange(6.0))  # rebuilt in place


@pytest.mark.slow  # the calibration poses and a phantom case built again (~8 CPU-s)
def test_corrupt_calibration_poses_and_phantom_entries_are_rebuilt(
    robot, capsys, tmp_path, monkeypatch
):
    from robot.learned_seed import cache_dir, robot_key
    from workflow.study.world import calibration_poses, phantom_case

    # A cache of its own: the run's cache is shared by the xdist workers, whose tests must
    # not read the garbage written here.
    monkeypatch.setenv("SPINE_NAV_CACHE", str(tmp_path / "cache"))
    good = calibration_poses(robot, 20)
    path = cache_dir() / f"optimal-poses-{robot_key(robot)}-20.npy"
    path.write_bytes(b"\x93NUMPY garbage")
    capsys.readouterr()
    np.testing.assert_array_equal(calibration_poses(robot, 20), good)
    assert "is corrupt" in capsys.readouterr().err
    case = phantom_case(3, ("L3",))
    (case.folder / "plan.json").write_text('{"format": "screw-plan/1", "trajec')  # truncated
    again = phantom_case(3, ("L3",))
    assert "is corrupt" in capsys.readouterr().err
    assert [t.name for t in again.plans] == [t.name for t in case.plans]


def test_a_truncated_learned_seed_is_refused_by_its_loader(tmp_path, robot):
    from robot.learned_seed import PACKAGED, _load, robot_key

    shipped = PACKAGED / f"fk-seed-{robot_key(robot)}.npz"
    bad = tmp_path / "seed.npz"
    bad.write_bytes(shipped.read_bytes()[:200])
    with pytest.raises(Exception):  # noqa: B017  any error: load_or_build rebuilds on it
        _load(bad)
    assert _load(shipped).weights  # the shipped one reads


# ---- children die with their parent ---------------------------------------------------------


def _gone(pid: int, seconds: float = 10.0) -> bool:
    import psutil

    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        time.sleep(0.1)
    return False


PARENT_OF_SERVER = """
import time
from workflow.meshcat_server import start_server
server = start_server()
print(server.process.pid, flush=True)
time.sleep(120)
"""

PARENT_OF_POOL = """
import concurrent.futures as cf, os, time
from common.processes import die_with_parent
pool = cf.ProcessPoolExecutor(2, initializer=die_with_parent, initargs=(os.getpid(),))
futures = [pool.submit(time.sleep, 120) for _ in range(2)]
time.sleep(1.0)
print(" ".join(str(p) for p in pool._processes), flush=True)
time.sleep(120)
"""


PARENT_OF_CLUSTER = """
import os, time
import psutil
from workflow.study.engine import _client
with _client(None, 2) as client:
    workers = client.run(os.getpid).values()
    nannies = [psutil.Process(p).ppid() for p in workers]
    print(" ".join(str(p) for p in [*workers, *nannies]), flush=True)
    time.sleep(120)
"""


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP])
@pytest.mark.parametrize(
    "script",
    [PARENT_OF_SERVER, PARENT_OF_POOL, PARENT_OF_CLUSTER],
    ids=["meshcat", "pool", "dask-cluster"],
)
def test_children_die_with_their_parent(sig, script):
    # The parent as a terminal starts it: hung up, it dies (a shell under nohup would hand it
    # SIGHUP ignored, and then it lives on by design).
    script = "import signal; signal.signal(signal.SIGHUP, signal.SIG_DFL)\n" + script
    parent = subprocess.Popen(  # its stderr: a killed pool's resource tracker complains there
        [sys.executable, "-c", script],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        children = [int(p) for p in parent.stdout.readline().split()]
        assert children
        os.kill(parent.pid, sig)
        parent.wait(timeout=10)
        assert all(_gone(pid) for pid in children)
    finally:
        parent.kill()
        parent.wait()
        parent.stdout.close()


def test_review_serve_stops_its_server_on_sighup(phantom_dir, tmp_path):
    import psutil

    from workflow.formats import write_review_data

    data = write_review_data(tmp_path / "review_data.json", ["L3"], [], str(phantom_dir[0]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "workflow.cli", "review", "--data", str(data), "--serve"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert "meshcat review at" in line
        servers = [c.pid for c in psutil.Process(proc.pid).children(recursive=True)]
        assert servers
        proc.send_signal(signal.SIGHUP)
        proc.wait(timeout=20)
        assert all(_gone(pid) for pid in servers)
        assert "Traceback" not in proc.stderr.read()
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_plan_caches_are_keyed_by_the_planners_code(tmp_path, monkeypatch):
    """Issue 24: the planned-phantom cache's key is a hash of the code the plans come from
    (reached transitively: sizing, margins, the tolerances) and the catalogue, so an edit to
    any of them rebuilds the cache; an edit elsewhere (calibration) does not."""
    import common.cache as cache
    from workflow.study.world import planned_phantom_code

    reached = cache.code_modules(("phantoms.spine", "navigation.planning.autoplan"))
    assert {
        "navigation.planning.sizing",
        "navigation.planning.margins",
        "navigation.tolerances",
    } <= set(reached)
    assert {"phantoms.vertebra", "navigation.formats.catalogue"} <= set(reached)
    assert not any(m.startswith(("calibration.", "workflow.")) for m in reached)
    before = planned_phantom_code()
    real = cache._module_file

    def edited(target: str):
        def module_file(name: str):
            path = real(name)
            if name != target:
                return path
            copy = tmp_path / f"{name}.py"
            copy.write_bytes(path.read_bytes() + b"\n# an edit\n")
            return copy

        return module_file

    monkeypatch.setattr(cache, "_module_file", edited("navigation.tolerances"))
    assert planned_phantom_code() != before
    monkeypatch.setattr(cache, "_module_file", edited("calibration.identify"))
    assert planned_phantom_code() == before
