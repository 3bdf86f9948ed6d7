"""Processes that end with the command that started them, whatever ends it.

A command's helpers (the meshcat server, the planning and drawing workers) must not outlive
it: a meshcat server left listening, or a worker blocked forever on a queue nobody feeds, is a
leak a workstation pays for until it reboots. The parent cannot clean up after SIGKILL, so each
child watches its parent itself, two ways:

- Linux's parent-death signal (``prctl(PR_SET_PDEATHSIG, SIGKILL)``, through ctypes: the
  standard library has no binding and no well-kept package offers just this), delivered by the
  kernel the moment the parent dies;
- a daemon thread that polls ``os.getppid()`` (the parent's death re-parents the child), for
  other platforms and for the race where the parent died before the signal was armed.

In the parent, :func:`terminate_as_interrupt` turns SIGTERM and SIGHUP (a closed terminal) into
an interrupt, so the ``finally`` blocks that stop children and remove temporary outputs run.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

PR_SET_PDEATHSIG = 1  # linux/prctl.h
POLL_S = 0.25


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread so that cleanup runs."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def die_with_parent(parent_pid: int) -> None:
    """Make this (child) process exit when the process ``parent_pid`` dies, by any signal.

    Call it first thing in the child (a pool's ``initializer``, a server's ``main``).
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(POLL_S)
        os._exit(1)  # the parent is gone: no one reads what this process would produce

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def child_pool(workers: int, modules: tuple[str, ...] = ()):
    """A process pool whose workers end with this process (:func:`die_with_parent`), started
    by ``spawn``, not ``fork``: a forked child inherits the parent's threads' state (numba's
    parallel threading layer once a DRR has run, open3d's pools), and a fork of a process that
    ran a numba parallel kernel interrupts the child's own kernels. Each worker imports
    ``modules`` when it starts (its start-up paid before its first job)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    return cf.ProcessPoolExecutor(
        workers,
        mp_context=mp.get_context("spawn"),
        initializer=_child_start,
        initargs=(os.getpid(), tuple(modules)),
    )


def _child_start(parent_pid: int, modules: tuple[str, ...]) -> None:
    """A lane's child: end with the parent, then import ``modules`` (its start-up, paid while
    the parent still prepares the jobs)."""
    import importlib

    die_with_parent(parent_pid)
    for name in modules:
        importlib.import_module(name)


def _ready() -> None:
    """A no-op job: submitting it starts a pool's child (a spawned pool starts them on demand)."""


class Lanes:
    """This process and up to ``workers - 1`` child processes (:func:`die_with_parent`,
    spawned) that share one list of jobs: each lane takes the next job when it is done with
    its last, so no lane waits while another has work queued. This process is a lane itself:
    it has imported what the jobs need, so it plans from the first moment, while the children
    start; one child fewer than lanes saves a start-up (a spawned child imports everything
    again).

    The children are started when the object is made, and import ``modules`` then (the
    modules of the function they will run), so their start-up overlaps whatever this process
    does before :meth:`map`. No child where one would not pay or cannot be had (one lane, one
    core, or inside a daemon process such as a Dask worker, which may not start children).
    Use it as a context manager: leaving it ends the children, after their current job, or at
    once when an exception leaves it.
    """

    def __init__(self, workers: int = 2, modules: tuple[str, ...] = ()) -> None:
        import multiprocessing as mp

        self.children = max(min(os.cpu_count() or 1, workers) - 1, 0)
        if mp.current_process().daemon:
            self.children = 0
        self._pool, self._started = None, []
        if self.children > 0:
            self._pool = child_pool(self.children, modules)
            before = set(mp.active_children())
            for _ in range(self.children):  # each submit starts one child (none is idle yet)
                self._pool.submit(_ready)
            self._started = [p for p in mp.active_children() if p not in before]

    def __enter__(self) -> Lanes:
        return self

    def __exit__(self, exc_type: type | None, *_: object) -> None:
        if self._pool is None:
            return
        if exc_type is not None:  # bad input or an interrupt: what the children do is moot,
            for child in self._started:  # and an error is not kept waiting for their imports
                child.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def map(self, fn: Callable[[Any], Any], jobs: list) -> list:
        """``[fn(job) for job in jobs]``, the jobs taken in their order by this process and
        the children; the results in the jobs' order. ``fn`` and the jobs must pickle. A job
        that raises stops the taking of new ones; once the running ones are done, the error
        of the first job (in the list) that failed is raised: the one a serial run raises,
        since every job before it was taken and has run."""
        results: list = [None] * len(jobs)
        failed: dict[int, Exception] = {}
        lock, taken, stop = threading.Lock(), iter(range(len(jobs))), threading.Event()

        def take() -> int | None:
            with lock:
                return None if failed or stop.is_set() else next(taken, None)

        def lane(run: Callable[[Any], Any]) -> None:
            while (k := take()) is not None:
                try:
                    results[k] = run(jobs[k])
                except Exception as exc:  # raised below, once the running jobs are done
                    with lock:
                        failed[k] = exc

        pool = self._pool
        feeders = [
            threading.Thread(
                target=lane, args=(lambda job: pool.submit(fn, job).result(),), daemon=True
            )
            for _ in range(self.children if len(jobs) > 1 else 0)
        ]
        for t in feeders:
            t.start()
        try:
            lane(fn)  # this process's own lane
        except BaseException:  # an interrupt (Terminated): the children take nothing more
            stop.set()
            raise
        for t in feeders:
            t.join()
        if failed:
            raise failed[min(failed)]
        return results


def parallel_map(fn: Callable[[Any], Any], jobs: list, workers: int = 2) -> list:
    """``[fn(job) for job in jobs]`` in up to ``workers`` lanes (:class:`Lanes`: this process
    and ``workers - 1`` children, no more than the cores or the jobs), each child ending with
    this one; in this process alone where a child would not pay or cannot be had. ``fn`` and
    the jobs must pickle; the results come back in order."""
    with Lanes(min(workers, len(jobs))) as lanes:
        return lanes.map(fn, jobs)


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise :class:`Terminated` in the main thread
    (handlers restored after; a no-op outside the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_terminated(signum: int, _frame: object) -> None:
        raise Terminated(signum)

    wanted = [signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    previous = {s: signal.signal(s, raise_terminated) for s in wanted}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
