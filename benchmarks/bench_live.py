"""Live navigation benchmarks (issue 20), each a real session: ``spine-nav tracker-sim`` (or a
fast sender of recorded frames) and ``spine-nav navigate`` as separate processes on loopback.

- **Latency and memory**: a session at 60 Hz with 3 tools for ``LONG_S`` (10 minutes by
  default; ``--seconds`` or ``SPINE_NAV_LIVE_S`` for a short run): arrival-to-status-sent p50 and
  p99, and from the tracker's own stamp to the status sent; ``navigate``'s resident memory over
  the run (sampled every 5 s).
- **Sustained rate**: frames of 3 TRANSFORMs sent at increasing rates for ``RATE_S`` each; a
  rate is kept up when ``navigate`` processes every frame sent (>= 99 %) and its latency from the
  tracker's stamp stays below 50 ms (no backlog). The peer: pyigtl's own client stack
  (``pyigtl.OpenIGTLinkClient``, polled as fast as it goes) at the same rates, in this process.
- **Watchdog**: each fault ``tracker-sim`` injects, and the time from it (wall clock, both
  processes' logs) to the state ``navigate`` reports.

    python -m benchmarks.bench_live [--seconds S]     # everything (make bench)
    python -m benchmarks.bench_live --plus [WORLD]    # issue 34's tables only
    python -m benchmarks.bench_live plus-server --world W [--video] ...   # the server alone

Issue 34's figures against a PLUS-like server (``--plus [WORLD]``): :mod:`benchmarks.live_plus`;
the server: :mod:`benchmarks.plus_like_server` (``plus-server ...`` runs it); the sessions:
:mod:`benchmarks.live_sessions`.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.common import print_table, usage_if_asked
from benchmarks.live_plus import run_plus
from benchmarks.live_sessions import navigate, port_of, spine_nav, world
from benchmarks.plus_like_server import plus_server_main

LONG_S = float(os.environ.get("SPINE_NAV_LIVE_S", 600.0))
RATE_S = float(os.environ.get("SPINE_NAV_LIVE_RATE_S", 8.0))
RATES = (60, 500, 1000, 2000, 4000, 8000)


def long_session(w: Path, folder: Path, seconds: float) -> dict:
    import psutil

    sim = spine_nav("tracker-sim", "--world", str(w), "--port", "0", "--seconds", str(seconds + 5))
    port = port_of(sim)
    out = folder / "long"
    nav = navigate(w, port, seconds, out)
    rss, t0 = [], time.monotonic()
    proc = psutil.Process(nav.pid)
    while nav.poll() is None:
        try:
            rss.append((time.monotonic() - t0, proc.memory_info().rss / 2**20))
        except psutil.NoSuchProcess:
            break
        time.sleep(5.0)
    nav.wait()
    sim.kill()
    sim.wait()
    summary = json.loads((out / "summary.json").read_text())
    summary["rss_mb"] = rss
    return summary


def fast_sender(rate: float, seconds: float, ready: threading.Event, result: dict) -> None:
    """Frames of the three tools at ``rate`` per second, header stamps the wall clock (the
    bodies packed once; only the header's timestamp changes, which the CRC does not cover)."""
    import struct

    from navigation.formats.igtl import HEADER, HEADER_BYTES, transform_message
    from workflow.live.igtl_link import BroadcastServer

    server = BroadcastServer("127.0.0.1", 0, "sender")
    result["port"] = server.port
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 1400.0]
    bodies = [
        transform_message(f"{n}ToTracker", T, 0.0) for n in ("Reference", "Stylus", "RobotMarker")
    ]
    ready.set()
    while not server.peers:
        server.accept()
        time.sleep(0.001)
    start = time.monotonic()
    sent = 0
    while (now := time.monotonic() - start) < seconds:
        due = int(now * rate) - sent
        chunks = []
        for _ in range(max(due, 0)):
            stamp = time.time()
            whole, frac = int(stamp), int((stamp % 1) * 2**32)
            for b in bodies:
                fields = list(HEADER.unpack(b[:HEADER_BYTES]))
                fields[3], fields[4] = whole, frac
                chunks.append(struct.pack(">H12s20sIIQQ", *fields) + b[HEADER_BYTES:])
            sent += 1
        if chunks:
            server.send(b"".join(chunks))
        server.discard_incoming()
        time.sleep(0.0005)
    result["sent"] = sent
    time.sleep(0.5)
    server.close()


def rate_navigate(w: Path, folder: Path, rate: float) -> dict:
    ready, result = threading.Event(), {}
    sender = threading.Thread(target=fast_sender, args=(rate, RATE_S, ready, result), daemon=True)
    sender.start()
    ready.wait(10)
    out = folder / f"rate-{rate:g}"
    nav = navigate(w, result["port"], RATE_S + 3.0, out)
    sender.join(RATE_S + 30)
    nav.wait()
    s = json.loads((out / "summary.json").read_text())
    return {
        "sent": result["sent"],
        "processed": s["frames"],
        "p99_ms": s["latency_from_tracker_stamp_ms"]["p99"],
    }


def rate_pyigtl(rate: float) -> dict:
    """The peer: pyigtl's client receives the same stream; every message it hands over is one
    the application got (it keeps only the latest per device: the rest are lost)."""
    import pyigtl

    ready, result = threading.Event(), {}
    sender = threading.Thread(target=fast_sender, args=(rate, RATE_S, ready, result), daemon=True)
    sender.start()
    ready.wait(10)
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", result["port"])
    got, lags = 0, []
    end = time.monotonic() + RATE_S + 1.0
    while time.monotonic() < end:
        for m in client.get_latest_messages():
            if m.device_name == "ReferenceToTracker":
                got += 1
                lags.append(time.time() - m.timestamp)
        time.sleep(0.0005)
    client.stop()
    sender.join(30)
    return {
        "sent": result["sent"],
        "processed": got,
        "p99_ms": float(np.percentile(lags, 99) * 1e3) if lags else None,
    }


def watchdog(w: Path, folder: Path) -> list[tuple]:
    faults = ("hide:Stylus:5:7", "bump:2:10.4", "garbage:15", "kill:18")
    log = folder / "faults.jsonl"
    sim = spine_nav(
        "tracker-sim", "--world", str(w), "--port", "0", "--events-out", str(log),
        *[x for f in faults for x in ("--fault", f)],
    )  # fmt: skip
    port = port_of(sim)
    out = folder / "watchdog"
    nav = navigate(w, port, 20.0, out)
    nav.wait()
    sim.wait()
    summary = json.loads((out / "summary.json").read_text())
    start = summary["started_epoch_s"]
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    injected = {f["fault"]: f for f in map(json.loads, log.read_text().splitlines())}

    def first(state: str, after: float) -> float | None:
        for e in events:
            if e["event"] == "state" and e["to"] == state and start + e["time_s"] >= after:
                return start + e["time_s"] - after
        return None

    rows = []
    hide = injected["hide"]["epoch_s"]
    rows.append(("pointer hidden (not sent)", "STALE", first("STALE", hide), "<= 0.6 s"))
    bump = injected["bump"]["epoch_s"]
    # The pointer next arrives on the check point at the next even stop (the check point is
    # every other stop, 2 s a stop, arriving 1 s into it): the touch is confirmed after the
    # dwell, so the delay is mostly the script's, not the watchdog's.
    t_bump = injected["bump"]["time_s"]
    k = next(k for k in range(0, 1000, 2) if 2 * k + 1.0 >= t_bump)
    arrive = bump - t_bump + 2 * k + 1.0
    moved = first("REFERENCE_MOVED", bump)
    rows.append(
        (
            "reference bumped 2 mm on the bone",
            "REFERENCE_MOVED",
            moved,
            f"{moved - (arrive - bump):.2f} s after the pointer came to rest on the check point"
            if moved is not None
            else "",
        )
    )
    garbage = summary["dropped"].get("garbage_bytes", 0)
    changes = [
        e for e in events
        if e["event"] == "state"
        and abs(start + e["time_s"] - injected["garbage"]["epoch_s"]) < 0.5
    ]  # fmt: skip
    rows.append(("4 kB of garbage bytes", "state kept", len(changes), f"{garbage} bytes dropped"))
    kill = injected["kill"]["epoch_s"]
    rows.append(("tracker killed", "NO_TRACKER", first("NO_TRACKER", kill), "connection lost"))
    return rows


def run(seconds: float | None = None) -> dict:
    seconds = LONG_S if seconds is None else seconds
    with tempfile.TemporaryDirectory(prefix="spine-nav-live-") as tmp:
        folder = Path(tmp)
        w = world(folder)
        plus = run_plus(w, folder)
        dog = watchdog(w, folder)
        print_table(
            "Live: the watchdog, faults injected by tracker-sim (wall clock, both logs)",
            [
                (fault, state, f"{t:.3f} s" if isinstance(t, float) else str(t), note)
                for fault, state, t, note in dog
            ],
        )
        rates = []
        for rate in RATES:
            ours, peer = rate_navigate(w, folder, rate), rate_pyigtl(rate)
            rates.append((rate, ours, peer))
        rows = []
        for rate, ours, peer in rates:
            kept = ours["processed"] >= 0.99 * ours["sent"] and (ours["p99_ms"] or 1e9) < 50
            rows.append(
                (
                    f"{rate:g} frames/s ({3 * rate:g} messages/s)",
                    f"{100 * ours['processed'] / max(ours['sent'], 1):.1f} % processed, p99 "
                    f"{ours['p99_ms']} ms{'' if kept else ' (backlog)'}",
                    f"pyigtl: {100 * peer['processed'] / max(peer['sent'], 1):.1f} %, p99 "
                    f"{peer['p99_ms'] and round(peer['p99_ms'], 2)} ms",
                    ">= 1000 messages/s",
                )
            )
        print_table("Live: sustained input rate (frames of 3 TRANSFORMs)", rows)
        long = long_session(w, folder, seconds)
        rss = [m for t, m in long["rss_mb"] if t >= 10.0]  # after start-up
        lat, stamp = long["latency_ms"], long["latency_from_tracker_stamp_ms"]
        print_table(
            f"Live: a {seconds / 60:.0f}-minute session at 60 Hz, 3 tools",
            [
                ("arrival -> status sent, p50 / p99 / max (ms)",
                 f"{lat['p50']} / {lat['p99']} / {lat['max']}", f"{lat['frames']} frames",
                 "p99 <= 5 ms"),
                ("tracker stamp -> status sent, p50 / p99 (ms)",
                 f"{stamp['p50']} / {stamp['p99']}", "transit included", ""),
                ("navigate's memory after 10 s / at the end / max (MB)",
                 f"{rss[0]:.1f} / {rss[-1]:.1f} / {max(rss):.1f}" if rss else "-",
                 f"{len(rss)} samples", "flat"),
            ],
        )  # fmt: skip
        return {"plus": plus, "watchdog": dog, "rates": rates, "long": long}


if __name__ == "__main__":
    arg = sys.argv[1:]
    usage_if_asked(arg, __doc__)
    if arg[:1] == ["plus-server"]:
        plus_server_main(arg[1:])
    elif arg[:1] == ["--plus"]:  # only issue 34's figures (on a given world folder: faster)
        with tempfile.TemporaryDirectory(prefix="spine-nav-live-") as tmp:
            run_plus(Path(arg[1]) if arg[1:] else world(Path(tmp)), Path(tmp))
    else:
        run(float(arg[1]) if arg[:1] == ["--seconds"] else None)
