"""A small world for the live-navigation tests: the files ``spine-nav navigate`` and
``spine-nav tracker-sim`` read, laid out as a demo output folder."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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
    """``tracker-sim``'s stream on a free loopback port, in a thread."""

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
        from workflow.igtl_link import BroadcastServer

        self.faults = tuple(Fault.parse(f) for f in faults)
        self.stream = TrackerStream(World.from_folder(world), seed, self.faults)
        self.server = BroadcastServer("127.0.0.1", port, "--port")
        self.port = self.server.port
        self.ready = threading.Event()
        self.result: dict = {}
        self.thread = threading.Thread(target=self._run, args=(seconds, rate), daemon=True)

    def _run(self, seconds: float, rate: float) -> None:
        from workflow.tracker_sim import serve_stream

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
        self.ready.wait(10)
        return self

    def __exit__(self, *exc) -> None:
        self.thread.join(30)


def run_navigate(args: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``spine-nav navigate ...`` as a user runs it (its own process)."""
    return subprocess.run(
        [sys.executable, "-m", "workflow.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
