"""The accuracy study's engine: trials as Dask tasks, on a local cluster or an existing one.

A trial is a pure function of ``(seed, phantoms, trial)`` (its random stream is seeded from
them), so the study's rows are the same whatever runs them: this process (``workers=1``), a
local cluster of worker processes (dask.distributed's ``LocalCluster``, the default) or a
cluster the user points at (``scheduler="tcp://host:8786"``). Rows are gathered per trial and
put in trial order; a task whose worker dies is re-run by the scheduler on another worker and
its rows still arrive once.

Each worker process loads the world it needs once (phantoms with their plans, calibration
poses) from the disk cache of :mod:`workflow.study.world`, building what is missing (a remote
worker builds the same phantoms from the same seeds).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from common.errors import InputError, SpineNavError
from navigation.tolerances import TOL
from phantoms.error_sources import ErrorSources
from workflow.study.evaluation import run_trial
from workflow.study.results import ScrewResult, refused_trial

CONNECT_TIMEOUT_S = 5.0  # an unreachable scheduler is reported within this (and a margin)
HTTP_ANY_PORT = "127.0.0.1:0"  # our own cluster's Dask HTTP (health) server: loopback, any port
_WORLD: dict = {}


class SchedulerError(SpineNavError):
    """The Dask scheduler cannot be reached or lost every worker."""


def trial_seed(seed: int, trial: int) -> int:
    """The random seed of one trial (its as-built robot, tracker, registration and placement)."""
    return seed * 10_000 + trial


def world_for(
    seed: int,
    phantoms: int,
    say: Callable[[str], None] | None = None,
    segmentation_mm: float | None = None,
    margin_mm: float = TOL.margin_mm,
) -> dict:
    """The nominal robot, phantom cases (planned on a segmentation of ``segmentation_mm`` RMS
    with ``margin_mm``) and calibration poses, built (or read from the disk cache) once per
    process; ``say`` reports the steps."""
    from robot.default import default_robot
    from workflow.study.world import calibration_poses, phantom_case

    if segmentation_mm is None:
        segmentation_mm = ErrorSources().segmentation_mm
    key = (seed, phantoms, segmentation_mm, margin_mm)
    if key not in _WORLD:
        say = say or (lambda m: None)
        nominal = default_robot()
        say("preparing phantoms and plans (cached after the first run)")
        cases = [
            phantom_case(
                seed * 100 + k, progress=say, segmentation_mm=segmentation_mm, margin_mm=margin_mm
            )
            for k in range(phantoms)
        ]
        say("preparing observability-optimal calibration poses (cached)")
        _WORLD.clear()
        _WORLD[key] = {"nominal": nominal, "cases": cases, "poses": calibration_poses(nominal)}
    return _WORLD[key]


def run_one_trial(
    seed: int,
    phantoms: int,
    trial: int,
    sources: ErrorSources | None = None,
    margin_mm: float = TOL.margin_mm,
    registration: str = "fiducial",
) -> list[ScrewResult]:
    """Every screw of one trial, in the three arms (a Dask task; also run in-process), in the
    world of ``sources`` (the default :class:`ErrorSources` unless given), the phantoms
    planned with ``margin_mm``, the patient registered by ``registration`` (``fiducial`` or
    ``2d3d``: :func:`workflow.study.evaluation.run_trial`).

    A calibration the fit check refuses refuses the whole trial (every screw
    ``refused-by-check``); nothing a trial meets ends the study.
    """
    from workflow.study.world import robot_case

    sources = sources or ErrorSources()
    unmodeled = sources.unmodeled()
    w = world_for(seed, phantoms, None, sources.segmentation_mm, margin_mm)
    case = w["cases"][trial % len(w["cases"])]
    with tempfile.TemporaryDirectory() as tmp:
        try:
            robot = robot_case(
                w["nominal"], trial_seed(seed, trial), w["poses"], Path(tmp), unmodeled
            )
        except SpineNavError as exc:
            return refused_trial(trial, case, f"calibration: {' '.join(str(exc).split())}")
    return run_trial(
        trial,
        w["nominal"],
        case,
        robot,
        seed=trial_seed(seed, trial),
        sources=sources,
        margin_mm=margin_mm,
        registration=registration,
    )


def check_address(address: str) -> str:
    """A scheduler address as Dask takes it: ``tcp://host:port`` (``host:port`` accepted)."""
    from distributed.comm import parse_address

    text = address if "://" in address else f"tcp://{address}"
    try:
        scheme, loc = parse_address(text)
        host, _, port = loc.rpartition(":")
        if scheme not in ("tcp", "tls", "ws", "wss", "inproc") or not host or not port.isdigit():
            raise ValueError
    except ValueError:
        raise InputError(
            "--scheduler", "scheduler", "an address like tcp://host:8786", repr(address)
        ) from None
    return text


def probe_scheduler(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse, within ``timeout_s``, a ``tcp://`` address where no Dask scheduler answers.

    A Dask listener greets every connection with its handshake (a message framed as
    ``uint64 total bytes, uint64 frame count, frame sizes...``) before the client says
    anything; an HTTP server, or anything else, sends nothing or something else, and Dask's
    own connect would wait on it for minutes. Other schemes (tls, ws) are left to Dask.

    Raises
    ------
    SchedulerError
        Nothing listens, nothing answers, or the answer is not a Dask handshake.
    """
    import socket
    import struct

    scheme, _, location = address.partition("://")
    if scheme != "tcp":
        return
    host, _, port = location.rpartition(":")
    deadline = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s)
    except OSError as exc:  # refused, unreachable, or no answer to the connection itself
        raise SchedulerError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    greeting = b""
    with sock:
        while len(greeting) < 16 and time.monotonic() < deadline:
            sock.settimeout(max(deadline - time.monotonic(), 0.01))
            try:
                chunk = sock.recv(16 - len(greeting))
            except OSError:  # the time is up (or the peer reset): judge what came
                break
            if not chunk:
                break
            greeting += chunk
    if not greeting:
        raise SchedulerError(
            f"{address} accepts connections but sends no Dask handshake within "
            f"{timeout_s:g} s: not a Dask scheduler (an HTTP server? another service?)"
        )
    total, frames = struct.unpack("<QQ", greeting.ljust(16, b"\0"))
    if len(greeting) < 16 or not (0 < frames < 64 and 8 * (frames + 1) <= total < 2**24):
        shown = greeting[:12].decode("ascii", "replace")
        raise SchedulerError(f"{address} answers, but not as a Dask scheduler (it sent {shown!r})")


@contextlib.contextmanager
def _client(scheduler: str | None, workers: int) -> Iterator[object]:
    """A Dask client of the given scheduler, or of a local cluster of ``workers`` processes
    (one thread each, loopback only, no dashboard, no fixed port: a user's own Dask on 8786 or
    8787 is left alone)."""
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler is not None:
        address = check_address(scheduler)
        probe_scheduler(address)
        try:
            client = Client(address, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            first = " ".join(str(exc).split())
            raise SchedulerError(f"cannot reach the Dask scheduler at {address}: {first}") from None
        with client:
            yield client
        return
    with (
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            scheduler_port=0,
            dashboard_address=None,
            # The scheduler serves its health routes over HTTP even with the dashboard off, on
            # 8787 unless told otherwise (and then warns when that port is taken): port 0.
            scheduler_kwargs={"dashboard_address": HTTP_ANY_PORT},
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


class Engine:
    """Runs trials: in this process (``client is None``) or through a Dask client."""

    def __init__(self, client: object | None, name: str):
        self.client = client
        self.name = name

    @property
    def workers(self) -> int:
        if self.client is None:
            return 1
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def run(
        self,
        seed: int,
        phantoms: int,
        trials: int,
        on_trial: Callable[[int, int], None] | None = None,
        margin_mm: float = TOL.margin_mm,
        registration: str = "fiducial",
    ) -> list[ScrewResult]:
        """All rows of ``trials`` trials, in trial order (phantoms planned with ``margin_mm``,
        patients registered by ``registration``); ``on_trial(done, total)`` as trials finish."""
        done: dict[int, list[ScrewResult]] = {}
        tick = on_trial or (lambda done, total: None)
        if self.client is None:
            for trial in range(trials):
                done[trial] = run_one_trial(seed, phantoms, trial, None, margin_mm, registration)
                tick(len(done), trials)
            return [r for t in range(trials) for r in done[t]]
        from distributed import CancelledError, KilledWorker, as_completed

        if self.workers == 0:
            raise SchedulerError(f"the Dask scheduler ({self.name}) has no workers")
        futures = [
            self.client.submit(
                run_one_trial,
                seed,
                phantoms,
                t,
                None,
                margin_mm,
                registration,
                key=f"spine-nav-trial-{seed}-{phantoms}-{margin_mm:g}-{registration}-{t}",
            )
            for t in range(trials)
        ]
        index = {f.key: t for t, f in enumerate(futures)}
        try:
            for future, rows in as_completed(futures, with_results=True):
                done[index[future.key]] = rows
                tick(len(done), trials)
        except (KilledWorker, CancelledError, OSError) as exc:
            # KilledWorker: the task took down every worker it was tried on (allowed-failures).
            name = type(exc).__name__
            raise SchedulerError(f"the cluster lost the study ({name}: {exc})") from None
        return [r for t in range(trials) for r in done[t]]


@contextlib.contextmanager
def study_engine(scheduler: str | None, workers: int | None, trials: int) -> Iterator[Engine]:
    """The engine of a study: an existing Dask scheduler (connected at once: an unreachable
    one fails within ``CONNECT_TIMEOUT_S``), else a local cluster of ``workers`` processes
    (default: this machine's cores, at most one per trial), or this process (``workers=1``)."""
    if scheduler is None:
        workers = workers or max(1, min(os.cpu_count() or 1, trials))
        if workers == 1:
            yield Engine(None, "in-process")
            return
    with _client(scheduler, workers or 1) as client:
        yield Engine(client, "dask scheduler" if scheduler else "dask local cluster")


@contextlib.contextmanager
def dask_processes(workers: int = 2) -> Iterator[tuple[str, list]]:
    """A ``dask scheduler`` and ``workers`` ``dask worker`` processes on 127.0.0.1, as a
    cluster is run by hand (each its own process group, no nanny: a killed worker stays dead).
    Yields the scheduler's address and the worker processes; stops them all on exit."""
    import signal
    import socket
    import subprocess

    from distributed import Client

    dask = str(Path(sys.executable).parent / "dask")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "start_new_session": True}
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"]
            + ["--dashboard-address", HTTP_ANY_PORT],
            **quiet,
        )
    ]
    try:
        procs += [
            subprocess.Popen(
                [dask, "worker", address, "--nthreads", "1", "--no-nanny", "--host", "127.0.0.1"]
                + ["--no-dashboard", "--dashboard-address", HTTP_ANY_PORT],
                **quiet,
            )
            for _ in range(workers)
        ]
        with Client(address, timeout=20) as client:
            client.wait_for_workers(workers, timeout=60)
        yield address, procs[1:]
    finally:
        for p in procs[::-1]:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
