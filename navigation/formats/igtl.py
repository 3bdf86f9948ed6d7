"""OpenIGTLink on the wire: the 58-byte header (v1/v2; v3's extended header and metadata in
the body), TRANSFORM, POSITION, STRING and POINT bodies, and a deframer for a byte stream.

pyigtl's message classes (``pyigtl.messages``) pack and unpack the bodies and compute the
CRC-64. Its socket layer (``pyigtl.comm``) is not used: it keeps only the latest message per
device (a recording needs every frame), serves one client at a time, prints tracebacks, installs
signal handlers and reads whatever body size a header announces (a 1 GB body is read into
memory). So the stream is parsed here, below pyigtl: the body size is bounded before anything is
allocated, the CRC is checked, other types (IMAGE, VIDEO...) are streamed past by their declared
size, matrices must be finite and rigid, and after garbage bytes the stream resynchronises on the
next plausible header. Every dropped message or skipped byte is counted (:class:`Deframer`),
never raised.
"""

from __future__ import annotations

import re
import struct
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from common.errors import InputError

HEADER = struct.Struct(">H12s20sIIQQ")
HEADER_BYTES = HEADER.size  # 58
EXTENDED = struct.Struct(">HHII")  # header v2 (protocol v3): its size, metadata sizes, id
DEVICE_NAME_BYTES = 20  # the protocol's device-name field
# The largest body of each type this system reads (a TRANSFORM is 48 bytes, a POSITION 28, each
# 12 more and their metadata in v3): a header announcing more is not believed (garbage).
TYPE_MAX_BODY = {"TRANSFORM": 4096, "POSITION": 4096, "STRING": 65540, "POINT": 136 * 1000}
# Any other type (IMAGE, VIDEO, STATUS...) is skipped by its declared size, streamed through
# without being held: a 1024x768 RGB IMAGE is 2.4 MB. A bigger body than this ends the stream.
MAX_SKIP_BODY = 256 * 2**20
# A skipped body's CRC-64 is checked up to this size (a STATUS, a STRING of another device:
# well under a millisecond). Not beyond: the CRC of a 2.4 MB IMAGE costs ~15 ms of CPU here,
# more than the 5 ms a tracker frame may wait behind it, and what it covered is gone anyway.
SKIP_CRC_BYTES = 64 * 1024
RIGID_TOLERANCE = 1e-3  # float32 rotations are orthonormal to ~1e-6; a tracker's to 1e-4
VALID_STATUS = "OK"
# Why a message was dropped (the counters of :class:`Deframer`).
DROP_REASONS = ("garbage_bytes", "crc", "content", "body_size")
CRC64_POLY = 0x142F0E1EBA9EA3693  # the protocol's CRC-64 (ECMA-182), as pyigtl computes it
# Where a header may start: version 1 or 2 (big-endian), then an upper-case type. Garbage is
# scanned for this in C (``re``), not a byte at a time in Python.
_CANDIDATE = re.compile(rb"\x00[\x01\x02][A-Z]")


@dataclass(frozen=True)
class Header:
    """An OpenIGTLink header: version (1: protocol v1/v2, 2: v3), type, device, timestamp (s),
    body size and CRC-64 of the body."""

    version: int
    message_type: str
    device_name: str
    timestamp: float
    body_size: int
    crc: int


@dataclass(frozen=True)
class Message:
    """A received message: its header fields, and the TRANSFORM (or POSITION) matrix (4, 4)
    with the status the tracker gave (v3 metadata ``TransformStatus``; None: it gave none),
    the STRING text, or the POINT names and positions."""

    message_type: str
    device_name: str
    timestamp: float
    matrix: np.ndarray | None = None
    status: str | None = None
    text: str | None = None
    points: dict[str, np.ndarray] = field(default_factory=dict)


class DroppedError(Exception):
    """A message with intact framing but unusable content; ``reason`` is one of
    :data:`DROP_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


_TYPE_FIELD = re.compile(rb"([A-Z0-9_]+)\0*")
_NAME_FIELD = re.compile(rb"([\x20-\x7e]+)\0*")


def _ascii(raw: bytes, upper: bool) -> str | None:
    """A NUL-padded ASCII field's text, or None when it is not one (garbage)."""
    match = (_TYPE_FIELD if upper else _NAME_FIELD).fullmatch(raw)
    return match.group(1).decode("ascii") if match else None


def parse_header(raw: bytes) -> Header | None:
    """The header in the first 58 bytes, or None when they are not a plausible one: version 1
    or 2, an upper-case ASCII type, a printable device name (the body size is not checked)."""
    version, kind, name, seconds, fraction, size, crc = HEADER.unpack(raw[:HEADER_BYTES])
    message_type = _ascii(kind, upper=True)
    device = _ascii(name, upper=False)
    if version not in (1, 2) or message_type is None or device is None:
        return None
    return Header(version, message_type, device, seconds + fraction / 2**32, size, crc)


def _check_extended(header: Header, body: bytes) -> None:
    """A v2 header's extended header and metadata must fit in the body."""
    if header.version < 2:
        return
    if len(body) < EXTENDED.size:
        raise DroppedError("content", f"{header.device_name}: no extended header")
    size, meta_header, meta_body, _ = EXTENDED.unpack(body[: EXTENDED.size])
    if size < EXTENDED.size or size + meta_header + meta_body > len(body):
        raise DroppedError("content", f"{header.device_name}: metadata sizes exceed the body")


def _plausible_extended(header: Header, extended: bytes) -> bool:
    """Whether a v2 header's extended header (the body's first 12 bytes) is one: its own size
    at least 12, a metadata index of 2 + 8 bytes per entry (or none), and the extended header
    and metadata within the body size. Checked before a body of another type is skipped by its
    declared size: the header's CRC covers the body only, so this is what the protocol offers
    to tell a header from garbage before its body has passed."""
    size, meta_header, meta_body, _ = EXTENDED.unpack(extended)
    index_ok = meta_header == 0 or (meta_header >= 2 and (meta_header - 2) % 8 == 0)
    return bool(
        size >= EXTENDED.size and index_ok and size + meta_header + meta_body <= header.body_size
    )


def _position(header: Header, body: bytes) -> np.ndarray:
    """A POSITION's pose: position (mm) and quaternion (x, y, z, w), 7 float32 after the
    extended header. By hand: pyigtl's ``PositionMessage`` packs another layout (names, colours)
    than the protocol's POSITION."""
    from scipy.spatial.transform import Rotation

    content = body
    if header.version >= 2:
        size, meta_header, meta_body, _ = EXTENDED.unpack(body[: EXTENDED.size])
        content = body[size : len(body) - meta_header - meta_body]
    if len(content) != 28:
        raise DroppedError("content", f"{header.device_name}: POSITION of {len(content)} bytes")
    values = np.array(struct.unpack(">7f", content), float)
    q = values[3:]
    if not np.all(np.isfinite(values)) or abs(float(np.linalg.norm(q)) - 1.0) > RIGID_TOLERANCE:
        raise DroppedError("content", f"{header.device_name}: not a finite unit quaternion")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = values[:3]
    return T


def decode(header: Header, body: bytes) -> Message:
    """The message of a header and its body.

    Raises
    ------
    DroppedError
        A CRC that does not match, or content that is not one (a short body, v3 metadata
        sizes beyond the body, a NaN or non-rigid matrix, undecodable text).
    ValueError
        A type other than TRANSFORM, POSITION, STRING or POINT (:class:`Deframer` skips
        those before decoding).
    """
    import pyigtl
    from pyigtl.messages import CRC64

    if CRC64(body) != header.crc:
        raise DroppedError("crc", f"{header.message_type} {header.device_name}: CRC mismatch")
    classes = {
        "TRANSFORM": pyigtl.TransformMessage,
        "STRING": pyigtl.StringMessage,
        "POINT": pyigtl.PointMessage,
    }
    if header.message_type not in (*classes, "POSITION"):
        raise ValueError(f"{header.message_type} is not a message this system decodes")
    _check_extended(header, body)
    base = {"device_name": header.device_name, "timestamp": header.timestamp}
    if header.message_type == "POSITION":
        return Message("POSITION", matrix=_position(header, body), **base)
    message = classes[header.message_type]()
    fields = {
        "header_version": header.version,
        "message_type": header.message_type,
        "device_name": header.device_name,
        "timestamp": header.timestamp,
        "body_size": header.body_size,
    }
    try:
        message.unpack(fields, body)
    except Exception as exc:  # pyigtl raises struct, unicode, index and type errors alike
        raise DroppedError("content", f"{header.device_name}: {type(exc).__name__}") from None
    if header.message_type == "TRANSFORM":
        matrix = np.asarray(message.matrix, float)
        if not rigid(matrix):
            raise DroppedError("content", f"{header.device_name}: not a finite rigid transform")
        return Message("TRANSFORM", matrix=matrix, status=_status(message.metadata), **base)
    if header.message_type == "STRING":
        return Message("STRING", text=message.string, **base)
    points = {}
    for name, xyz in zip(message.names, message.positions, strict=True):
        p = np.asarray(xyz, float)
        if not np.all(np.isfinite(p)):
            raise DroppedError("content", f"{header.device_name}: point {name!r} not finite")
        points[name] = p
    return Message("POINT", points=points, **base)


def _status(metadata: dict) -> str | None:
    """A TRANSFORM's status from v3 metadata (PLUS: ``TransformStatus``); None without. The
    tracker's word as one status word (:func:`status_word`)."""
    for key, value in metadata.items():
        if key.lower() in ("transformstatus", "status"):
            return status_word(str(value))
    return None


STATUS_WORD = re.compile(r"[^A-Z0-9]+")
MAX_STATUS_WORD = 32


def status_word(text: str) -> str:
    """A tracker's status as one word of capitals, digits and underscores, as PLUS writes
    them (``OUT OF VIEW`` -> ``OUT_OF_VIEW``; empty: ``OK``): what the session names, records
    (a sequence file's field value) and replays alike; text that is no word (control
    characters, another alphabet) becomes ``INVALID``."""
    word = STATUS_WORD.sub("_", text.strip().upper()).strip("_")
    if not text.strip():
        return VALID_STATUS
    if not word or not text.isascii() or not text.isprintable():
        return "INVALID"
    return word[:MAX_STATUS_WORD]


EYE3 = np.eye(3)
EYE4 = np.eye(4)
IDENTITY_TOLERANCE = 1e-6  # PLUS's "not seen" identity (SendValidTransformsOnly="FALSE")


def is_identity(T: np.ndarray) -> bool:
    """Whether ``T`` (4, 4) is the identity to 1e-6 (what PLUS sends for a tool not seen when
    it sends no status: no tracked tool sits exactly at the tracker's origin)."""
    return bool(float(np.abs(np.asarray(T, float) - EYE4).max()) <= IDENTITY_TOLERANCE)


def rigid(T: np.ndarray) -> bool:
    """Whether ``T`` (4, 4) is a finite rigid transform (orthonormal rotation, det +1).

    Written out with plain arithmetic (no ``allclose``): it runs for every message.
    """
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    last = T[3].tolist()
    return bool(
        float(np.abs(R @ R.T - EYE3).max()) <= RIGID_TOLERANCE
        and det > 0.0
        and last == [0.0, 0.0, 0.0, 1.0]
        and float(np.abs(T[:3, 3]).max()) < 1e7
    )


class Deframer:
    """Messages out of a TCP byte stream, whatever arrives.

    :meth:`feed` returns the complete, valid messages of the types this system reads. A message
    of another type (IMAGE, VIDEO, STATUS...) is skipped by its declared size, its bytes
    discarded as they arrive (never held) and, up to :data:`SKIP_CRC_BYTES`, their CRC-64
    computed on the way: counted by type in :attr:`skipped` when it matches the header's, as a
    ``crc`` drop when not (the header was garbage; what it covered is gone). In header v2 its
    extended header must be plausible before its size is believed (:func:`_plausible_extended`).
    A message of ours with a bad CRC or unusable content is dropped (:attr:`dropped`, by
    reason); bytes that do not start a plausible header (garbage, or one of ours announcing a
    body larger than its type's) are skipped up to the next candidate. A body over
    ``max_skip`` cannot be skipped within reason: :attr:`fatal` names it, and the stream must be
    closed.
    """

    def __init__(
        self,
        dropped: Counter | None = None,
        skipped: Counter | None = None,
        max_skip: int = MAX_SKIP_BODY,
    ) -> None:
        self.buffer = bytearray()
        self.dropped: Counter = dropped if dropped is not None else Counter()
        self.skipped: Counter = skipped if skipped is not None else Counter()
        self.max_skip = max_skip
        self.received = 0
        self.skip = 0  # bytes still to discard of a skipped body
        self._skipping: tuple[Header, object] | None = None  # its header, its CRC so far
        self.fatal: str | None = None

    def feed(self, data: bytes) -> list[Message]:
        if self.fatal is not None:
            return []
        if self.skip:
            n = min(self.skip, len(data))
            if self._skipping[1] is not None:
                self._skipping[1].update(memoryview(data)[:n])
            self.skip -= n
            data = memoryview(data)[n:]
            if not self.skip:
                self._skipped(*self._skipping)
        self.buffer += data
        out: list[Message] = []
        at = self._parse(out)
        del self.buffer[:at]  # once per feed: the buffer is never shifted message by message
        return out

    def _parse(self, out: list[Message]) -> int:
        """Parse the buffer into ``out``; returns how many of its bytes were used."""
        at, size = 0, len(self.buffer)
        view = memoryview(self.buffer)
        try:
            while size - at >= HEADER_BYTES:
                header = parse_header(bytes(view[at : at + HEADER_BYTES]))
                if header is not None and header.message_type not in TYPE_MAX_BODY:
                    if header.body_size > self.max_skip:
                        self.dropped["body_size"] += 1
                        self.fatal = (
                            f"{header.message_type} {header.device_name!r}: a body of "
                            f"{header.body_size} bytes (at most {self.max_skip} are skipped)"
                        )
                        return size
                    if header.version >= 2 and header.body_size >= EXTENDED.size:
                        if size - at < HEADER_BYTES + EXTENDED.size:
                            break  # its extended header is still on its way
                        extended = view[at + HEADER_BYTES : at + HEADER_BYTES + EXTENDED.size]
                        if not _plausible_extended(header, bytes(extended)):
                            at = self._resync(at, size)
                            continue
                    end = at + HEADER_BYTES + header.body_size
                    crc = _crc64() if header.body_size <= SKIP_CRC_BYTES else None
                    if crc is not None:
                        crc.update(view[at + HEADER_BYTES : min(end, size)])
                    if end > size:
                        self.skip, self._skipping = end - size, (header, crc)
                        return size
                    self._skipped(header, crc)
                    at = end
                    continue
                if header is not None and header.body_size > TYPE_MAX_BODY[header.message_type]:
                    self.dropped["body_size"] += 1
                    header = None
                if header is None:
                    at = self._resync(at, size)
                    continue
                end = at + HEADER_BYTES + header.body_size
                if size < end:
                    break  # the rest of the body is still on its way
                try:
                    message = decode(header, bytes(view[at + HEADER_BYTES : end]))
                except DroppedError as exc:
                    self.dropped[exc.reason] += 1
                    if exc.reason == "crc":  # not a header after all: resynchronise past it
                        at = self._resync(at, size)
                        continue
                else:
                    out.append(message)
                    self.received += 1
                at = end
        finally:
            view.release()
        return at

    def _skipped(self, header: Header, crc) -> None:
        """A body of another type has passed: counted by type, or as a CRC drop (``crc``:
        its running CRC-64, None when not checked: see :data:`SKIP_CRC_BYTES`)."""
        if crc is None or crc.crcValue == header.crc:
            self.skipped[header.message_type] += 1
        else:
            self.dropped["crc"] += 1
        self._skipping = None

    def _resync(self, at: int, size: int) -> int:
        """The next place a header may start after ``at`` (garbage skipped and counted)."""
        match = _CANDIDATE.search(self.buffer, at + 1)
        nxt = match.start() if match else max(at + 1, size - 2)
        self.dropped["garbage_bytes"] += nxt - at
        return nxt


_CRC64_TEMPLATE: list = []  # its table built once (crcmod builds it in Python)


def _crc64():
    """A running CRC-64 of the protocol (crcmod's, the C extension pyigtl's ``CRC64`` uses)."""
    if not _CRC64_TEMPLATE:
        import crcmod

        _CRC64_TEMPLATE.append(crcmod.Crc(CRC64_POLY, initCrc=0, rev=False, xorOut=0))
    return _CRC64_TEMPLATE[0].new()


def hello_message(timestamp: float) -> bytes:
    """A header-v2 GET_STATUS (empty content, no metadata): the harmless message that makes PLUS
    Server answer in header v2 with ``TransformStatus`` (it answers in the version its client
    last used); PLUS takes it as a ping."""
    from pyigtl.messages import MessageBase

    message = MessageBase(timestamp=timestamp, device_name="SpineNav")
    message._message_type = "GET_STATUS"
    message.header_version = 2
    return message.pack()


def _device(name: str) -> str:
    encoded = name.encode("ascii", "replace")
    if not name or len(encoded) > DEVICE_NAME_BYTES:
        raise InputError(
            "OpenIGTLink", "device name", f"1 to {DEVICE_NAME_BYTES} ASCII bytes", repr(name)
        )
    return name


def transform_message(device: str, T: np.ndarray, timestamp: float, status: str = "") -> bytes:
    """A TRANSFORM message (v1 header; with ``status``, v3 metadata ``TransformStatus``)."""
    import pyigtl

    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError("OpenIGTLink", device, "a finite 4x4 transform", "another value")
    message = pyigtl.TransformMessage(T, timestamp=timestamp, device_name=_device(device))
    if status:
        message.header_version = 2
        message.metadata = {"TransformStatus": status}
    return message.pack()


_STAMP = struct.Struct(">II")  # the header's timestamp: seconds, fraction (bytes 34-42)


def restamp(message: bytes, timestamp: float) -> bytes:
    """A packed message with its header's timestamp changed (the CRC covers the body only):
    a message sent again and again (a static transform) is packed once."""
    seconds = int(timestamp)
    fraction = min(int((timestamp - seconds) * 2**32), 2**32 - 1)
    return message[:34] + _STAMP.pack(seconds, fraction) + message[42:]


def string_message(device: str, text: str, timestamp: float) -> bytes:
    """A STRING message (v1 header; ASCII, else UTF-8)."""
    import pyigtl

    return pyigtl.StringMessage(text, timestamp=timestamp, device_name=_device(device)).pack()


def point_message(
    device: str, points: dict[str, np.ndarray], timestamp: float, group: str = ""
) -> bytes:
    """A POINT message: named points (mm, in the receiver's world: RAS for 3D Slicer)."""
    import pyigtl

    names = list(points)
    positions = np.array([points[n] for n in names], float).reshape(-1, 3)
    return pyigtl.PointMessage(
        positions, names, groups=group or None, timestamp=timestamp, device_name=_device(device)
    ).pack()
