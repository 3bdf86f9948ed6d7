"""``navigate``'s live loop: the tracker connection and the viewers around a
:class:`workflow.live.session.Session`.

One thread, one loop. Each turn, at session time ``now`` (monotonic, s), in this order: the
watchdog ticks due (every 0.1 s of session time without a frame), a connection made, the frames
read, a connection lost. Each frame keeps its arrival time (when its bytes came off the socket)
and the tracker's time stamp, and is processed at its own session time; of the frames one read
brings, one superseded by a later one of the same tools is not processed (it is recorded, and
counted). A replay (:mod:`workflow.live.replay`) meets the same events at the recorded
times, through the same session methods.
"""

from __future__ import annotations

import json
import selectors
import time
from dataclasses import dataclass, field, replace

from navigation.live.watchdog import Connection, Reregistration, Tick
from navigation.tolerances import TOL
from workflow.live.session import TICK_S, Session, superseded, tick_due


@dataclass
class LiveLinks:
    """The sockets of a live session and what it needs to record about them: the connection
    changes, the re-registrations, the ticks that carried the tracker's liveness beyond its
    last frame (``tick:data``, for a replay's ticks)."""

    tracker: object
    server: object | None
    connections: list[str] = field(default_factory=list)
    reregistrations: list[str] = field(default_factory=list)
    liveness: list[str] = field(default_factory=list)


class _Ticks:
    """The watchdog's ticks, due every ``TICK_S`` of session time, in time order with the
    frames (as a replay meets them)."""

    def __init__(self, session: Session, links: LiveLinks) -> None:
        self.session, self.links, self.next = session, links, TICK_S

    def until(self, t: float) -> None:
        session, tracker = self.session, self.links.tracker
        while self.next <= t + 1e-9:
            if tick_due(session, self.next):
                last = tracker.last_message_s  # only what had arrived by the tick counts
                data = last if last is not None and last <= self.next else None
                known = session.watch.last_data_s
                if data is not None and (known is None or data > known):
                    self.links.liveness.append(f"{round(self.next, 6)!r}:{data!r}")
                session.handle(Tick(round(self.next, 6), data))
            self.next = round(self.next + TICK_S, 6)


def run_live(
    session: Session,
    links: LiveLinks,
    seconds: float | None,
    registration_watch=None,
    started=None,
) -> float:
    """The live loop until ``seconds`` (or an interrupt); returns the session's end time."""
    start = time.monotonic()
    session.started_epoch_s = time.time()

    def clock() -> float:
        return round(time.monotonic() - start, 6)

    selector = selectors.DefaultSelector()
    tracker, server = links.tracker, links.server
    if server is not None:
        selector.register(server.listener, selectors.EVENT_READ)
        server.note = lambda text: session.note(text, clock())
    tracker.note = lambda text: session.note(text, clock())
    ticks = _Ticks(session, links)
    link = {"registered": None, "connected_at": 0.0}
    if started is not None:
        started()
    try:
        while True:
            now = clock()
            ticks.until(now)
            if seconds is not None and now >= seconds:
                return now
            _tracker_turn(session, links, selector, link, clock, ticks)
            if server is not None:
                _serve(session, server)
            if registration_watch is not None:
                _reregister(session, links, registration_watch, clock())
            wait = max(0.0, min(ticks.next - clock(), 0.05))
            if seconds is not None:
                wait = min(wait, max(0.0, seconds - clock()))
            if link["registered"] is None and not tracker.connected:
                wait = min(wait, max(0.0, tracker.next_attempt - time.monotonic()))
            selector.select(timeout=wait)
    finally:
        selector.close()
        tracker.close()


def _tracker_turn(session: Session, links: LiveLinks, selector, link: dict, clock, ticks) -> None:
    """The tracker's part of a turn: a connection made, a silent one closed (a hung tracker:
    no message for ``live_no_data_s``), the frames read, a connection lost."""
    tracker, now = links.tracker, clock()
    if tracker.try_connect(time.monotonic()):
        selector.register(tracker.sock, selectors.EVENT_READ)
        link["registered"], link["connected_at"] = tracker.sock, now
        links.connections.append(f"{now!r}:1")
        session.handle(Connection(now, True))
    last = max(tracker.last_message_s or 0.0, link["connected_at"])
    if tracker.connected and now - last > TOL.live_no_data_s:
        session.note(f"no message for {now - last:.1f} s: reconnecting", now)
        tracker.close()  # connected but silent (or garbage): a hung tracker
    _read_tracker(session, tracker, clock, ticks.until)
    if link["registered"] is not None and not tracker.connected:
        selector.unregister(link["registered"])
        link["registered"] = None
        now = clock()
        links.connections.append(f"{now!r}:0")
        session.handle(Connection(now, False))


def recording_fields(session: Session, links: LiveLinks, end_s: float) -> dict[str, str]:
    """The header fields a live session's recording carries for its replay
    (:mod:`workflow.live.replay`): the session's span, the connection changes, the
    re-registrations, the ticks' liveness, the transport notes."""
    from navigation.formats.plus_session import (
        CONNECTIONS_FIELD,
        END_FIELD,
        LIVENESS_FIELD,
        NOTE_PREFIX,
        REREGISTRATION_PREFIX,
        START_FIELD,
    )

    fields = {
        START_FIELD: "0.0",
        END_FIELD: repr(end_s),
        CONNECTIONS_FIELD: " ".join(links.connections),
        **{f"{REREGISTRATION_PREFIX}{k:03d}": r for k, r in enumerate(links.reregistrations)},
    }
    if links.liveness:
        fields[LIVENESS_FIELD] = " ".join(links.liveness)
    for k, note in enumerate(session.notes):
        fields[f"{NOTE_PREFIX}{k:04d}"] = json.dumps(note)
    return fields


def _read_tracker(session: Session, tracker, clock, ticks_until) -> None:
    """One bounded read of the tracker: its frames processed, each at its own time (the ticks
    due before it first), those superseded within the read recorded and counted only."""
    frames = [
        f
        for arrival, messages in tracker.read(clock)[0]
        for f in session.frames_of(messages, arrival)
    ]
    for frame, old in zip(frames, superseded(frames), strict=True):
        if not old:
            frame = replace(frame, time_s=clock())
            ticks_until(frame.time_s)
        session.process(frame, old)
        if old:
            continue
        session.latency.add(clock() - frame.arrival_s)
        behind = time.time() - (frame.tracker_s or 0.0)
        if 0.0 <= behind < 60.0:  # a wall-clock stamp of this machine's
            session.latency_from_stamp.add(behind)


def _serve(session: Session, server) -> None:
    for peer in server.accept():
        server.send(session.greeting(), to=[peer])
    server.discard_incoming()
    server.flush()


def _reregister(session: Session, links: LiveLinks, registration_watch, now: float) -> None:
    change = registration_watch(now)
    if change is not None:
        session.scene = change["scene"]
        links.reregistrations.append(json.dumps(change["record"]))
        session.handle(Reregistration(now))
