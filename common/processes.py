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


def child_pool(workers: int):
    """A process pool whose workers end with this process (:func:`die_with_parent`), started
    by ``spawn``, not ``fork``: a forked child inherits the parent's threads' state (numba's
    parallel threading layer once a DRR has run, open3d's pools), and a fork of a process that
    ran a numba parallel kernel interrupts the child's own kernels."""
    import concurrent.futures as cf
    import multiprocessing as mp

    return cf.ProcessPoolExecutor(
        workers,
        mp_context=mp.get_context("spawn"),
        initializer=die_with_parent,
        initargs=(os.getpid(),),
    )


def parallel_map(fn: Callable[[Any], Any], jobs: list, workers: int = 2) -> list:
    """``[fn(job) for job in jobs]`` in up to ``workers`` processes (no more than the cores or
    the jobs), each ending with this one; in this process where one would not pay or cannot
    be had (one job, one core, or inside a daemon process such as a Dask worker, which may not
    start children). ``fn`` and the jobs must pickle; the results come back in order."""
    import multiprocessing as mp

    n = min(os.cpu_count() or 1, len(jobs), workers)
    if n <= 1 or mp.current_process().daemon:
        return [fn(job) for job in jobs]
    with child_pool(n) as pool:
        return list(pool.map(fn, jobs))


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
