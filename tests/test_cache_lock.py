"""A cache entry two processes need at once is built once (common.cache.building): the
second waits on the first's lock and reads what it wrote; the lock goes with its holder."""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

import numpy as np

from common.cache import load_or_build


def _entry(path: str, builds: str, started, release, result: str) -> None:
    """``load_or_build`` of ``path`` whose build says it started, then waits for ``release``;
    each build appends a line to ``builds``; the entry's sum written to ``result``."""

    def build() -> np.ndarray:
        with open(builds, "a") as f:
            f.write("built\n")
        started.set()
        assert release.wait(120)
        return np.arange(4.0)

    def save(p: Path, value: np.ndarray) -> None:
        tmp = p.with_name(p.name + ".tmp.npy")
        np.save(tmp, value)
        tmp.rename(p)

    Path(result).write_text(str(load_or_build(Path(path), np.load, build, save).sum()))


def _waits_on_a_lock(pid: int) -> bool:
    """Whether process ``pid`` waits on an flock (a blocked request: ``->`` in /proc/locks)."""
    lines = Path("/proc/locks").read_text().splitlines()
    return any("->" in line and "FLOCK" in line and f" {pid} " in line for line in lines)


def test_two_processes_needing_one_entry_build_it_once(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    path, builds = tmp_path / "cache" / "entry.npy", tmp_path / "builds.txt"
    started, release, unused = ctx.Event(), ctx.Event(), ctx.Event()  # kept until joined
    args = (str(path), str(builds))
    first = ctx.Process(target=_entry, args=(*args, started, release, str(tmp_path / "1")))
    second = ctx.Process(target=_entry, args=(*args, unused, release, str(tmp_path / "2")))
    first.start()
    assert started.wait(120)  # the first holds the lock, building
    second.start()
    deadline = time.monotonic() + 120
    while not _waits_on_a_lock(second.pid):  # the second blocked on the first's lock
        assert time.monotonic() < deadline and second.exitcode is None
        time.sleep(0.01)
    release.set()
    for p in (first, second):
        p.join(120)
        assert p.exitcode == 0
    assert (tmp_path / "1").read_text() == (tmp_path / "2").read_text() == "6.0"
    assert builds.read_text() == "built\n"  # once: the second read the first's entry
    assert np.array_equal(np.load(path), np.arange(4.0))
