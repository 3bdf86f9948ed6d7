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
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.common import print_table

ROOT = Path(__file__).resolve().parents[1]
LONG_S = float(os.environ.get("SPINE_NAV_LIVE_S", 600.0))
RATE_S = float(os.environ.get("SPINE_NAV_LIVE_RATE_S", 8.0))
RATES = (60, 500, 1000, 2000, 4000, 8000)


def world(folder: Path) -> Path:
    """A phantom and a world on it (one level), written once per run."""
    from phantoms.spine import build_phantom, write_phantom
    from phantoms.tracker_stream import write_world

    phantom = folder / "phantom-src"
    phantom.mkdir()
    write_phantom(build_phantom(["L3", "L4"], 1), phantom)
    return write_world(phantom, folder / "world", "L4")


def _spine_nav(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "workflow.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def _port_of(proc: subprocess.Popen) -> int:
    line = proc.stdout.readline()  # "... on 127.0.0.1:PORT (OpenIGTLink); ..."
    return int(line.split(" on ")[1].split(":")[1].split()[0])


def _navigate(w: Path, port: int, seconds: float, out: Path) -> subprocess.Popen:
    return _spine_nav(*_navigate_args(w, port, seconds, out))


def _navigate_args(w: Path, port: int, seconds: float, out: Path) -> list[str]:
    return [
        "navigate",
        "--plan", str(w / "plan.json"),
        "--registration", str(w / "registration.json"),
        "--tool", str(w / "tool.json"),
        "--pointer", str(w / "pointer.json"),
        "--tracker", f"127.0.0.1:{port}",
        "--serve", "127.0.0.1:0",
        "--seconds", str(seconds),
        "--out", str(out),
    ]  # fmt: skip


def long_session(w: Path, folder: Path, seconds: float) -> dict:
    import psutil

    sim = _spine_nav("tracker-sim", "--world", str(w), "--port", "0", "--seconds", str(seconds + 5))
    port = _port_of(sim)
    out = folder / "long"
    nav = _navigate(w, port, seconds, out)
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
    nav = _navigate(w, result["port"], RATE_S + 3.0, out)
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
    sim = _spine_nav(
        "tracker-sim", "--world", str(w), "--port", "0", "--events-out", str(log),
        *[x for f in faults for x in ("--fault", f)],
    )  # fmt: skip
    port = _port_of(sim)
    out = folder / "watchdog"
    nav = _navigate(w, port, 20.0, out)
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


# ---- a tracker server that behaves as PLUS Server does (written from the protocol) -----------

IGTL_HEADER = struct.Struct(">H12s20sIIQQ")
IMAGE_SIZE = (1024, 768)  # a 1024x768 RGB frame, as a PLUS video device streams it


def _igtl(kind: str, device: str, stamp: float, content: bytes, version: int, meta=None) -> bytes:
    """One OpenIGTLink message packed from the protocol's text (not with ``pyigtl``'s classes,
    nor ``navigation.formats.igtl``): header; for header v2 the extended header, the content,
    the metadata header and body (US-ASCII values)."""
    from pyigtl.messages import CRC64  # the protocol's CRC-64 (ECMA-182), crcmod's

    body = content
    if version >= 2:
        items = list((meta or {}).items())
        index = struct.pack(">H", len(items)) + b"".join(
            struct.pack(">HHI", len(k), 3, len(v)) for k, v in items
        )
        values = b"".join(k.encode() + v.encode() for k, v in items)
        body = struct.pack(">HHII", 12, len(index), len(values), 0) + content + index + values
    seconds = int(stamp)
    fraction = int((stamp - seconds) * 2**32) & 0xFFFFFFFF
    header = IGTL_HEADER.pack(
        version, kind.encode(), device.encode(), seconds, fraction, len(body), CRC64(body)
    )
    return header + body


def _transform_content(T: np.ndarray) -> bytes:
    """R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ, float32 big-endian (the protocol's order)."""
    return struct.pack(">12f", *T[:3, :3].T.ravel(), *T[:3, 3])


def _image_content() -> bytes:
    """An IMAGE body: the 72-byte image header (v1, 3 components, uint8, little-endian pixels,
    RAS, size, an identity orientation, the whole volume) and the RGB pixels."""
    w, h = IMAGE_SIZE
    matrix = (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0, 0, 0, 0)  # t s n p, as the protocol orders them
    head = struct.pack(">HBBBB3H12f3H3H", 1, 3, 3, 2, 1, w, h, 1, *matrix, 0, 0, 0, w, h, 1)
    pixels = np.random.default_rng(0).integers(0, 256, w * h * 3, dtype=np.uint8).tobytes()
    return head + pixels


class PlusLikeServer:
    """A tracker server that behaves as PLUS Server does on the wire (what PLUS's
    documentation and its configurations say, written from the OpenIGTLink protocol):

    - it answers each client in the header version that client last used: v1 until the client
      sends a v2 message, then v2 with ``TransformStatus`` metadata;
    - every tool in every frame (``SendValidTransformsOnly="FALSE"``): a tool not seen is sent
      as the identity matrix (in v2 with status ``MISSING``);
    - with ``video``, a 1024x768 RGB IMAGE every 0.5 s on the same connection;
    - each frame's tools carry one time stamp (the acquisition's, this machine's wall clock).

    ``hide`` (tools not sent at all) and ``missing`` (reported not seen) are
    ``(tool, start_s, end_s)`` intervals of time since the first client connected
    (``first_client_epoch``, wall clock, is printed with ``announce``).
    """

    def __init__(self, world: Path, rate=60.0, video=False, hide=(), missing=(), seed=0, port=0):
        from phantoms.tracker_stream import TrackerStream, World

        self.stream = TrackerStream(World.from_folder(world), seed)
        self.period, self.video = 1.0 / rate, video
        self.hide, self.missing = tuple(hide), tuple(missing)
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", port))
        self.listener.listen(64)
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.clients: dict[socket.socket, dict] = {}
        self.image = _image_content()
        self.sent = {"frames": 0, "images": 0, "v2 clients": 0}
        self.stop = threading.Event()
        self.first_client_s: float | None = None
        self.first_client_epoch: float | None = None
        self.announce = False
        self.connected = threading.Event()

    def _faulty(self, intervals, tool: str, t: float) -> bool:
        if self.first_client_s is None:
            return False
        since = t - self.first_client_s
        return any(name == tool and a <= since < b for name, a, b in intervals)

    def _frame(self, t: float, stamp: float, version: int) -> bytes:
        out = []
        for tool, T in self.stream.frame(t).items():
            if self._faulty(self.hide, tool, t):
                continue
            seen = not self._faulty(self.missing, tool, t)
            status = {"TransformStatus": "OK" if seen else "MISSING"}
            pose = T if seen else np.eye(4)
            out.append(_igtl("TRANSFORM", f"{tool}ToTracker", stamp, _transform_content(pose),
                             version, status))  # fmt: skip
        return b"".join(out)

    def _accept_and_listen(self, t: float, epoch0: float) -> None:
        with contextlib.suppress(BlockingIOError):
            while True:
                sock, _ = self.listener.accept()
                if self.first_client_s is None:
                    self.first_client_s, self.first_client_epoch = t, epoch0 + t
                    if self.announce:
                        print(json.dumps({"first_client_epoch": epoch0 + t}), flush=True)
                    self.connected.set()
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.clients[sock] = {"version": 1, "in": bytearray(), "out": bytearray()}
        for sock, c in list(self.clients.items()):
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            if not data:
                self._drop(sock)
                continue
            c["in"] += data
            while len(c["in"]) >= IGTL_HEADER.size:  # the client's messages: their version
                version, *_, size, _ = IGTL_HEADER.unpack(c["in"][: IGTL_HEADER.size])
                if len(c["in"]) < IGTL_HEADER.size + size:
                    break
                if version >= 2 and c["version"] < 2:
                    self.sent["v2 clients"] += 1
                c["version"] = version
                del c["in"][: IGTL_HEADER.size + size]

    def _drop(self, sock: socket.socket) -> None:
        self.clients.pop(sock, None)
        with contextlib.suppress(OSError):
            sock.close()

    def _send(self, make) -> None:
        for sock, c in list(self.clients.items()):
            c["out"] += make(c["version"])
            try:
                while c["out"]:
                    n = sock.send(c["out"])
                    del c["out"][:n]
            except BlockingIOError:
                pass
            except OSError:
                self._drop(sock)

    def serve(self, seconds: float, started=None) -> dict:
        t0, epoch0 = time.monotonic(), time.time()
        next_frame, next_image = 0.0, 0.0
        if started is not None:
            started()
        while not self.stop.is_set():
            t = time.monotonic() - t0
            if t >= seconds:
                break
            self._accept_and_listen(t, epoch0)
            if t >= next_frame:
                stamp = epoch0 + t
                self._send(lambda v, t=t, stamp=stamp: self._frame(t, stamp, v))
                self.sent["frames"] += 1
                next_frame += self.period
            if self.video and t >= next_image:
                stamp = epoch0 + t
                self._send(lambda v, stamp=stamp: _igtl("IMAGE", "Video", stamp, self.image, v))
                self.sent["images"] += 1
                next_image += 0.5
            socks = [self.listener, *self.clients]
            wait = max(
                0.0, min(next_frame, next_image if self.video else 1e9) - (time.monotonic() - t0)
            )
            select.select(socks, [], [], min(wait, 0.01))
        for sock in list(self.clients):
            self._drop(sock)
        self.listener.close()
        return self.sent


def _intervals(items) -> list[tuple]:
    return [(tool, float(a), float(b)) for tool, a, b in (i.split(":") for i in items or ())]


def plus_server_main(argv: list[str]) -> None:
    """``python -m benchmarks.bench_live plus-server --world W [--video] ...``: the server in a
    process of its own (a tracker to SIGSTOP or kill); prints its port, then one JSON line of
    what it sent (wall-clock fault times included)."""
    import argparse

    parser = argparse.ArgumentParser(prog="plus-server")
    parser.add_argument("--world", required=True)
    parser.add_argument("--rate", type=float, default=60.0)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--video", action="store_true")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--hide", action="append", help="TOOL:START:END (not sent)")
    parser.add_argument("--missing", action="append", help="TOOL:START:END (MISSING)")
    args = parser.parse_args(argv)
    server = PlusLikeServer(
        Path(args.world),
        args.rate,
        args.video,
        _intervals(args.hide),
        _intervals(args.missing),
        port=args.port,
    )
    epoch = {}
    server.announce = True

    def started() -> None:
        epoch["t0"] = time.time()
        print(f"plus-like server on 127.0.0.1:{server.port} (OpenIGTLink)", flush=True)

    sent = server.serve(args.seconds, started)
    print(json.dumps({**sent, "epoch0": epoch["t0"]}), flush=True)


# ---- issue 34: against a PLUS-like tracker, with video, faults and many viewers ---------------


def _plus_server(w: Path, *args: str, **kwargs) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.bench_live", "plus-server", "--world", str(w), *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs,
    )  # fmt: skip
    return proc, _port_of(proc)


class Viewer(threading.Thread):
    """A viewer as 3D Slicer's OpenIGTLinkIF is one: it reads every message, and notes each
    ``NavigationStatus`` with the wall-clock time it was received (a parser of its own: the
    header, the STRING body's encoding and length)."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.statuses: list[tuple[float, dict]] = []
        self.done = threading.Event()

    def run(self) -> None:
        buffer = bytearray()
        while not self.done.is_set():
            try:
                data = self.sock.recv(1 << 20)
            except OSError:
                break
            if not data:
                break
            received = time.time()
            buffer += data
            while len(buffer) >= IGTL_HEADER.size:
                _, kind, name, *_, size, _ = IGTL_HEADER.unpack(buffer[: IGTL_HEADER.size])
                end = IGTL_HEADER.size + size
                if len(buffer) < end:
                    break
                if kind.rstrip(b"\0") == b"STRING" and name.rstrip(b"\0") == b"NavigationStatus":
                    _, length = struct.unpack(">HH", buffer[58:62])
                    self.statuses.append((received, json.loads(bytes(buffer[62 : 62 + length]))))
                del buffer[:end]
        self.sock.close()


def _frame_latencies(statuses: list[tuple[float, dict]]) -> tuple[list[float], float]:
    """Per frame status: receipt minus the tracker's stamp (the PLUS-like server's send time,
    so transit and the server's own packing are included); and the largest gap (s)."""
    lat, seen = [], set()
    for received, s in statuses:
        stamp = s.get("tracker_time_s")
        if stamp is not None and stamp not in seen:
            seen.add(stamp)
            lat.append(received - stamp)
    times = [r for r, _ in statuses]
    gap = max(np.diff(times)) if len(times) > 1 else float("nan")
    return lat, float(gap)


def plus_latency(w: Path, folder: Path, video: bool, seconds: float = 20.0) -> dict:
    server, port = _plus_server(w, "--seconds", "1000", *(["--video"] if video else []))
    out = folder / f"plus-latency-{int(video)}"
    nav = _navigate(w, port, seconds, out)
    viewer = Viewer(_port_of(nav))
    viewer.start()
    nav.wait()
    viewer.done.set()
    viewer.join(10)
    early = server.poll()  # the server must outlive the session
    server.kill()
    _, err = server.communicate()
    if early is not None:
        raise RuntimeError(f"the PLUS-like server ended early ({early}): {err[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    settled = [(r, s) for r, s in viewer.statuses if s["time_s"] >= 2.0]  # after start-up
    lat, gap = _frame_latencies(settled)
    ms = np.array(lat) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)) if lat else None,
        "p99_ms": float(np.percentile(ms, 99)) if lat else None,
        "frames": len(lat),
        "gap_ms": gap * 1e3,
        "superseded": summary["ignored"].get("frames superseded", 0),
        "skipped": summary["skipped_by_type"],
        "states": summary["statuses_by_state"],
        "nav_latency": summary["latency_ms"],
    }


def _state_times(out: Path) -> tuple[list[tuple[float, str]], dict]:
    summary = json.loads((out / "summary.json").read_text())
    start = summary["started_epoch_s"]
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    changes = [(start + e["time_s"], e["to"]) for e in events if e["event"] == "state"]
    return changes, summary


def _delays(changes, faults: list[float], state: str | tuple) -> list[float]:
    """From each fault (epoch s) to the first change to ``state`` (or one of them) after it."""
    states = (state,) if isinstance(state, str) else state
    out = []
    for f in faults:
        before = [s for t, s in changes if t < f - 0.05]
        if not before or before[-1] not in ("OK", "OFF_PLAN"):
            continue  # not recovered from the previous fault: not a measurement of this one
        later = [t - f for t, s in changes if s in states and t >= f - 0.05]
        if later:
            out.append(min(later))
    return out


def plus_watchdog(w: Path, folder: Path, repeats: int = 20) -> list[tuple]:
    """The watchdog against the PLUS-like server, ``repeats`` times per fault: the pointer
    hidden (not sent) and reported MISSING (one session), the tracker hung with its socket
    open (SIGSTOP, 3 s) and killed (restarted on its port each time)."""
    import signal

    hide = [f"Stylus:{2 + 4 * k}:{3 + 4 * k}" for k in range(repeats)]
    missing = [f"Stylus:{4 + 4 * k}:{5 + 4 * k}" for k in range(repeats)]
    span = 4 * repeats + 3
    args = [x for h in hide for x in ("--hide", h)] + [x for m in missing for x in ("--missing", m)]
    server, port = _plus_server(w, "--seconds", "1000", *args)
    out = folder / "plus-dog-tools"
    nav = _navigate(w, port, span, out)
    nav.wait()
    t0 = json.loads(server.stdout.readline())["first_client_epoch"]
    server.kill()
    server.wait()
    changes, _ = _state_times(out)
    # The pointer's last pose is from the last frame before the fault: STALE 0.5 s after it.
    hidden = _delays(changes, [t0 + 2 + 4 * k for k in range(repeats)], "STALE")
    reported = _delays(changes, [t0 + 4 + 4 * k for k in range(repeats)], "STALE")
    rows = [
        ("pointer hidden (not sent)", "STALE", hidden, "<= 0.6 s"),
        ("pointer reported MISSING", "STALE", reported, "<= 0.6 s"),
    ]
    server, port = _plus_server(w, "--seconds", "1000")
    out = folder / "plus-dog-hang"
    nav = _navigate(w, port, 6 * repeats + 10, out)
    _port_of(nav)  # its loop runs
    stops, kills = [], []
    time.sleep(3.0)
    for _ in range(repeats):
        stops.append(time.time())
        server.send_signal(signal.SIGSTOP)
        time.sleep(3.0)
        server.send_signal(signal.SIGCONT)
        time.sleep(3.0)
    nav.wait()
    server.kill()
    server.wait()
    changes, _ = _state_times(out)
    hung = _delays(changes, stops, "NO_TRACKER")
    first = _delays(changes, stops, ("NO_REFERENCE", "STALE", "NO_TRACKER"))
    rows.append(("tracker hung, socket open (SIGSTOP)", "not OK", first, "tools stale: 0.5 s"))
    rows.append(("tracker hung, socket open (SIGSTOP)", "NO_TRACKER", hung, "live_no_data_s 2 s"))
    out = folder / "plus-dog-kill"
    server, port = _plus_server(w, "--seconds", "1000")
    nav = _navigate(w, port, 1000, out)
    _port_of(nav)
    time.sleep(3.0)
    for _ in range(repeats):
        kills.append(time.time())
        server.kill()
        server.wait()
        time.sleep(1.0)
        server, _ = _plus_server(w, "--seconds", "1000", "--port", str(port))  # listening
        time.sleep(3.0)  # navigate's back-off is at most 2 s
    nav.send_signal(signal.SIGTERM)  # the session ends cleanly (its log written)
    nav.wait()
    server.kill()
    server.wait()
    changes, _ = _state_times(out)
    killed = _delays(changes, kills, "NO_TRACKER")
    rows.append(("tracker killed", "NO_TRACKER", killed, "connection lost"))
    return rows


def many_viewers(w: Path, folder: Path, viewers: int = 200, limit: int = 128) -> dict:
    """``viewers`` connections to a session whose process may open ``limit`` files: the
    session goes on, and a viewer connected before the flood keeps its status rate."""
    import resource

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (limit, limit))

    server, port = _plus_server(w, "--seconds", "1000")
    result = {}
    for max_viewers in (None, 1000):  # the default (16) and one the descriptors run out first
        out = folder / f"viewers-{max_viewers}"
        extra = () if max_viewers is None else ("--max-viewers", str(max_viewers))
        nav = _spine_nav(*_navigate_args(w, port, 12.0, out), *extra, preexec_fn=cap)
        first = Viewer(_port_of(nav))
        first.start()
        time.sleep(3.0)
        flood_at = time.time()
        socks = []
        for _ in range(viewers):
            with contextlib.suppress(OSError):
                socks.append(socket.create_connection(("127.0.0.1", first.sock.getpeername()[1])))
        code = nav.wait()
        first.done.set()
        first.join(5)
        for s in socks:
            s.close()
        before = [r for r, _ in first.statuses if flood_at - 3 <= r < flood_at]
        after = [r for r, _ in first.statuses if flood_at <= r < flood_at + 3]
        summary = json.loads((out / "summary.json").read_text())
        result[max_viewers or 16] = {
            "exit": code,
            "rate_before": len(before) / 3.0,
            "rate_after": len(after) / 3.0,
            "viewers": summary["viewers"],
        }
    server.kill()
    server.wait()
    return result


def check_drift(w: Path, seeds: int = 20, seconds: float = 24.0, only=None) -> dict:
    """The check point's shift with nothing wrong (no fault): every touch of the scripted
    pointer over ``seconds`` at 60 Hz, for ``seeds`` tracker set-ups, through the pure step (no
    sockets); then with one source removed at a time: the tracker's jitter, its systematic
    field, the pointer's calibration (the true tip), the registration's check point (where the
    bone point truly is in the reference array's frame). ``only``: the variants to run (their
    labels' first words, e.g. ``("everything", "with the check point's")``), default all."""
    import dataclasses

    from navigation.live.watchdog import Frame, Watch, step
    from phantoms.tool_sim import POINTER_TIP_MM
    from phantoms.tracker_stream import TrackerStream, World
    from robot.transforms import invert_transform, transform_points
    from workflow.cli.live import load_scene

    scene, _ = load_scene(*(w / f"{n}.json" for n in ("plan", "registration", "tool", "pointer")))
    world = World.from_folder(w)
    cps = json.loads((w / "registration.json").read_text())["check_points"]
    true_cp = {
        c["name"]: transform_points(invert_transform(world.T_ct_ref), np.array([c["ct_mm"]]))[0]
        for c in cps
    }
    variants = {
        "everything (tracker field + jitter, calibrated tip, registered check point)": (1, 1, 0, 0),
        "without the jitter": (0, 1, 0, 0),
        "without the systematic field": (1, 0, 0, 0),
        "with the pointer's true tip": (1, 1, 1, 0),
        "with the check point's true position": (1, 1, 0, 1),
        "with neither tracker error": (0, 0, 0, 0),
    }
    out = {}
    for label, (jitter, field, true_tip, exact_cp) in variants.items():
        if only is not None and not any(label.startswith(o) for o in only):
            continue
        used = dataclasses.replace(
            scene,
            tip_stylus=np.asarray(POINTER_TIP_MM, float) if true_tip else scene.tip_stylus,
            check_points_ref=true_cp if exact_cp else scene.check_points_ref,
        )
        shifts = []
        for seed in range(seeds):
            stream = TrackerStream(world, seed)
            m = stream.tracker
            stream.tracker = dataclasses.replace(
                m, jitter_mm=m.jitter_mm * jitter, amplitudes=m.amplitudes * field
            )
            watch = Watch(connected=True)
            for k in range(int(seconds * 60)):
                result = step(watch, used, Frame(k / 60, stream.frame(k / 60)))
                watch = result.watch
                shifts += [e["shift_mm"] for e in result.events if e["event"] == "reference check"]
        out[label] = {
            "touches": len(shifts),
            "median_mm": float(np.median(shifts)) if shifts else None,
            "max_mm": float(np.max(shifts)) if shifts else None,
        }
    return out


def _spread(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{np.median(values):.3f} / {np.max(values):.3f} s ({len(values)})"


def run_plus(w: Path, folder: Path, repeats: int = 20) -> dict:
    """Issue 34's figures: against the PLUS-like server, with and without its video."""
    latency = {video: plus_latency(w, folder, video) for video in (False, True)}
    rows = []
    for video, r in latency.items():
        rows.append(
            (
                "with 2 Hz 1024x768 RGB video" if video else "tools only",
                f"{r['p50_ms']:.2f} / {r['p99_ms']:.2f} ms",
                f"largest status gap {r['gap_ms']:.1f} ms; {r['superseded']} superseded; "
                f"{r['frames']} frames; skipped {r['skipped'] or 'nothing'}",
                "p99 <= 5 ms",
            )
        )
    print_table(
        "Live vs a PLUS-like server (60 Hz, 3 tools): tracker send -> viewer receipt, p50 / p99",
        rows,
    )
    dog = plus_watchdog(w, folder, repeats)
    print_table(
        f"Live: the watchdog vs the PLUS-like server, {repeats} repeats (median / max)",
        [(fault, state, _spread(t), note) for fault, state, t, note in dog],
    )
    flood = many_viewers(w, folder)
    print_table(
        "Live: 200 viewers against navigate under ulimit -n 128",
        [
            (
                f"--max-viewers {k}",
                f"exit {v['exit']}",
                f"statuses/s before {v['rate_before']:.0f}, during {v['rate_after']:.0f}",
                ", ".join(f"{a} {b}" for a, b in sorted(v["viewers"].items())),
            )
            for k, v in flood.items()
        ],
    )
    drift = check_drift(w)
    print_table(
        "Live: the check point's shift with nothing wrong (20 tracker set-ups, every touch)",
        [
            (
                k,
                f"median {v['median_mm']:.3f} mm, max {v['max_mm']:.3f} mm",
                f"{v['touches']} touches",
                "",
            )
            for k, v in drift.items()
        ],
    )
    return {"latency": latency, "watchdog": dog, "viewers": flood, "drift": drift}


if __name__ == "__main__":
    arg = sys.argv[1:]
    if arg[:1] == ["plus-server"]:
        plus_server_main(arg[1:])
    elif arg[:1] == ["--plus"]:  # only issue 34's figures (on a given world folder: faster)
        with tempfile.TemporaryDirectory(prefix="spine-nav-live-") as tmp:
            run_plus(Path(arg[1]) if arg[1:] else world(Path(tmp)), Path(tmp))
    else:
        run(float(arg[1]) if arg[:1] == ["--seconds"] else None)
