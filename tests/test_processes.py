"""Child processes of a command: a pool started after a numba parallel kernel ran in the parent
still runs its own kernels (a forked child inherits the parent's threading layer half-alive:
the demo's C-arm stage was 'interrupted' whenever a DRR had been rendered before it)."""

from __future__ import annotations

import numpy as np
import pytest

from common.processes import child_pool, parallel_map


def _render(seed: int) -> float:
    from navigation.imaging.carm import CArm, attenuation, render_drr, shot_at

    rng = np.random.default_rng(seed)
    hu = rng.uniform(-1000, 1500, (24, 24, 24)).astype(np.float32)
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    shot = shot_at(CArm(pixels=32), "ap", np.array([-12.0, -12.0, 12.0]))
    return float(np.sum(render_drr(attenuation(hu), affine, shot, [])))


def test_a_pool_after_a_parallel_kernel_runs_its_own_kernels():
    here = _render(3)  # the parent's threading layer is up
    with child_pool(1) as pool:
        there = pool.submit(_render, 3).result(timeout=300)
    assert there == here
    assert parallel_map(_render, [1, 2], workers=2) == [_render(1), _render(2)]


def _square_or_fail(job: tuple[int, int | None]) -> int:
    """``k * k``, or a ValueError naming ``k`` when ``k`` is the job that must fail."""
    k, bad = job
    if k == bad:
        raise ValueError(f"job {k}")
    return k * k


def _pid(_job: int) -> int:
    import os
    import time

    time.sleep(0.05)  # long enough that both lanes take some of the jobs
    return os.getpid()


def test_lanes_share_the_jobs_and_keep_their_order():
    import os

    from common.processes import Lanes

    with Lanes(2, modules=("numpy",)) as lanes:
        assert lanes.children == min(os.cpu_count() or 1, 2) - 1
        assert lanes.map(_square_or_fail, [(k, None) for k in range(9)]) == [
            k * k for k in range(9)
        ]
        pids = lanes.map(_pid, list(range(40)))
    if (os.cpu_count() or 1) > 1:
        assert os.getpid() in pids and len(set(pids)) == 2  # this process and one child


def test_lanes_raise_the_first_failing_job_as_a_serial_run_does():
    import pytest

    from common.processes import Lanes

    for bad in (0, 3, 8):
        with Lanes(2) as lanes, pytest.raises(ValueError, match=f"job {bad}$"):
            lanes.map(_square_or_fail, [(k, bad) for k in range(9)])
    assert parallel_map(_square_or_fail, [(5, None)]) == [25]  # one job: no child
    assert parallel_map(_square_or_fail, []) == []


def test_an_error_in_the_block_ends_the_children_at_once():
    """Bad input found after the children were started (an unreadable map): they are ended,
    not waited for, and nothing of them is left running."""
    import pytest

    from common.processes import Lanes

    with pytest.raises(ValueError, match="bad map"), Lanes(2, modules=("numpy",)) as lanes:
        raise ValueError("bad map")
    assert not any(child.is_alive() for child in lanes._started)


# Three fresh Pythons (the test process has threads of its own, and a process that has run
# lanes may still hold one of their threads for a moment: then it spawns, which is safe, but
# not what each part checks).
_FORK_START = """
import os, signal, sys, threading
from common.processes import Lanes, fork_is_safe, terminate_as_interrupt
from tests.test_processes import _pid, _square_or_fail

import numpy, scipy.ndimage, cv2  # three OpenBLAS pools
assert fork_is_safe(), "a fresh process holds only the BLAS pools"
"""
_FORKED = {
    "order": """
with Lanes(2, modules=("numpy",), fork=True) as lanes:
    assert lanes.start_method == "fork"
    assert lanes.map(_square_or_fail, [(k, None) for k in range(9)]) == [k * k for k in range(9)]
    pids = lanes.map(_pid, list(range(40)))
assert os.getpid() in pids and len(set(pids)) == 2, pids
""",
    "sigterm": """
try:
    with terminate_as_interrupt(), Lanes(2, fork=True) as lanes:
        assert lanes.start_method == "fork"
        raise ValueError("bad map")
except ValueError:
    pass
for child in lanes._started:  # SIGTERM ends a forked child (not the parent's handler)
    child.join(timeout=60)
    assert child.exitcode == -signal.SIGTERM, child.exitcode
""",
    "thread": """
stop = threading.Event()
other = threading.Thread(target=stop.wait, daemon=True)
other.start()
assert not fork_is_safe(), "a thread of this process's own"
with Lanes(2, fork=True) as lanes:
    assert lanes.start_method == "spawn"
    assert lanes.map(_square_or_fail, [(k, None) for k in range(3)]) == [0, 1, 4]
stop.set()
other.join()
""",
}


@pytest.mark.parametrize("part", sorted(_FORKED))
def test_lanes_fork_where_safe_and_spawn_otherwise(part):
    """``fork=True``: a fresh process (only the BLAS libraries' idle pools) forks its child,
    which keeps the order (``order``) and ends on SIGTERM although the parent turned SIGTERM
    into an exception (``sigterm``); with a thread of the process's own it spawns instead
    (``thread``). Each part in a fresh Python."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    if not sys.platform.startswith("linux") or (os.cpu_count() or 1) < 2:
        return
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    r = subprocess.run(
        [sys.executable, "-c", _FORK_START + _FORKED[part] + 'print("ok")\n'],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def _input_error(k: int) -> int:
    from common.errors import InputError

    if k == 1:
        raise InputError("shot.png", "image", "a shot of its CT", "0.12")
    return k


def test_an_input_error_raised_in_a_child_comes_back_whole():
    """An InputError raised in a child comes back with its fields (it pickles), as a serial
    run raises it."""
    import pickle

    import pytest

    from common.errors import InputError
    from common.processes import Lanes

    error = pickle.loads(pickle.dumps(InputError("a.json", "P", "a (3, 4) matrix", "[]")))
    assert (error.source, error.field, error.expected, error.got) == (
        "a.json",
        "P",
        "a (3, 4) matrix",
        "[]",
    )
    assert str(error) == "a.json: P: expected a (3, 4) matrix, got []"
    expected = r"^shot\.png: image: expected a shot of its CT"
    with Lanes(2) as lanes, pytest.raises(InputError, match=expected):
        lanes.map(_input_error, [0, 1, 2, 3])
    with child_pool(1) as pool, pytest.raises(InputError) as raised:
        pool.submit(_input_error, 1).result(timeout=300)
    assert raised.value.field == "image" and raised.value.got == "0.12"
