"""The live benchmarks' sessions (:mod:`benchmarks.bench_live`, :mod:`benchmarks.live_plus`):
a world folder to navigate, ``spine-nav`` commands as processes of their own on loopback, the
PLUS-like server (:mod:`benchmarks.plus_like_server`) as one, and a viewer of the session's
statuses."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from benchmarks.plus_like_server import IGTL_HEADER

ROOT = Path(__file__).resolve().parents[1]


def world(folder: Path) -> Path:
    """A phantom and a world on it (one level), written once per run."""
    from phantoms.spine import build_phantom, write_phantom
    from phantoms.tracker_stream import write_world

    phantom = folder / "phantom-src"
    phantom.mkdir()
    write_phantom(build_phantom(["L3", "L4"], 1), phantom)
    return write_world(phantom, folder / "world", "L4")


def spine_nav(*args: str, **kwargs) -> subprocess.Popen:
    """``spine-nav ARGS`` as a process of its own (text pipes), run from the repository."""
    return subprocess.Popen(
        [sys.executable, "-m", "workflow.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def port_of(proc: subprocess.Popen) -> int:
    """The port a server process announces on its first line of output."""
    line = proc.stdout.readline()  # "... on 127.0.0.1:PORT (OpenIGTLink); ..."
    return int(line.split(" on ")[1].split(":")[1].split()[0])


def navigate(w: Path, port: int, seconds: float, out: Path) -> subprocess.Popen:
    """``spine-nav navigate`` on world ``w`` against the tracker on ``port``, its log to ``out``."""
    return spine_nav(*navigate_args(w, port, seconds, out))


def navigate_args(w: Path, port: int, seconds: float, out: Path) -> list[str]:
    """The arguments of :func:`navigate` (its viewers' server on an ephemeral port)."""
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


def plus_server(w: Path, *args: str, **kwargs) -> tuple[subprocess.Popen, int]:
    """The PLUS-like server on world ``w`` in a process of its own, and its port."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.plus_like_server", "--world", str(w), *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs,
    )  # fmt: skip
    return proc, port_of(proc)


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
