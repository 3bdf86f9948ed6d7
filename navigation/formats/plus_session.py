"""The session fields spine-nav adds to a PLUS sequence file it records (``SpineNav_*``:
per frame its arrival and processing times; in the header the session's start and end, its
connections, the watchdog's liveness, re-registrations and transport notes), and their check
when a recording is read back (:func:`navigation.formats.plus.read_recording`). PLUS and 3D
Slicer ignore them; a replay needs them to run the session at its own times."""

from __future__ import annotations

import json
import math

import numpy as np

from common.errors import InputError
from navigation.formats.igtl import rigid

# Per-frame fields of a recording of ours: when the frame arrived and when it was processed
# (session clock, s; no processed time: superseded), for a replay at the same times.
ARRIVAL_FIELD, PROCESSED_FIELD = "SpineNavArrival_s", "SpineNavProcessed_s"
# Header fields of a recording of ours (the session's, not the frames').
START_FIELD, END_FIELD = "SpineNav_SessionStart_s", "SpineNav_SessionEnd_s"
CONNECTIONS_FIELD, REREGISTRATION_PREFIX = "SpineNav_Connections", "SpineNav_Reregistration_"
NOTE_PREFIX = "SpineNav_Note_"  # a transport note (JSON: time_s, note), numbered
# The live ticks that carried the tracker's liveness beyond its last frame (a message of
# another type, an IMAGE, came after it): ``tick:data`` pairs, session clock (s).
LIVENESS_FIELD = "SpineNav_Liveness"


def session_time(text: str | None) -> float | None:
    """A recorded time (s), or None when absent or not a finite number."""
    try:
        value = float(text) if text is not None else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


MAX_SPAN_S = 24 * 3600.0  # a session longer than a day is not one (its ticks, 10 a second)


def check_session_fields(header: dict[str, str], frames: list, source: str) -> None:
    """Refuse a recording whose session fields (ours: ``SpineNav_*``) are not what
    ``navigate --record`` writes, naming the file and the field: times not finite, a span
    over :data:`MAX_SPAN_S`, connections not ``t:0|1``, a re-registration that is not a
    rigid ``T_ref_ct`` with finite check points, a note without its time.

    Raises
    ------
    InputError
        The first field that is not so.
    """
    # The session's clock: its start and end, each frame's processing (or arrival) time; a
    # file without them (PLUS's): the frames' Timestamps. Every time of it within a day.
    times = [_frame_time(f, k, source) for k, f in enumerate(frames)]
    for name in (START_FIELD, END_FIELD):
        if name in header:
            times.append(_field_time(header[name], source, name))
    for item in header.get(CONNECTIONS_FIELD, "").split():
        t, _, up = item.partition(":")
        times.append(_field_time(t, source, CONNECTIONS_FIELD))
        if up not in ("0", "1"):
            raise InputError(source, CONNECTIONS_FIELD, "t:1 or t:0 items", repr(item[:40]))
    for item in header.get(LIVENESS_FIELD, "").split():
        tick, sep, data = item.partition(":")
        if not sep:
            raise InputError(source, LIVENESS_FIELD, "tick:data items", repr(item[:40]))
        times += [_field_time(v, source, LIVENESS_FIELD) for v in (tick, data)]
    for key, value in header.items():
        if key.startswith(REREGISTRATION_PREFIX):
            times.append(_reregistration(value, source, key))
        elif key.startswith(NOTE_PREFIX):
            data = _json_object(value, source, key)
            times.append(_json_time(data.get("time_s"), source, f"{key}.time_s"))
            if not isinstance(data.get("note"), str):
                raise InputError(source, f"{key}.note", "a text", repr(data.get("note"))[:40])
    span = max(times) - min(times) if times else 0.0
    if span > MAX_SPAN_S:
        raise InputError(source, "session", f"a span within {MAX_SPAN_S:g} s", f"{span:.3g} s")


def _frame_time(frame, index: int, source: str) -> float:
    """A frame's time on the session's clock: when it was processed (or, superseded, when it
    arrived), each finite when given; a frame of PLUS's: its Timestamp."""
    own = None
    for key in (ARRIVAL_FIELD, PROCESSED_FIELD):
        if key in frame.extra:
            own = _field_time(frame.extra[key], source, f"Seq_Frame{index:04d}_{key}")
    return frame.timestamp_s if own is None else own


def _field_time(text: str, source: str, name: str) -> float:
    """A header field's time (text, s), finite."""
    t = session_time(text)
    if t is None:
        raise InputError(source, name, "a finite time (s)", repr(text)[:40])
    return t


def _json_time(value, source: str, name: str) -> float:
    """A JSON field's time: a finite number (s), not text."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(source, name, "a finite time (s, a number)", repr(value)[:40])
    return float(value)


def _json_object(value: str, source: str, name: str) -> dict:
    try:
        data = json.loads(value)
    except ValueError:
        data = None
    if not isinstance(data, dict):
        raise InputError(source, name, "a JSON object", repr(value[:40]))
    return data


def _reregistration(value: str, source: str, name: str) -> float:
    """A recorded re-registration (a rigid ``T_ref_ct``, finite check points): its time."""
    data = _json_object(value, source, name)
    t = _json_time(data.get("time_s"), source, f"{name}.time_s")
    try:
        T = np.array(data.get("T_ref_ct"), float)
        points = {k: np.array(v, float) for k, v in dict(data.get("check_points_ref")).items()}
    except (TypeError, ValueError):
        raise InputError(source, name, "T_ref_ct (4x4) and check_points_ref", "other") from None
    if T.shape != (4, 4) or not rigid(T):
        raise InputError(source, f"{name}.T_ref_ct", "a rigid 4x4 transform", "not")
    for point, p in points.items():
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError(source, f"{name}.check_points_ref.{point}", "3 finite mm", "not")
    return t
