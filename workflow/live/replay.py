"""``navigate --replay``: a recorded session run through the live session's own path.

:func:`replay_events` orders a recording's events as the live loop met them, at the recorded
times: the watchdog ticks (with the tracker's liveness the live tick carried), a connection
made, a transport note (logged again, not printed), the frames (a frame superseded live is
superseded again: counted, never shown), a connection lost, a re-registration.
:func:`run_replay` feeds them to the same :class:`workflow.live.session.Session` methods the live
loop calls, so a replay gives the live session's statuses and events, byte for byte. A file
PLUS or 3D Slicer wrote (no times of ours): each frame arrives and is processed at its
``Timestamp``, connected for the frames it holds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import replace

import numpy as np

from navigation.formats.plus import TrackedFrame
from navigation.formats.plus_session import (
    CONNECTIONS_FIELD,
    END_FIELD,
    LIVENESS_FIELD,
    NOTE_PREFIX,
    REREGISTRATION_PREFIX,
    START_FIELD,
    session_time,
)
from navigation.live.watchdog import Connection, Frame, Reregistration, Tick, tool_reading
from workflow.live.session import (
    ARRIVAL_FIELD,
    PROCESSED_FIELD,
    TICK_S,
    TOOL_OF,
    Session,
    tick_due,
)

# Order of events at one time: ticks, a connection made, a transport note, frames, a
# connection lost, a re-registration.
ORDER = {"tick": 0, "up": 1, "note": 2, "frame": 3, "superseded": 3, "down": 4, "registration": 5}


def _replayed_frame(f: TrackedFrame, tool_of: dict[str, str]) -> tuple[str, Frame]:
    """A recorded frame as the live loop met it: ``("frame" | "superseded", Frame)``."""
    readings, said = {}, {}
    for name, (T, status) in f.transforms.items():
        if name in tool_of:
            pose, word = tool_reading(T, None if name in f.unstated else status)
            readings[tool_of[name]] = pose
            if word is not None:
                said[tool_of[name]] = word
    arrival = session_time(f.extra.get(ARRIVAL_FIELD))
    processed = session_time(f.extra.get(PROCESSED_FIELD))
    stamp = f.unfiltered_s if f.unfiltered_s is not None else f.timestamp_s
    if arrival is not None and processed is None:  # superseded live: never processed
        return "superseded", Frame(arrival, readings, arrival, said, stamp)
    t = processed if processed is not None else f.timestamp_s
    return "frame", Frame(t, readings, t if arrival is None else arrival, said, stamp)


def _session_events(header: dict[str, str], first: float, last: float) -> list[tuple]:
    """A recording's connection changes, re-registrations and watchdog ticks."""
    events = []
    connections = header.get(CONNECTIONS_FIELD)
    if connections is not None:  # ours (empty: the session never connected)
        for item in connections.split():
            t, _, up = item.partition(":")
            kind = "up" if up == "1" else "down"
            events.append((float(t), ORDER[kind], kind, None))
    else:  # a file PLUS wrote: connected for the frames it holds
        events.append((first, ORDER["up"], "up", None))
    for key, value in sorted(header.items()):
        if key.startswith(REREGISTRATION_PREFIX):
            data = json.loads(value)
            events.append((data["time_s"], ORDER["registration"], "registration", data))
        elif key.startswith(NOTE_PREFIX):
            data = json.loads(value)
            events.append((data["time_s"], ORDER["note"], "note", data["note"]))
    liveness = {}
    for item in header.get(LIVENESS_FIELD, "").split():
        tick, _, data = item.partition(":")
        if session_time(tick) is not None and session_time(data) is not None:
            liveness[round(float(tick), 6)] = float(data)
    start = float(header.get(START_FIELD, first))
    end = float(header.get(END_FIELD, last))
    k = math.floor(start / TICK_S + 1e-9) + 1
    while k * TICK_S <= end + 1e-9:
        t = round(k * TICK_S, 6)
        events.append((t, ORDER["tick"], "tick", liveness.get(t)))
        k += 1
    return events


def replay_events(
    frames: list[TrackedFrame], header: dict[str, str], tool_of: dict[str, str] | None = None
) -> Iterator[tuple]:
    """A recording's events in the order the live loop met them: ``(time, order, kind,
    payload)``, kind one of :data:`ORDER`."""
    tool_of = TOOL_OF if tool_of is None else tool_of
    events = []
    for f in frames:
        kind, frame = _replayed_frame(f, tool_of)
        events.append((frame.time_s, ORDER[kind], kind, frame))
    processed = [e[0] for e in events if e[2] == "frame"]
    first, last = min(processed, default=0.0), max(processed, default=0.0)
    events += _session_events(header, first, last)
    events.sort(key=lambda e: (e[0], e[1]))
    yield from events


def run_replay(session: Session, header: dict[str, str], frames: list[TrackedFrame]) -> float:
    """Run a recorded session (its header and frames, :func:`navigation.formats.plus.
    read_recording`) through ``session`` (as fast as it goes); returns its end."""
    for f in frames:  # a device not used: named once in the log, counted per frame
        for name in f.transforms:
            if name not in session.tool_of:
                session.not_used(name, f.timestamp_s)
    end = 0.0
    for t, _, kind, payload in replay_events(frames, header, session.tool_of):
        end = max(end, t)
        if kind == "tick":
            if tick_due(session, t):
                session.handle(Tick(t, payload))
        elif kind == "note":
            session.note(payload, t, echo=False)
        elif kind in ("frame", "superseded"):
            session.process(payload, kind == "superseded")
        elif kind == "registration":
            session.scene = replace(
                session.scene,
                T_ref_ct=np.array(payload["T_ref_ct"]),
                check_points_ref={k: np.array(v) for k, v in payload["check_points_ref"].items()},
            )
            session.handle(Reregistration(t))
        else:
            session.handle(Connection(t, kind == "up"))
    return end
