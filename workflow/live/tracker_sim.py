"""``spine-nav tracker-sim``'s server: the simulated world streamed as PLUS Server streams a
tracker (OpenIGTLink TRANSFORMs ``<Tool>ToTracker``, one timestamp per frame, at ``rate`` Hz),
to any number of clients, with the server's own faults (killed, garbage bytes) on demand."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from navigation.formats.igtl import transform_message
from phantoms.tracker_stream import Fault, TrackerStream
from workflow.live.igtl_link import BroadcastServer


def _wait_for_client(server: BroadcastServer, seconds: float) -> None:
    """Accept until the first client connects, at most ``seconds``."""
    import select

    deadline = time.monotonic() + seconds
    while not server.peers and time.monotonic() < deadline:
        select.select([server.listener], [], [], 0.5)
        server.accept()


def _strike(faults, done: set[int], t: float, epoch0: float, server, garbage) -> list[dict]:
    """The faults due at ``t`` (s of the script) not struck yet: marked done, garbage sent,
    each logged with its wall-clock time."""
    struck = []
    for k, f in enumerate(faults):
        if k not in done and t >= f.start_s:
            done.add(k)
            struck.append(
                {
                    "fault": f.kind,
                    "tool": f.tool,
                    "amount": f.amount,
                    "time_s": round(t, 6),
                    "epoch_s": epoch0 + t,
                }
            )
            if f.kind == "garbage":
                server.send(bytes(garbage.integers(0, 256, 4096, dtype=np.uint8)))
            if f.kind == "hide":
                struck[-1]["until_s"] = f.end_s
    return struck


def serve_stream(
    stream: TrackerStream,
    server: BroadcastServer,
    rate_hz: float,
    seconds: float | None,
    faults: tuple[Fault, ...] = (),
    log: Path | None = None,
    started=None,
    wait_for_client: float | None = None,
) -> dict:
    """Stream frames until ``seconds`` (or a kill fault, or an interrupt); returns counts
    (``frames``; ``seconds``: how long it streamed; ``interrupted``: ended by Ctrl-C).

    ``log`` (JSON lines): each fault as it happens, with the wall-clock time (``epoch_s``), so
    that a session's reaction can be timed against it. ``wait_for_client`` (s): the script's
    clock starts when the first client connects (waiting at most this long), not at once.
    """
    period = 1.0 / rate_hz
    start = time.monotonic()
    epoch0 = time.time()
    done: set[int] = set()
    frames = 0
    events = []
    garbage = np.random.default_rng(7)
    interrupted = False
    try:
        if started is not None:  # inside: a Ctrl-C right after the "streaming" line is counted
            started()
        if wait_for_client is not None:  # the script's clock starts at the first client
            _wait_for_client(server, wait_for_client)
            start, epoch0 = time.monotonic(), time.time()
        while True:
            t = time.monotonic() - start
            if seconds is not None and t >= seconds:
                break
            events += _strike(faults, done, t, epoch0, server, garbage)
            if any(f.kind == "kill" and t >= f.start_s for f in faults):
                break
            server.accept()
            server.discard_incoming()
            stamp = epoch0 + t
            data = b"".join(
                transform_message(f"{tool}ToTracker", T, stamp)
                for tool, T in stream.frame(t).items()
            )
            server.send(data)
            frames += 1
            time.sleep(max(0.0, start + frames * period - time.monotonic()))
    except KeyboardInterrupt:  # Ctrl-C, SIGTERM: the stream ends; what was sent is counted
        interrupted = True
    finally:
        if log is not None:
            from common.files import write_text

            write_text(log, "".join(json.dumps(e) + "\n" for e in events))
        server.close()
    return {
        "frames": frames,
        "seconds": round(time.monotonic() - start, 3),
        "interrupted": interrupted,
        "faults": events,
        **dict(server.counts),
    }
