"""``spine-nav navigate``'s session: the tracker's stream in, statuses and transforms out, the
log, the recording, the robot corrections (the edge around :func:`navigation.live.step`).

One thread, one loop. Each turn, at session time ``now`` (monotonic, microseconds), in this
order: the watchdog ticks due (every 0.1 s of session time without a frame), a connection made,
the frames read (stamped ``now``), a connection lost. A replay (:func:`replay_events`) orders a
recording's events the same way, so it gives the same statuses, byte for byte. Messages are
grouped into frames: the TRANSFORMs of the session's tools with one header timestamp (within
5 ms: PLUS stamps one acquisition's tools alike, other servers as they pack them); a tool
repeated starts the next frame.
"""

from __future__ import annotations

import json
import math
import selectors
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from common.errors import SpineNavError
from common.files import write_json
from navigation.formats.igtl import Message, point_message, string_message, transform_message
from navigation.formats.plus import SequenceRecorder, TrackedFrame, read_header
from navigation.formats.status import status_line
from navigation.guidance import TrackedScene, command_for
from navigation.live import (
    TOOLS,
    Connection,
    Frame,
    LiveScene,
    Reregistration,
    Step,
    Tick,
    Watch,
    corrected,
    plan_points_ras,
    slicer_transforms,
    step,
)
from navigation.tolerances import TOL

TICK_S = 0.1
# Messages of one tracker acquisition: PLUS stamps them alike; a server that stamps each
# message as it packs it (pyigtl's, unless told) stamps them microseconds apart.
SAME_FRAME_S = 0.005
DEVICE = {tool: f"{tool}ToTracker" for tool in TOOLS}
TOOL_OF = {device: tool for tool, device in DEVICE.items()}
LATENCY_BIN_S = 1e-5
LATENCY_BINS = 20_000  # up to 200 ms; beyond counts in the last bin
# Order of events at one time: ticks, a connection made, frames, a connection lost.
ORDER = {"tick": 0, "up": 1, "frame": 2, "down": 3, "registration": 4}


@dataclass
class Latency:
    """Arrival-to-sent times in a fixed histogram (flat memory over any session length)."""

    counts: np.ndarray = field(default_factory=lambda: np.zeros(LATENCY_BINS, np.int64))
    worst_s: float = 0.0

    def add(self, seconds: float) -> None:
        self.counts[min(int(seconds / LATENCY_BIN_S), LATENCY_BINS - 1)] += 1
        self.worst_s = max(self.worst_s, seconds)

    def percentile_ms(self, q: float) -> float | None:
        total = int(self.counts.sum())
        if not total:
            return None
        k = int(np.searchsorted(np.cumsum(self.counts), math.ceil(q / 100.0 * total)))
        return round((k + 1) * LATENCY_BIN_S * 1e3, 3)


@dataclass
class Session:
    """Everything one session writes and sends, around the pure step."""

    scene: LiveScene
    robot: object | None = None
    q_mm: np.ndarray | None = None
    status_file: object | None = None
    events_file: object | None = None
    server: object | None = None
    command_out: Path | None = None
    recorder: SequenceRecorder | None = None
    watch: Watch = field(default_factory=Watch)
    last_frame_s: float | None = None
    last_check: dict | None = None
    counts: Counter = field(default_factory=Counter)
    states: Counter = field(default_factory=Counter)
    latency: Latency = field(default_factory=Latency)
    # From the tracker's own timestamp (when it stamps wall-clock time, as PLUS and
    # tracker-sim do) to the status sent: transit included.
    latency_from_stamp: Latency = field(default_factory=Latency)
    corrections: int = 0
    started_epoch_s: float = 0.0
    # Called with each status and the step's transforms (``navigate --view``); must not block.
    observer: object | None = None
    _slicer: tuple | None = None

    def handle(self, event) -> Step:
        result = step(self.watch, self.scene, event)
        self.watch = result.watch
        if isinstance(event, Frame):
            self.last_frame_s = event.time_s
        self.states[result.status["state"]] += 1
        line = status_line(result.status)  # one rendering, for the log and for viewers
        if self.status_file is not None:
            self.status_file.write(line)
        for e in result.events:
            if e["event"] == "reference check":
                self.last_check = e
            self._log(e)
        if result.correction_due:
            self._correct(event.time_s, result.status)
        if self.server is not None:
            self.server.send(self._outgoing(result, line.rstrip("\n")))
        if self.observer is not None:
            self.observer(result.status, result.outputs)
        return result

    def _log(self, entry: dict) -> None:
        self.counts[f"event: {entry['event']}"] += 1
        if self.events_file is not None:
            self.events_file.write(status_line(entry))

    def _outgoing(self, result: Step, status_json: str) -> bytes:
        stamp = time.time()
        if self._slicer is None or self._slicer[0] is not self.scene:  # once per registration
            self._slicer = (
                self.scene,
                b"".join(
                    transform_message(n, T, stamp) for n, T in slicer_transforms(self.scene).items()
                ),
            )
        data = [self._slicer[1]]
        for name, T in result.outputs.items():
            if T is not None:
                data.append(transform_message(name, T, stamp))
        data.append(string_message("NavigationStatus", status_json, stamp))
        return b"".join(data)

    def greeting(self) -> bytes:
        """What a viewer gets on connecting: the plan's points in RAS and the registration."""
        stamp = time.time()
        return point_message("PlanPoints", plan_points_ras(self.scene), stamp, "Plan") + b"".join(
            transform_message(n, T, stamp) for n, T in slicer_transforms(self.scene).items()
        )

    def _correct(self, t: float, status: dict) -> None:
        """A robot correction for the tube as tracked now (never beyond a limit: the solver
        refuses); written to ``--command-out``. Without a robot model, noted once."""
        if self.robot is None or self.q_mm is None:
            if not self.counts["no robot noted"]:
                self._log(
                    {"event": "correction", "time_s": t, "result": "no --robot: not computed"}
                )
            self.counts["no robot noted"] += 1
            self.watch = corrected(self.watch, t)
            return
        w = self.watch
        tracked = TrackedScene(w.poses["Reference"], w.poses["RobotMarker"])
        entry = {"event": "correction", "time_s": t, "frame": w.frames}
        try:
            cmd = command_for(
                self.robot,
                self.q_mm,
                tracked,
                self.scene.T_ref_ct,
                self.scene.T_robot_marker_guide,
                self.scene.trajectory,
                self.scene.standoff_mm,
            )
        except SpineNavError as exc:  # a limit, the tube's design check, FK: no command
            self._log({**entry, "result": f"refused: {' '.join(str(exc).split())}"})
        else:
            self.q_mm = cmd.q_mm
            self.corrections += 1
            self._log({**entry, "result": "commanded", "legs_mm": [round(v, 4) for v in cmd.q_mm]})
            if self.command_out is not None:
                self._write_command(cmd, t, status)
        self.watch = corrected(self.watch, t)

    def _write_command(self, cmd, t: float, status: dict) -> None:
        from workflow.formats import robot_command_dict, write_robot_command

        check = self.last_check
        reference = (
            {"checked": True, "shift_mm": {check["point"]: check["shift_mm"]}}
            if check
            else {"checked": False}
        )
        out = robot_command_dict(
            self.scene.trajectory.name, cmd, self.scene.standoff_mm, reference, {"checked": False}
        )
        out["session"] = {
            "time_s": t,
            "frame": status["frame"],
            "entry_offset_mm": status["entry_offset_mm"],
            "angle_deg": status["angle_deg"],
        }
        write_robot_command(self.command_out, out)

    def record(self, frame: Frame) -> None:
        if self.recorder is not None:
            self.recorder.add(
                TrackedFrame(
                    frame.time_s,
                    {
                        DEVICE[tool]: (T, "OK") if T is not None else (np.eye(4), "MISSING")
                        for tool, T in frame.readings.items()
                    },
                )
            )


def group_frames(
    messages: Iterable[Message], t: float, counts: Counter, stamps: list | None = None
) -> list[Frame]:
    """The session's frames in a burst of messages (see the module docstring); ``stamps``
    receives each frame's tracker timestamp (the messages' header time, s)."""
    frames: list[dict] = []
    stamp = None
    for m in messages:
        if m.message_type != "TRANSFORM":
            counts[f"ignored {m.message_type}"] += 1
            continue
        tool = TOOL_OF.get(m.device_name)
        if tool is None:
            counts["other devices"] += 1
            continue
        if not frames or abs(m.timestamp - stamp) > SAME_FRAME_S or tool in frames[-1]:
            frames.append({})
            stamp = m.timestamp
            if stamps is not None:
                stamps.append(stamp)
        frames[-1][tool] = m.matrix if m.status == "OK" else None
    return [Frame(t, readings) for readings in frames]


def tick_due(session: Session, g: float) -> bool:
    """A watchdog tick at grid time ``g`` reports only when no frame came in the period."""
    return session.last_frame_s is None or session.last_frame_s <= g - TICK_S + 1e-9


def replay_events(frames: list[TrackedFrame], header: dict[str, str]) -> Iterator[tuple]:
    """A recording's events in the order the live loop met them: ``(time, kind, payload)``."""
    events = []
    for f in frames:
        readings = {
            TOOL_OF[name]: (T if status == "OK" else None)
            for name, (T, status) in f.transforms.items()
            if name in TOOL_OF
        }
        events.append((f.timestamp_s, ORDER["frame"], "frame", readings))
    first, last = frames[0].timestamp_s, frames[-1].timestamp_s
    connections = header.get("SpineNav_Connections")
    if connections:
        for item in connections.split():
            t, _, up = item.partition(":")
            kind = "up" if up == "1" else "down"
            events.append((float(t), ORDER[kind], kind, None))
    else:  # a file PLUS wrote: connected for the frames it holds
        events.append((first, ORDER["up"], "up", None))
    for key, value in sorted(header.items()):
        if key.startswith("SpineNav_Reregistration_"):
            data = json.loads(value)
            events.append((data["time_s"], ORDER["registration"], "registration", data))
    start = float(header.get("SpineNav_SessionStart_s", first))
    end = float(header.get("SpineNav_SessionEnd_s", last))
    k = math.floor(start / TICK_S + 1e-9) + 1
    while k * TICK_S <= end + 1e-9:
        events.append((round(k * TICK_S, 6), ORDER["tick"], "tick", None))
        k += 1
    events.sort(key=lambda e: (e[0], e[1]))
    yield from events


def run_replay(session: Session, frames: list[TrackedFrame], path: Path) -> None:
    """Run a recorded session through ``session`` (as fast as it goes)."""
    for t, _, kind, payload in replay_events(frames, read_header(path)):
        if kind == "tick":
            if tick_due(session, t):
                session.handle(Tick(t))
        elif kind == "frame":
            session.handle(Frame(t, payload))
        elif kind == "registration":
            session.scene = replace(
                session.scene,
                T_ref_ct=np.array(payload["T_ref_ct"]),
                check_points_ref={k: np.array(v) for k, v in payload["check_points_ref"].items()},
            )
            session.handle(Reregistration(t))
        else:
            session.handle(Connection(t, kind == "up"))


@dataclass
class LiveLinks:
    """The sockets of a live session and what it needs to record about them."""

    tracker: object
    server: object | None
    connections: list[str] = field(default_factory=list)
    reregistrations: list[str] = field(default_factory=list)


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
    if links.server is not None:
        selector.register(links.server.listener, selectors.EVENT_READ)
    tracker, server = links.tracker, links.server
    next_tick = TICK_S
    registered, connected_at = None, 0.0
    if started is not None:
        started()
    try:
        while True:
            now = clock()
            while next_tick <= now + 1e-9:
                if tick_due(session, next_tick):
                    session.handle(Tick(round(next_tick, 6)))
                next_tick = round(next_tick + TICK_S, 6)
            if seconds is not None and now >= seconds:
                return now
            if tracker.try_connect(time.monotonic()):
                selector.register(tracker.sock, selectors.EVENT_READ)
                registered, connected_at = tracker.sock, now
                links.connections.append(f"{now!r}:1")
                session.handle(Connection(now, True))
            last = max(session.watch.last_data_s or 0.0, connected_at)
            if tracker.connected and now - last > TOL.live_no_data_s:
                tracker.close()  # connected but silent: a hung tracker; reconnect
            messages, _ = tracker.read()
            arrival = time.perf_counter()
            stamps: list[float] = []
            for frame, stamp in zip(
                group_frames(messages, now, session.counts, stamps), stamps, strict=True
            ):
                session.record(frame)
                session.handle(frame)
                session.latency.add(time.perf_counter() - arrival)
                behind = time.time() - stamp
                if 0.0 <= behind < 60.0:  # a wall-clock stamp of this machine's
                    session.latency_from_stamp.add(behind)
            if registered is not None and not tracker.connected:
                selector.unregister(registered)
                registered = None
                links.connections.append(f"{now!r}:0")
                session.handle(Connection(now, False))
            if server is not None:
                for peer in server.accept():
                    server.send(session.greeting(), to=[peer])
                server.discard_incoming()
                server.flush()
            if registration_watch is not None:
                change = registration_watch(now)
                if change is not None:
                    session.scene = change["scene"]
                    links.reregistrations.append(json.dumps(change["record"]))
                    session.handle(Reregistration(now))
            wait = max(0.0, min(next_tick - clock(), 0.05))
            if seconds is not None:
                wait = min(wait, max(0.0, seconds - clock()))
            if registered is None and not tracker.connected:
                wait = min(wait, max(0.0, tracker.next_attempt - time.monotonic()))
            selector.select(timeout=wait)
    finally:
        selector.close()
        tracker.close()


def summary(session: Session, links: LiveLinks | None, end_s: float, memory: dict) -> dict:
    """The session's summary (``summary.json``): counts, time in each state, latency."""
    tracker = links.tracker if links is not None else None
    return {
        "end_s": end_s,
        "frames": session.watch.frames,
        "statuses_by_state": dict(session.states),
        "corrections": session.corrections,
        "dropped": dict(tracker.deframer.dropped) if tracker is not None else {},
        "tracker": dict(tracker.counts) if tracker is not None else {},
        "viewers": dict(links.server.counts) if links is not None and links.server else {},
        "ignored": {k: v for k, v in session.counts.items() if not k.startswith("event")},
        "events": {k[7:]: v for k, v in session.counts.items() if k.startswith("event: ")},
        "latency_ms": _latency(session.latency) if links is not None else None,
        "latency_from_tracker_stamp_ms": (
            _latency(session.latency_from_stamp) if links is not None else None
        ),
        "started_epoch_s": session.started_epoch_s if links is not None else None,
        "memory_mb": memory,
    }


def _latency(h: Latency) -> dict:
    return {
        "p50": h.percentile_ms(50),
        "p99": h.percentile_ms(99),
        "max": round(h.worst_s * 1e3, 3),
        "frames": int(h.counts.sum()),
    }


def write_summary(path: Path, data: dict) -> None:
    write_json(path, data)
