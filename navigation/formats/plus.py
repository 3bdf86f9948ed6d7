"""PLUS tracked sequence files (``.igs.mha``, ``.seq.mha``; MetaIO with PLUS's per-frame fields),
the files PLUS Server records and 3D Slicer's Sequences module reads.

A text header of ``Key = Value`` lines ends with ``ElementDataFile = LOCAL`` (image data, if
any, follows in binary and is not read here). Per frame N: ``Seq_FrameNNNN_Timestamp`` (s),
and per tool ``Seq_FrameNNNN_<Tool>To<Frame>Transform`` (16 numbers, row-major) with its
``...TransformStatus`` (``OK``, or ``MISSING``/``INVALID``/``OUT_OF_VIEW``: not seen). A frame
that lacks a tool's fields did not update it (what ``spine-nav navigate --record`` writes for a
tool absent from a tracker frame). Frames are in time order.

Written by :class:`SequenceRecorder` incrementally (a live session of any length in flat
memory): frames go to a temporary file, and :meth:`SequenceRecorder.close` writes the header
(with the frame count) and renames the whole into place; a session that dies leaves no
half-written file.
"""

from __future__ import annotations

import os
import re
import tempfile
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import regular_file
from navigation.formats.igtl import rigid, status_word
from navigation.formats.plus_session import check_session_fields

FIELD = re.compile(r"^Seq_Frame(\d+)_(.+)$")
TRANSFORM = re.compile(r"^(.+)Transform$")
STATUS = re.compile(r"^(.+)TransformStatus$")
MAX_HEADER_LINE = 100_000  # a frame line is ~300 bytes; longer is not a sequence file


@dataclass(frozen=True)
class TrackedFrame:
    """One frame: its timestamp (s) and each tool's ``(T (4, 4), status)``, the transform's
    name without ``Transform`` (``"ReferenceToTracker"``). Read from a file: the tracker's own
    stamp (``UnfilteredTimestamp``, None when the file has none) and the frame's other fields
    as text (``extra``: e.g. a session's arrival time)."""

    timestamp_s: float
    transforms: Mapping[str, tuple[np.ndarray, str]] = field(default_factory=dict)
    unfiltered_s: float | None = None
    extra: Mapping[str, str] = field(default_factory=dict)
    # Transforms the file gives no ``...TransformStatus`` for (their status reads ``OK``):
    # the identity among them is PLUS's "not seen" (SendValidTransformsOnly="FALSE").
    unstated: frozenset[str] = frozenset()


# Per-frame fields that are the frame's own (the rest go to ``TrackedFrame.extra``).
_FRAME_FIELDS = ("Timestamp", "UnfilteredTimestamp", "FrameNumber", "ImageStatus")


def read_sequence(path: str | Path) -> list[TrackedFrame]:
    """The tracked frames of a tracked sequence file (:func:`read_recording` without its
    header)."""
    return read_recording(path)[1]


def read_recording(path: str | Path) -> tuple[dict[str, str], list[TrackedFrame]]:
    """The header fields and the tracked frames of a tracked sequence file, in order, in one
    reading: PLUS's ``.igs.mha`` (MetaIO) and ``.igs.nrrd`` (NRRD, the same per-frame fields
    as ``key:=value`` pairs), and the linear transform sequences 3D Slicer's Sequences module
    saves (``.seq.mha``), told apart by their content, not their name.

    Raises
    ------
    InputError
        Neither a MetaIO nor an NRRD header, a frame without a timestamp, timestamps that
        run backwards, a transform that is not 16 finite numbers, a transform the file says
        is ``OK`` that is not rigid (a rotation, det +1, to 1e-3, and the row 0 0 0 1), a
        frame's field given twice, a frame count (``DimSize``, ``sizes``) other than the
        frames held, or no frames where the header does not declare an empty sequence
        (``DimSize`` ending in 0).
    """
    path = regular_file(path, "a tracked sequence file (.igs.mha, .igs.nrrd, .seq.mha)")
    source = str(path)
    header, frames = _read_fields(path)
    if not frames:
        if _declares_no_frames(header):  # an empty session's recording: valid, no frames
            return header, []
        raise InputError(source, "frames", "at least one Seq_Frame", "none")
    out, previous = [], -np.inf
    for index in sorted(frames):
        frame = _frame(frames[index], index, source)
        if frame.timestamp_s < previous:
            raise InputError(
                source, f"Seq_Frame{index:04d}_Timestamp", "timestamps in order", "earlier"
            )
        previous = frame.timestamp_s
        out.append(frame)
    _check_frame_count(header, len(out), source)
    check_session_fields(header, out, source)
    return header, out


def read_header(path: str | Path) -> dict[str, str]:
    """The non-frame header fields (``DimSize``, custom fields such as a session's end; an
    NRRD's fields and key/value pairs as text)."""
    return _read_fields(regular_file(path, "a tracked sequence file"))[0]


def _declares_no_frames(header: dict[str, str]) -> bool:
    """Whether a header declares a sequence of no frames (MetaIO ``DimSize`` or NRRD
    ``sizes`` ending in 0), as ``navigate --record`` writes for a session without a frame."""
    size = header.get("DimSize", header.get("sizes", "")).split()
    return bool(size) and size[-1] == "0"


def _check_frame_count(header: dict[str, str], count: int, source: str) -> None:
    """A header's frame count (MetaIO ``DimSize``'s or NRRD ``sizes``' third value) must be
    the number of frames the file holds (a truncated or spliced file is refused)."""
    key = "DimSize" if "DimSize" in header else "sizes"
    size = header.get(key, "").strip("[]").split()  # pynrrd's sizes read as "[a b n]"
    if len(size) < 3:
        return
    if not size[-1].isdigit() or int(size[-1]) != count:
        raise InputError(source, key, f"{count} frames as the file holds", repr(size[-1]))


def _read_fields(path: Path) -> tuple[dict[str, str], dict[int, dict]]:
    """``(header, frames)``: the header's other fields, and per frame number its fields
    ``{name: (value, where)}`` (``where``: the file and line, as errors name it)."""
    with path.open("rb") as f:
        magic = f.read(4)
        f.seek(0)
        read = _nrrd_items if magic == b"NRRD" else _metaio_items
        items = read(f, str(path))
        header: dict[str, str] = {}
        frames: dict[int, dict] = {}
        for key, value, where in items:
            match = FIELD.match(key)
            if match is None:
                if key in header:  # a header field given twice: which one holds?
                    raise InputError(where, key, "once in the header", "again")
                header[key] = value
                continue
            fields = frames.setdefault(int(match.group(1)), {})
            name = match.group(2)
            if name in fields:  # a frame number given twice: never merged
                index, first = int(match.group(1)), fields[name][1].rpartition(":")[2]
                again = f"again (first on line {first})" if first.isdigit() else "again"
                raise InputError(where, f"Seq_Frame{index:04d}_{name}", "once per frame", again)
            fields[name] = (value, where)
    return header, frames


def _metaio_items(f, source: str):
    """``(key, value, where)`` of a MetaIO header, to its last line, ``ElementDataFile``
    (the binary image data, if any, follows and is not read)."""
    for number, raw in enumerate(f, start=1):
        if len(raw) > MAX_HEADER_LINE:
            raise InputError(f"{source}:{number}", "header", "text lines", "binary data")
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise InputError(f"{source}:{number}", "header", "ASCII text", "binary") from None
        if not line:
            continue
        key, sep, value = (part.strip() for part in line.partition("="))
        if not sep:
            raise InputError(f"{source}:{number}", "header", "Key = Value", repr(line[:40]))
        if number == 1 and key != "ObjectType":
            raise InputError(source, "ObjectType", "a MetaIO header (or NRRD)", repr(line[:40]))
        yield key, value, f"{source}:{number}"
        if key == "ElementDataFile":
            return
    raise InputError(source, "ElementDataFile", "the header's last line", "none")


def _nrrd_items(f, source: str):
    """``(key, value, where)`` of an NRRD header: its fields (``name: value``) as pynrrd
    parses and checks them, and its key/value pairs (``key:=value``: PLUS's per-frame
    fields); the data after the header (a gzipped image, often megabytes) is not read."""
    import nrrd

    with warnings.catch_warnings():
        # pynrrd warns of fields outside the NRRD spec (PLUS writes none): not our concern.
        warnings.simplefilter("ignore")
        try:
            header = nrrd.read_header(_HeaderLines(f, source))
        except InputError:
            raise
        except UnicodeDecodeError:
            raise InputError(source, "NRRD header", "ASCII text", "binary") from None
        except (nrrd.NRRDError, ValueError) as exc:  # pynrrd's own checks, or a line it splits
            what = " ".join(str(exc).split())[:80] or type(exc).__name__
            raise InputError(source, "NRRD header", "an NRRD header", what) from None
    for key, value in header.items():
        text = value if isinstance(value, str) else " ".join(str(value).split())
        yield key, text, source


class _HeaderLines:
    """A binary file's lines as text for pynrrd, each bounded (a header line longer than
    :data:`MAX_HEADER_LINE` is binary data, not read whole into memory)."""

    def __init__(self, f, source: str) -> None:
        self.f, self.source, self.number = f, source, 0

    def __iter__(self):
        return self

    def __next__(self) -> str:
        raw = self.f.readline(MAX_HEADER_LINE + 1)
        self.number += 1
        if not raw:
            raise StopIteration
        if len(raw) > MAX_HEADER_LINE:
            raise InputError(f"{self.source}:{self.number}", "header", "text lines", "binary")
        return raw.decode("ascii")


def _frame(fields: dict, index: int, source: str) -> TrackedFrame:
    """One frame's fields (``{name: (value, where)}``, ``where`` the file and line) read."""
    prefix = f"Seq_Frame{index:04d}_"
    if "Timestamp" not in fields:
        raise InputError(source, f"{prefix}Timestamp", "a timestamp", "none")
    t = _numbers(*fields["Timestamp"], f"{prefix}Timestamp", 1)[0]
    transforms, unstated = {}, set()
    for key, (value, where) in fields.items():
        match = TRANSFORM.match(key)
        if match is None or STATUS.match(key):
            continue
        tool = match.group(1)
        stated = fields.get(f"{tool}TransformStatus")
        status = status_word(stated[0]) if stated else "OK"
        if stated is None:
            unstated.add(tool)
        T = _numbers(value, where, f"{prefix}{key}", 16).reshape(4, 4)
        if status == "OK" and not rigid(T):  # a pose: a rotation and a translation
            raise InputError(where, f"{prefix}{key}", "a rigid transform", _not_rigid(T))
        transforms[tool] = (T, status)
    unfiltered = None
    if "UnfilteredTimestamp" in fields:
        name = f"{prefix}UnfilteredTimestamp"
        unfiltered = float(_numbers(*fields["UnfilteredTimestamp"], name, 1)[0])
    extra = {
        key: value
        for key, (value, _) in fields.items()
        if key not in _FRAME_FIELDS and not TRANSFORM.match(key) and not STATUS.match(key)
    }
    return TrackedFrame(float(t), transforms, unfiltered, extra, frozenset(unstated))


def _not_rigid(T: np.ndarray) -> str:
    """What makes a transform the file calls ``OK`` no pose (its last row, its rotation's
    determinant or orthonormality)."""
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        return f"last row {' '.join(f'{v:g}' for v in T[3])} (not 0 0 0 1)"
    if float(np.abs(T[:3, 3]).max()) >= 1e7:
        return f"a translation of {float(np.abs(T[:3, 3]).max()):.3g} mm (10 km or more)"
    R = T[:3, :3]
    error = float(np.abs(R @ R.T - np.eye(3)).max())
    return f"a 3x3 of determinant {np.linalg.det(R):.4g}, R R^T off the identity by {error:.2g}"


def _numbers(text: str, where: str, name: str, count: int) -> np.ndarray:
    """``count`` finite numbers in a field's text (``where``: its file and line)."""
    expected = "a finite number" if count == 1 else f"{count} finite numbers"
    try:
        values = np.array([float(v) for v in text.split()])
    except ValueError:
        raise InputError(where, name, expected, repr(text[:40])) from None
    if values.shape != (count,):
        raise InputError(where, name, expected, f"{values.size} values ({text[:40]!r})")
    if not np.all(np.isfinite(values)):
        raise InputError(where, name, expected, repr(text[:40]))
    return values


PLUS_HEADER = (
    ("ObjectType", "Image"),
    ("NDims", "3"),
    ("AnatomicalOrientation", "RAI"),
    ("BinaryData", "True"),
    ("BinaryDataByteOrderMSB", "False"),
    ("CenterOfRotation", "0 0 0"),
    ("CompressedData", "False"),
)
PLUS_HEADER_TAIL = (
    ("Kinds", "domain domain list"),
    ("ElementNumberOfChannels", "1"),
    ("ElementSpacing", "1 1 1"),
    ("ElementType", "MET_UCHAR"),
    ("Offset", "0 0 0"),
    ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
    ("UltrasoundImageOrientation", "XX"),
    ("UltrasoundImageType", "XX"),
)


# The header field that marks a file this system recorded: only such a file is replaced.
RECORDER_MARK = ("SpineNav_Recording", "spine-nav navigate --record")
MIN_STEP_S = 1e-6  # a Timestamp repeated by the tracker: the next frame 1 us later
# A tracker stamp this far before the previous one is its clock restarting (a tracker or PLUS
# restarted, a clock stepped), not frames out of order (one acquisition's tools share a stamp;
# acquisitions are ordered): the recording's time base restarts (see SequenceRecorder).
CLOCK_RESET_S = 0.005


def frame_lines(
    index: int,
    frame: TrackedFrame,
    fields: Mapping[str, str] | None = None,
    timestamp_s: float | None = None,
) -> list[str]:
    """The header lines of one frame, as PLUS writes them (numbers exact: repr):
    ``Timestamp`` (``timestamp_s``, else the frame's), ``UnfilteredTimestamp`` (the frame's,
    as the tracker stamped it), ``FrameNumber``, each tool's transform and status (no
    status for a tool in ``frame.unstated``: sent without one), and ``fields`` (more
    per-frame fields, e.g. a session's own)."""
    prefix = f"Seq_Frame{index:04d}_"
    lines = []
    for tool, (T, status) in frame.transforms.items():
        numbers = " ".join(repr(float(v)) for v in np.asarray(T, float).ravel())
        lines.append(f"{prefix}{tool}Transform = {numbers}")
        if tool not in frame.unstated:  # a transform the tracker sent without a status
            lines.append(f"{prefix}{tool}TransformStatus = {status}")
    stamp = frame.timestamp_s if timestamp_s is None else timestamp_s
    lines.append(f"{prefix}FrameNumber = {index}")
    lines.append(f"{prefix}Timestamp = {float(stamp)!r}")
    lines.append(f"{prefix}UnfilteredTimestamp = {float(frame.timestamp_s)!r}")
    lines.append(f"{prefix}ImageStatus = INVALID")
    for key, value in (fields or {}).items():
        lines.append(f"{prefix}{key} = {value}")
    return lines


class SequenceRecorder:
    """Write a PLUS sequence file frame by frame (see the module docstring).

    Each frame's ``Timestamp`` is its time stamp made strictly increasing (a tracker that
    repeats a stamp would make 3D Slicer's Sequences merge frames); ``UnfilteredTimestamp``
    keeps it as given. When the tracker's clock restarts (a stamp more than
    :data:`CLOCK_RESET_S` before the previous one), the time base restarts: ``Timestamp``
    goes on from the previous frame's by the time between the two frames (``elapsed_s``, the
    caller's clock) and then follows the tracker's new clock, its intervals intact (never a run
    of frames 1 us apart); :meth:`add` says so. The header carries :data:`RECORDER_MARK`. With
    no frame, the file is a valid empty sequence (``DimSize = 0 0 0``).
    """

    def __init__(self, path: str | Path, custom: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        folder = self.path.parent if str(self.path.parent) else Path(".")
        if not folder.is_dir():
            raise InputError(str(self.path), "output", "an existing folder", f"no {folder}")
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{self.path.name}.", suffix=".frames")
        self._frames_path = Path(tmp)
        self._frames = os.fdopen(fd, "w", newline="\n")
        self.custom = dict(custom or {})
        self.count = 0
        self._last_s: float | None = None
        self._last_raw_s: float | None = None
        self._offset_s = 0.0  # Timestamp minus the tracker's stamp (restarted time bases)

    def add(
        self,
        frame: TrackedFrame,
        fields: Mapping[str, str] | None = None,
        elapsed_s: float = MIN_STEP_S,
    ) -> tuple[float, float] | None:
        """Add a frame (``elapsed_s``: the time since the previous one, by the caller's clock,
        used when the tracker's clock restarts). Returns ``(previous stamp, this stamp)`` when
        the tracker's clock restarted at this frame, else None."""
        raw = float(frame.timestamp_s)
        reset = None
        if self._last_raw_s is not None and raw < self._last_raw_s - CLOCK_RESET_S:
            reset = (self._last_raw_s, raw)
            self._offset_s = self._last_s + max(float(elapsed_s), MIN_STEP_S) - raw
        stamp = raw + self._offset_s
        if self._last_s is not None and stamp < self._last_s + MIN_STEP_S:
            stamp = self._last_s + MIN_STEP_S
        self._last_s, self._last_raw_s = stamp, raw
        self._frames.write("\n".join(frame_lines(self.count, frame, fields, stamp)) + "\n")
        self.count += 1
        return reset

    def close(self) -> Path:
        """Put the complete file in place (header, frames, ``ElementDataFile``)."""
        from common.files import atomic_write

        self._frames.close()

        def write(f) -> None:
            for key, value in PLUS_HEADER:
                f.write(f"{key} = {value}\n")
            f.write(f"DimSize = 0 0 {self.count}\n")
            for key, value in PLUS_HEADER_TAIL:
                f.write(f"{key} = {value}\n")
            f.write(f"{RECORDER_MARK[0]} = {RECORDER_MARK[1]}\n")
            for key, value in self.custom.items():
                f.write(f"{key} = {value}\n")
            with self._frames_path.open() as frames:
                for line in frames:
                    f.write(line)
            f.write("ElementDataFile = LOCAL\n")

        try:
            return atomic_write(self.path, write)
        finally:
            self._frames_path.unlink(missing_ok=True)

    def discard(self) -> None:
        """Leave nothing behind (the session failed before it completed)."""
        self._frames.close()
        self._frames_path.unlink(missing_ok=True)


def write_sequence(
    path: str | Path, frames: Iterable[TrackedFrame], custom: Mapping[str, str] | None = None
) -> Path:
    """Write a whole PLUS sequence file atomically."""
    recorder = SequenceRecorder(path, custom)
    try:
        for frame in frames:
            recorder.add(frame)
    except BaseException:
        recorder.discard()
        raise
    return recorder.close()
