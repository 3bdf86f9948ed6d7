"""OpenIGTLink on the wire: the 58-byte header (v1/v2; v3's extended header and metadata in
the body), TRANSFORM, STRING and POINT bodies, and a deframer for a byte stream.

pyigtl's message classes (``pyigtl.messages``) pack and unpack the bodies and compute the
CRC-64. Its socket layer (``pyigtl.comm``) is not used: it keeps only the latest message per
device (a recording needs every frame), serves one client at a time, prints tracebacks, installs
signal handlers and reads whatever body size a header announces (a 1 GB body is read into
memory). So the stream is parsed here, below pyigtl: the body size is bounded before anything is
allocated, the CRC is checked, unknown types are skipped, matrices must be finite and rigid, and
after garbage bytes the stream resynchronises on the next plausible header. Every dropped message
or skipped byte is counted (:class:`Deframer`), never raised.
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
DEVICE_NAME_BYTES = 20  # the protocol's device-name field
MAX_BODY_BYTES = 2**20  # no tracking message is larger; a bigger announced body is garbage
# The largest body of each type this system reads (a TRANSFORM is 48 bytes, 12 more and its
# metadata in v3): a header announcing more is not believed, so garbage cannot stall the stream.
TYPE_MAX_BODY = {"TRANSFORM": 4096, "STRING": 65540, "POINT": 136 * 1000}
RIGID_TOLERANCE = 1e-3  # float32 rotations are orthonormal to ~1e-6; a tracker's to 1e-4
VALID_STATUS = "OK"
# Why a message was dropped (the counters of :class:`Deframer`).
DROP_REASONS = ("garbage_bytes", "crc", "type", "content")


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
    """A received message: its header fields, and the TRANSFORM matrix (4, 4) with its status
    (``"OK"`` unless v3 metadata ``TransformStatus`` says otherwise), the STRING text, or the
    POINT names and positions."""

    message_type: str
    device_name: str
    timestamp: float
    matrix: np.ndarray | None = None
    status: str = VALID_STATUS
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


def parse_header(raw: bytes, max_body: int = MAX_BODY_BYTES) -> Header | None:
    """The header in the first 58 bytes, or None when they are not a plausible one: version 1
    or 2, an upper-case ASCII type, a printable device name, a body of at most ``max_body``."""
    version, kind, name, seconds, fraction, size, crc = HEADER.unpack(raw[:HEADER_BYTES])
    message_type = _ascii(kind, upper=True)
    device = _ascii(name, upper=False)
    if version not in (1, 2) or message_type is None or device is None:
        return None
    if size > min(max_body, TYPE_MAX_BODY.get(message_type, max_body)):
        return None
    return Header(version, message_type, device, seconds + fraction / 2**32, size, crc)


def decode(header: Header, body: bytes) -> Message:
    """The message of a header and its body.

    Raises
    ------
    DroppedError
        A CRC that does not match, a type other than TRANSFORM, STRING or POINT, or content
        that is not one (a short body, a NaN or non-rigid matrix, undecodable text).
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
    if header.message_type not in classes:
        raise DroppedError("type", f"{header.message_type} is not a message this system reads")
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
    base = {"device_name": header.device_name, "timestamp": header.timestamp}
    if header.message_type == "TRANSFORM":
        matrix = np.asarray(message.matrix, float)
        if not rigid(matrix):
            raise DroppedError("content", f"{header.device_name}: not a finite rigid transform")
        status = _status(message.metadata)
        return Message("TRANSFORM", matrix=matrix, status=status, **base)
    if header.message_type == "STRING":
        return Message("STRING", text=message.string, **base)
    points = {}
    for name, xyz in zip(message.names, message.positions, strict=True):
        p = np.asarray(xyz, float)
        if not np.all(np.isfinite(p)):
            raise DroppedError("content", f"{header.device_name}: point {name!r} not finite")
        points[name] = p
    return Message("POINT", points=points, **base)


def _status(metadata: dict) -> str:
    """A TRANSFORM's status from v3 metadata (PLUS: ``TransformStatus``), ``OK`` without."""
    for key, value in metadata.items():
        if key.lower() in ("transformstatus", "status"):
            return str(value).strip().upper() or VALID_STATUS
    return VALID_STATUS


EYE3 = np.eye(3)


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

    :meth:`feed` returns the complete, valid messages; a message with a bad CRC, an unknown
    type or unusable content is skipped whole (its size is known), and bytes that do not start
    a plausible header (garbage, or a header announcing a body over ``max_body``) are skipped
    one at a time until one does. :attr:`dropped` counts each by reason.
    """

    def __init__(self, max_body: int = MAX_BODY_BYTES, dropped: Counter | None = None) -> None:
        self.max_body = max_body
        self.buffer = bytearray()
        self.dropped: Counter = dropped if dropped is not None else Counter()
        self.received = 0

    def feed(self, data: bytes) -> list[Message]:
        self.buffer += data
        out = []
        at, size = 0, len(self.buffer)
        view = memoryview(self.buffer)
        try:
            while size - at >= HEADER_BYTES:
                header = parse_header(bytes(view[at : at + HEADER_BYTES]), self.max_body)
                if header is None:
                    at += 1
                    self.dropped["garbage_bytes"] += 1
                    continue
                end = at + HEADER_BYTES + header.body_size
                if size < end:
                    break  # the rest of the body is still on its way
                try:
                    message = decode(header, bytes(view[at + HEADER_BYTES : end]))
                except DroppedError as exc:
                    if exc.reason == "crc":  # not a header after all: resynchronise past it
                        at += 1
                        self.dropped["garbage_bytes"] += 1
                        self.dropped["crc"] += 1
                        continue
                    self.dropped[exc.reason] += 1
                else:
                    out.append(message)
                    self.received += 1
                at = end
        finally:
            view.release()
        del self.buffer[:at]  # once per feed: the buffer is never shifted message by message
        return out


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
