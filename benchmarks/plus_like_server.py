"""A tracker server that behaves as PLUS Server does (written from the OpenIGTLink protocol),
for the live benchmarks and tests: :class:`PlusLikeServer`, and in a process of its own
``python -m benchmarks.plus_like_server --world W [--video] ...`` (also
``python -m benchmarks.bench_live plus-server ...``)."""

from __future__ import annotations

import contextlib
import json
import select
import socket
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np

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


if __name__ == "__main__":
    plus_server_main(sys.argv[1:])
