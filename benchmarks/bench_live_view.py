"""``navigate --view`` (issue 34): how often the browser's scene is updated, and what the view
costs the session's loop.

A session (:class:`workflow.live.session.Session`, the one ``navigate`` runs) is fed the tracker
frames of the bench world at 60 Hz (``tracker-sim``'s stream, in this process) for
``SECONDS``; the live view (:class:`workflow.live.view.LiveView`, its own thread and its own
meshcat server process) is watched by a meshcat client of our own (:class:`SceneClient`: the
page's protocol, msgpack commands over the server's websocket), which counts the tube's
``set_transform`` commands it receives. The peer: the same session without the view, side by
side in one run (each status's ``Session.handle`` time, view included: the loop's cost).
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.common import print_table

SECONDS = float(os.environ.get("SPINE_NAV_VIEW_S", 10.0))
RATE_HZ = 60.0
TUBE_PATH = "/meshcat/review/live/tube"


class SceneClient(threading.Thread):
    """A meshcat client on a view's server: every command it receives decoded (``umsgpack``,
    meshcat's own encoding); the tube's ``set_transform`` commands counted with their
    receipt times (monotonic, s). It ends when the server closes the connection."""

    def __init__(self, web_url: str) -> None:
        super().__init__(daemon=True)
        host = web_url.split("//", 1)[1].split("/", 1)[0]
        self.url = f"ws://{host}/"
        self.received: list[float] = []
        self.commands = 0
        self.connected = threading.Event()
        self.changed = threading.Condition()
        self.error: str | None = None

    def run(self) -> None:
        try:
            asyncio.run(self._read())
        except Exception as exc:  # reported by the caller (a test fails on it)
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.connected.set()
            with self.changed:
                self.changed.notify_all()

    async def _read(self) -> None:
        import umsgpack
        from tornado.websocket import websocket_connect

        conn = await websocket_connect(self.url)
        self.connected.set()
        try:
            while (message := await conn.read_message()) is not None:
                command = umsgpack.unpackb(message)
                with self.changed:
                    self.commands += 1
                    tube = command.get("path") == TUBE_PATH
                    if tube and command.get("type") == "set_transform":
                        self.received.append(time.monotonic())
                    self.changed.notify_all()
        finally:
            conn.close()

    def wait_for(self, count: int, timeout_s: float) -> bool:
        """Wait (on the client's notifications) until ``count`` tube updates were received."""
        with self.changed:
            return self.changed.wait_for(
                lambda: len(self.received) >= count or not self.is_alive(), timeout_s
            )


def feed(session, world: Path, count: int, rate_hz: float = RATE_HZ, seed: int = 0) -> list:
    """``count`` tracker frames of the world's scripted session at ``rate_hz`` (the simulated
    tracker's pace) through ``session`` (connected already); each status's ``handle`` time
    (s)."""
    from navigation.live.watchdog import Frame
    from phantoms.tracker_stream import TrackerStream, World

    stream = TrackerStream(World.from_folder(world), seed)
    pace, start, times = threading.Event(), time.monotonic(), []
    for k in range(1, count + 1):
        pace.wait(max(0.0, start + k / rate_hz - time.monotonic()))
        t = round(k / rate_hz, 6)
        frame = Frame(t, stream.frame(t))
        began = time.perf_counter()
        session.handle(frame)
        times.append(time.perf_counter() - began)
    return times


def view_session(world: Path, seconds: float = SECONDS, view: bool = True) -> dict:
    """One session of ``seconds`` at 60 Hz, with the view watched by a :class:`SceneClient`
    (or without the view)."""
    from navigation.live.watchdog import Connection
    from workflow.cli.live import load_scene
    from workflow.live.session import Session
    from workflow.live.view import LiveView

    files = [world / n for n in ("plan.json", "registration.json", "tool.json", "pointer.json")]
    scene, _ = load_scene(*files)
    session = Session(scene)
    session.handle(Connection(0.0, True))  # before the view: every status it draws shows the tube
    count = int(seconds * RATE_HZ)
    if not view:
        return {"handle_s": feed(session, world, count)}
    live = LiveView(scene, [])
    client = SceneClient(live.url)
    client.start()
    client.connected.wait(60)
    session.observer = live.submit
    try:
        times = feed(session, world, count)
        deadline = time.monotonic() + 60
        while live.counts["drawn"] + live.counts["dropped"] < live.counts["submitted"]:
            if time.monotonic() > deadline:  # the last status not drawn: counted as neither
                break
            time.sleep(0.01)  # the view's thread takes the last status within 1 / DRAW_HZ
        client.wait_for(live.counts["drawn"], 60)
    finally:
        counts = live.close()
    client.join(10)
    received = np.array(client.received)
    span = received[-1] - received[0] if len(received) > 1 else float("nan")
    return {
        "handle_s": times,
        "counts": counts,
        "received": len(received),
        "rate_hz": (len(received) - 1) / span if len(received) > 1 else 0.0,
        "largest_gap_ms": float(np.diff(received).max() * 1e3) if len(received) > 1 else None,
        "error": client.error,
    }


def _ms(times: list[float], q: float) -> str:
    return f"{np.percentile(np.array(times) * 1e3, q):.3f}"


def run(world: Path | None = None) -> dict:
    from benchmarks.live_sessions import world as bench_world

    with tempfile.TemporaryDirectory(prefix="spine-nav-view-") as tmp:
        w = world or bench_world(Path(tmp))
        without = view_session(w, view=False)
        with_view = view_session(w, view=True)
    c = with_view["counts"]
    rows = [
        (
            "tube updates received by a meshcat client (per s)",
            f"{with_view['rate_hz']:.1f}",
            f"{with_view['received']} received; {c['drawn']} drawn, {c['dropped']} superseded "
            f"of {c['submitted']} statuses; largest gap {with_view['largest_gap_ms']:.0f} ms",
            ">= 10 Hz",
        ),
        (
            "Session.handle per status, p50 / p99 (ms)",
            f"{_ms(with_view['handle_s'], 50)} / {_ms(with_view['handle_s'], 99)} with the view",
            f"{_ms(without['handle_s'], 50)} / {_ms(without['handle_s'], 99)} without",
            "unaffected",
        ),
    ]
    print_table(f"Live view: {SECONDS:g} s at {RATE_HZ:g} Hz, the view's own thread", rows)
    return {"with": with_view, "without": without}


if __name__ == "__main__":
    import sys

    run(Path(sys.argv[1]) if sys.argv[1:] else None)
