"""OpenIGTLink connections (the edge: sockets and their state): a client of a tracker server
that reconnects, and a server that broadcasts to any number of peers.

Both are non-blocking and driven by the caller's loop (``selectors``), one thread: a slow or
dead peer never stalls the session. Messages are parsed by
:class:`navigation.formats.igtl.Deframer` (why not ``pyigtl.comm``: see that module).

- :class:`TrackerClient`: connects to PLUS Server's role (``host:port``), reconnects with a
  backoff doubling from 0.1 to 2 s, and reports what it reads and when the link went up or down.
- :class:`BroadcastServer`: listens (loopback unless told), accepts viewers (3D Slicer's
  OpenIGTLinkIF) or tracker clients as they come, sends each the same bytes; a peer whose
  unsent bytes exceed a bound (it stopped reading) is dropped, as is one that closes. What
  peers send is read and discarded (a viewer may send its own messages).
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import os
import select
import socket
import time
from collections import Counter

from common.errors import InputError
from navigation.formats.igtl import Deframer, Message, hello_message

BACKOFF_S = (0.1, 2.0)
MAX_UNSENT_BYTES = 4 * 2**20  # a viewer this far behind is not reading: dropped
RECV_BYTES = 64 * 1024
# The most one read does per call of the loop: a flood (video, garbage) waits in the socket.
READ_BUDGET_BYTES = 1 * 2**20
READ_BUDGET_S = 0.01


def parse_address(
    text: str, default_port: int, option: str, any_port: bool = False
) -> tuple[str, int]:
    """``host:port`` (or ``host``, or ``:port``) into a host and a port (``any_port``: port
    0, any free one, is allowed: a server's)."""
    host, sep, port = text.rpartition(":") if ":" in text else (text, "", "")
    host = host.strip("[]") or "127.0.0.1"
    try:
        number = int(port) if sep else default_port
    except ValueError:
        number = -1
    if not (0 if any_port else 1) <= number < 65536:
        ports = "0-65535 (0: any free port)" if any_port else "1-65535"
        raise InputError(option, "address", f"HOST:PORT with a port {ports}", repr(text))
    return host, number


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class TrackerClient:
    """A reconnecting OpenIGTLink client of a tracker server.

    On each connection it sends one header-v2 message (:func:`hello_message`), so that PLUS
    streams header v2 with ``TransformStatus``. :meth:`read` does bounded work per call
    (``READ_BUDGET_BYTES``, ``READ_BUDGET_S``): whatever the tracker sends, the caller's loop
    runs its ticks and statuses on time; the rest waits in the socket.
    """

    def __init__(self, host: str, port: int, note=None) -> None:
        self.host, self.port = host, port
        self.sock: socket.socket | None = None
        self.deframer = Deframer()
        self.backoff = BACKOFF_S[0]
        self.next_attempt = 0.0
        self.counts: Counter = Counter()
        self.note = note or (lambda text: None)  # one line for the log (a state, not a retry)
        self._unreachable = False
        self.last_message_s: float | None = None  # the read clock's time of the last message

    @property
    def connected(self) -> bool:
        return self.sock is not None

    def try_connect(self, now: float) -> bool:
        """Connect if it is time to try; True when a new connection was made."""
        if self.sock is not None or now < self.next_attempt:
            return False
        sock = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET)
        sock.settimeout(0.2)
        try:
            sock.connect((self.host, self.port))
        except OSError as exc:
            sock.close()
            self.next_attempt = now + self.backoff
            self.backoff = min(2 * self.backoff, BACKOFF_S[1])
            self.counts["connect failures"] += 1
            if not self._unreachable:  # once per outage, not once per retry
                self._unreachable = True
                why = exc.strerror or type(exc).__name__
                self.note(f"cannot reach the tracker at {self.host}:{self.port} ({why}); retrying")
            return False
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock, self.backoff = sock, BACKOFF_S[0]
        if self._unreachable:
            self.note(f"tracker at {self.host}:{self.port} reached")
        self._unreachable = False
        # A new stream: nothing of the old one's bytes carries over (its counts do), nor its
        # liveness (a silent new connection is not alive by the old one's last message).
        self._new_deframer()
        self.last_message_s = None
        self.counts["connections"] += 1
        with contextlib.suppress(OSError):  # a few bytes on a fresh socket: never blocks
            sock.send(hello_message(time.time()))
        return True

    def _new_deframer(self) -> None:
        self.deframer = Deframer(self.deframer.dropped, self.deframer.skipped)

    def read(self, clock=time.monotonic) -> tuple[list[tuple[float, list[Message]]], bool]:
        """What has arrived, as ``(arrival time, messages)`` per chunk read (``clock``'s time
        when the bytes came off the socket), and whether the connection is still up."""
        if self.sock is None:
            return [], False
        chunks: list[tuple[float, list[Message]]] = []
        start, total = time.monotonic(), 0
        while total < READ_BUDGET_BYTES and time.monotonic() - start < READ_BUDGET_S:
            try:
                data = self.sock.recv(RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return chunks, True
            except OSError:
                data = b""
            if not data:
                self.close(reconnect_in=BACKOFF_S[0])
                return chunks, False
            arrival = clock()
            total += len(data)
            self.counts["bytes"] += len(data)
            before = self.deframer.received + self.deframer.skipped.total()
            messages = self.deframer.feed(data)
            if self.deframer.received + self.deframer.skipped.total() > before:
                self.last_message_s = arrival  # a well-framed message of any type
            if messages:
                chunks.append((arrival, messages))
            if self.deframer.fatal is not None:
                self.note(f"tracker stream ended: {self.deframer.fatal}")
                self.counts["streams ended (body too large)"] += 1
                self.close(reconnect_in=BACKOFF_S[0])
                return chunks, False
        self.counts["reads at budget"] += 1
        return chunks, True

    def close(self, reconnect_in: float = BACKOFF_S[0]) -> None:
        if self.sock is not None:
            with contextlib.suppress(OSError):
                self.sock.close()
            self.sock = None
            self.counts["disconnections"] += 1
            self._new_deframer()
            self.next_attempt = time.monotonic() + reconnect_in


class BroadcastServer:
    """An OpenIGTLink server that sends the same bytes to every connected peer.

    Raises
    ------
    InputError
        The port is in use, or the address is not this machine's.
    """

    def __init__(
        self,
        host: str,
        port: int,
        option: str = "--serve",
        max_unsent: int = MAX_UNSENT_BYTES,
        max_peers: int | None = None,
        note=None,
    ) -> None:
        self.max_unsent, self.max_peers = max_unsent, max_peers
        self.note = note or (lambda text: None)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.listener = socket.socket(family, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((host, port))
        except OSError as exc:
            self.listener.close()
            what = "in use" if exc.errno == errno.EADDRINUSE else exc.strerror
            raise InputError(
                option, "address", f"a free port on {host}", f"{port}: {what}"
            ) from None
        self.listener.listen(16)
        self.listener.setblocking(False)
        self.host, self.port = host, self.listener.getsockname()[1]
        self.peers: dict[socket.socket, bytearray] = {}
        self.counts: Counter = Counter()
        self._spare = _spare_descriptor()
        # One poll of every peer per flush or read, not a send or recv per peer: a hundred
        # viewers that stopped reading cost one system call, not a hundred failing ones.
        self._poll = select.poll()
        self._fds: dict[int, socket.socket] = {}

    def accept(self) -> list[socket.socket]:
        """Accept the peers waiting; returns the new ones (to greet them). Beyond
        ``max_peers``, a peer is refused (closed, one log line); out of file descriptors
        (EMFILE), the spare one kept for this is given up to accept and close it: the
        listener never stays readable with nothing accepted."""
        new = []
        while True:
            try:
                sock, address = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return new
            except OSError as exc:
                if not self._refuse_without_descriptors(exc):
                    return new
                continue
            if self.max_peers is not None and len(self.peers) >= self.max_peers:
                with contextlib.suppress(OSError):
                    sock.close()
                self.counts["peers refused (limit)"] += 1
                self.note(f"viewer {address[0]}:{address[1]} refused: {self.max_peers} connected")
                continue
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.peers[sock] = bytearray()
            self._fds[sock.fileno()] = sock
            self._poll.register(sock, select.POLLIN | select.POLLOUT)
            self.counts["peers connected"] += 1
            new.append(sock)

    def _refuse_without_descriptors(self, exc: OSError) -> bool:
        """After an accept error: True when a waiting peer was accepted and closed (EMFILE
        with the spare descriptor given up), False when there is nothing more to do now."""
        self.counts[f"accept errors ({errno.errorcode.get(exc.errno, exc.errno)})"] += 1
        if exc.errno not in (errno.EMFILE, errno.ENFILE) or self._spare is None:
            self.note(f"viewer not accepted: {exc.strerror or exc}")
            return False
        os.close(self._spare)
        try:
            sock, _ = self.listener.accept()
            sock.close()
            self.counts["peers refused (no file descriptors)"] += 1
            self.note("viewer refused: out of file descriptors")
        except OSError:
            return False
        finally:
            self._spare = _spare_descriptor()
        return True

    def send(self, data: bytes, to: list[socket.socket] | None = None) -> None:
        """Queue ``data`` for every peer (or those in ``to``) and send what can be sent now."""
        for sock in list(to if to is not None else self.peers):
            if sock in self.peers:
                self.peers[sock] += data
        self.flush()

    def _ready(self) -> dict[socket.socket, int]:
        """The peers' poll events now (writable, readable, closed), in one call."""
        return {self._fds[fd]: ev for fd, ev in self._poll.poll(0) if fd in self._fds}

    def flush(self) -> None:
        waiting = [(sock, pending) for sock, pending in self.peers.items() if pending]
        if not waiting:
            return
        ready = self._ready()
        for sock, pending in waiting:
            if sock not in self.peers:
                continue
            if not ready.get(sock, 0) & (select.POLLOUT | select.POLLERR | select.POLLHUP):
                if len(pending) > self.max_unsent:
                    self._drop(sock, "peers dropped (not reading)")
                continue  # its socket is full: nothing to try now
            try:
                while pending:
                    sent = sock.send(pending)
                    del pending[:sent]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(sock, "peers gone")
                continue
            if len(pending) > self.max_unsent:
                self._drop(sock, "peers dropped (not reading)")

    def discard_incoming(self) -> None:
        """Read and drop what peers sent; close the ones that closed."""
        if not self.peers:
            return
        ready = self._ready()
        for sock in list(self.peers):
            if not ready.get(sock, 0) & (select.POLLIN | select.POLLERR | select.POLLHUP):
                continue
            try:
                while sock.recv(RECV_BYTES):
                    pass
                self._drop(sock, "peers gone")  # recv returned b"": the peer closed
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                self._drop(sock, "peers gone")

    def _drop(self, sock: socket.socket, why: str) -> None:
        self.peers.pop(sock, None)
        with contextlib.suppress(OSError, KeyError, ValueError):
            self._fds.pop(sock.fileno(), None)
            self._poll.unregister(sock)
        with contextlib.suppress(OSError):
            sock.close()
        self.counts[why] += 1

    def close(self) -> None:
        for sock in list(self.peers):
            self._drop(sock, "peers closed")
        with contextlib.suppress(OSError):
            self.listener.close()
        if self._spare is not None:
            os.close(self._spare)
            self._spare = None


def _spare_descriptor() -> int | None:
    """A descriptor held in reserve, to be given up to refuse a peer when none are left."""
    try:
        return os.open(os.devnull, os.O_RDONLY)
    except OSError:
        return None
