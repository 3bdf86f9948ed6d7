"""A small world for the live-navigation tests: the files ``spine-nav navigate`` and
``spine-nav tracker-sim`` read, laid out as a demo output folder; and the peers a live test
runs against it, each waited on by what it says or sends (never by the clock: a busy machine
takes seconds to start a process)."""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# A liveness guard for a wait on a loaded machine (minutes of CPU starvation are seen there),
# never how long something takes.
DEADLINE_S = 180.0


def wait_until(condition: Callable[[], object], what: str, deadline_s: float = DEADLINE_S):
    """``condition()``'s first true value, polled every 10 ms; an AssertionError naming
    ``what`` when the deadline passes first."""
    deadline = time.monotonic() + deadline_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {deadline_s:g} s: {what}")
        time.sleep(0.01)


def world_folder(phantom: Path, folder: Path) -> Path:
    """A demo-like folder on the phantom (:func:`phantoms.tracker_stream.write_world`)."""
    from phantoms.tracker_stream import write_world

    return write_world(phantom, folder)


def navigate_args(world: Path, *extra: str) -> list[str]:
    return [
        "navigate",
        "--plan", str(world / "plan.json"),
        "--registration", str(world / "registration.json"),
        "--tool", str(world / "tool.json"),
        "--pointer", str(world / "pointer.json"),
        *extra,
    ]  # fmt: skip


class SimulatedTracker:
    """``tracker-sim``'s stream on a free loopback port, in a thread. Its script's clock (the
    faults' times, ``seconds``) starts when the first client has connected, so a session
    sees the whole script however long it took to start."""

    def __init__(
        self,
        world: Path,
        seconds: float,
        faults=(),
        rate: float = 60.0,
        seed=0,
        port: int = 0,
        wait_for_client: float | None = None,
    ):
        """``wait_for_client`` (s): the script starts when the first client connects (a
        session's start-up time, seconds on a busy machine, does not eat into it)."""
        self.wait_for_client = wait_for_client
        from phantoms.tracker_stream import Fault, TrackerStream, World
        from workflow.live.igtl_link import BroadcastServer

        self.faults = tuple(Fault.parse(f) for f in faults)
        self.stream = TrackerStream(World.from_folder(world), seed, self.faults)
        self.server = BroadcastServer("127.0.0.1", port, "--port")  # listening from here on
        self.port = self.server.port
        self.ready = threading.Event()  # streaming
        self.result: dict = {}
        self.thread = threading.Thread(target=self._run, args=(seconds, rate), daemon=True)

    def _run(self, seconds: float, rate: float) -> None:
        from workflow.live.tracker_sim import serve_stream

        deadline = time.monotonic() + DEADLINE_S
        while not self.server.peers and time.monotonic() < deadline:
            self.server.accept()
            time.sleep(0.01)
        self.result = serve_stream(
            self.stream,
            self.server,
            rate,
            seconds,
            self.faults,
            started=self.ready.set,
            wait_for_client=self.wait_for_client,
        )

    def __enter__(self) -> SimulatedTracker:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.thread.join(DEADLINE_S)


def run_navigate(args: list[str], timeout: float = DEADLINE_S) -> subprocess.CompletedProcess:
    """``spine-nav navigate ...`` as a user runs it (its own process), to its end."""
    return subprocess.run(
        [sys.executable, "-m", "workflow.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


class Navigate:
    """``spine-nav navigate ...`` in its own process, running until :meth:`stop` (Ctrl-C, as
    a user ends a session): started once it prints its ``Ctrl-C stops`` line, which names the
    viewers' address."""

    def __init__(self, args: list[str]):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "workflow.cli", *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self.started = threading.Event()
        self.readers = [
            threading.Thread(target=self._read, args=(self.proc.stdout, self.out), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stderr, self.err), daemon=True),
        ]
        for r in self.readers:
            r.start()

    def _read(self, pipe, lines: list[str]) -> None:
        for line in pipe:
            lines.append(line)
            if "Ctrl-C stops" in line:
                self.started.set()

    def wait_started(self) -> int:
        """Wait for the session's start; returns the viewers' port."""
        wait_until(
            lambda: self.started.is_set() or self.proc.poll() is not None,
            "navigate started",
        )
        assert self.started.is_set(), f"navigate ended: {''.join(self.err)}"
        line = next(x for x in self.out if "Ctrl-C stops" in x)
        return int(re.search(r"viewers on \S+:(\d+)", line).group(1))

    def stop(self) -> subprocess.CompletedProcess:
        """Ctrl-C, then its end (stdout and stderr whole)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            code = self.proc.wait(DEADLINE_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"navigate did not end on Ctrl-C: {self._stacks()}")
        self._close()
        return subprocess.CompletedProcess(
            self.proc.args, code, "".join(self.out), "".join(self.err)
        )

    def _stacks(self) -> str:
        """Its threads' stacks (SIGUSR1: faulthandler, with SPINE_NAV_DEBUG, written at once
        from the signal handler), then it killed and its stderr and stdout read to their end:
        their last lines."""
        before = len(self.err)
        self.proc.send_signal(signal.SIGUSR1)
        with contextlib.suppress(AssertionError):
            wait_until(lambda: len(self.err) > before, "navigate's stacks", 10.0)
        self.proc.kill()
        self.proc.wait()
        self._close()
        return "".join(self.err[-60:]) + " | stdout: " + "".join(self.out[-5:])

    def _close(self) -> None:
        for r in self.readers:
            r.join(DEADLINE_S)
        self.proc.stdout.close()
        self.proc.stderr.close()

    def __enter__(self) -> Navigate:
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:  # the test failed before stopping it
            self.proc.kill()
            self.proc.wait()
            self._close()


class Viewer:
    """pyigtl's own client on a session's viewer port (a real OpenIGTLink peer)."""

    def __init__(self, port: int):
        import pyigtl

        self.client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        # pyigtl's client reads with a 10 ms socket timeout and drops the part of a header it
        # has when the timeout falls inside it (lassoan/pyigtl#16; OpenIGTLinkIO#65): the rest
        # of the stream is then read out of step and no message completes again. A session's
        # non-blocking sends split a message anywhere when the viewer falls behind (a loaded
        # machine), its rest following a loop period later: with a second's timeout pyigtl
        # keeps its framing. The client is pyigtl's own still; only its socket waits longer.
        # 10 s, not 1: on a machine at load average 20 a message's rest can follow its start by
        # more than a second. A socket that times out at the end of a stream costs nothing (a
        # session closing its end wakes the read at once).
        wait_until(
            lambda: self.client.is_connected() and self.client.socket is not None,
            "pyigtl's client connected",
        )
        self.client.socket.settimeout(10.0)

    def status_when(self, condition: Callable[[dict], bool], what: str) -> dict:
        """The first ``NavigationStatus`` received from now on for which ``condition`` holds."""

        def latest() -> dict | None:
            message = self.client.wait_for_message("NavigationStatus", timeout=0)
            status = json.loads(message.string) if message is not None else None
            return status if status is not None and condition(status) else None

        return wait_until(latest, what)

    def message(self, device: str):
        """The latest message of ``device`` (waited for)."""
        return wait_until(lambda: self.client.wait_for_message(device, timeout=0), device)

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        # pyigtl's stop() waits, without a deadline, for its thread, which keeps reading while
        # a session still streams (a test that failed before stopping its session): stopped
        # within the deadline, else left to die with the process, so a failure is reported,
        # never a hang.
        stopper = threading.Thread(target=self.client.stop, daemon=True)
        stopper.start()
        stopper.join(DEADLINE_S)
