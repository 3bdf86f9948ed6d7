"""``spine-nav navigate``'s session: the tracker's stream in, statuses and transforms out, the
log, the recording, the robot corrections (the edge around :func:`navigation.live.step`).

One thread, one loop. Each turn, at session time ``now`` (monotonic, microseconds), in this
order: the watchdog ticks due (every 0.1 s of session time without a frame), a connection made,
the frames read, a connection lost. Each frame keeps its arrival time (when its bytes came off
the socket) and the tracker's time stamp, and is processed at its own session time; of the
frames one read brings, one superseded by a later one of the same tools is not processed (it
is recorded, and counted). A replay (:func:`replay_events`) orders a recording's events the same
way, at the recorded times, so it gives the same statuses, byte for byte. Messages are grouped
into frames: the TRANSFORMs (and POSITIONs) of the session's tools with one header timestamp
(within 5 ms: PLUS stamps one acquisition's tools alike, other servers as they pack them); a
tool repeated starts the next frame. A tool reported not OK (``TransformStatus``), or sent as
the identity by a stream without statuses (PLUS, ``SendValidTransformsOnly="FALSE"``), is not
seen.

A caller may watch the session: ``Session.observer(status, outputs)`` is called after each
status (the status dict as logged, the step's transforms); it must return quickly.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import selectors
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from common.errors import SpineNavError
from common.files import write_json
from navigation.formats.igtl import (
    Message,
    is_identity,
    point_message,
    string_message,
    transform_message,
)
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
ROLES = {"reference": "Reference", "stylus": "Stylus", "robot-marker": "RobotMarker"}
# Latency histogram: 10 us bins to 100 ms, then 1 ms bins to 10 s (flat memory).
LATENCY_FINE_S, LATENCY_FINE_BINS = 1e-5, 10_000
LATENCY_COARSE_S, LATENCY_MAX_S = 1e-3, 10.0
LATENCY_BINS = LATENCY_FINE_BINS + int((LATENCY_MAX_S - 0.1) / LATENCY_COARSE_S) + 1
# Per-frame fields of a recording of ours: when the frame arrived and when it was processed
# (session clock, s; no processed time: superseded), for a replay at the same times.
ARRIVAL_FIELD, PROCESSED_FIELD = "SpineNavArrival_s", "SpineNavProcessed_s"
# Order of events at one time: ticks, a connection made, frames, a connection lost.
ORDER = {"tick": 0, "up": 1, "frame": 2, "down": 3, "registration": 4}


@dataclass
class Latency:
    """Arrival-to-sent times in a fixed histogram (flat memory over any session length)."""

    counts: np.ndarray = field(default_factory=lambda: np.zeros(LATENCY_BINS, np.int64))
    worst_s: float = 0.0

    def add(self, seconds: float) -> None:
        seconds = max(0.0, seconds)
        if seconds < LATENCY_FINE_BINS * LATENCY_FINE_S:
            k = int(seconds / LATENCY_FINE_S)
        else:
            k = LATENCY_FINE_BINS + int((seconds - 0.1) / LATENCY_COARSE_S)
        self.counts[min(k, LATENCY_BINS - 1)] += 1
        self.worst_s = max(self.worst_s, seconds)

    def percentile_ms(self, q: float) -> float | None:
        """The upper edge of the bin holding the q-th percentile (ms)."""
        total = int(self.counts.sum())
        if not total:
            return None
        k = int(np.searchsorted(np.cumsum(self.counts), math.ceil(q / 100.0 * total)))
        if k < LATENCY_FINE_BINS:
            return round((k + 1) * LATENCY_FINE_S * 1e3, 3)
        return round((0.1 + (k - LATENCY_FINE_BINS + 1) * LATENCY_COARSE_S) * 1e3, 3)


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
    tool_of: dict[str, str] = field(default_factory=lambda: dict(TOOL_OF))
    other_devices: Counter = field(default_factory=Counter)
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

    def note(self, text: str, t: float | None = None) -> None:
        """A transport note (a viewer refused, the tracker unreachable): the log and stderr."""
        import sys

        print(f"navigate: {text}", file=sys.stderr, flush=True)
        self._log({"event": "transport", "time_s": t, "note": text})

    def frames_of(self, messages: Iterable[Message], t: float) -> list[Frame]:
        """The session's frames in a burst (:func:`group_frames`), a device not used named once
        in the log."""
        before = set(self.other_devices)
        frames = group_frames(messages, t, self.counts, self.tool_of, self.other_devices)
        for device in sorted(set(self.other_devices) - before):
            self._log({"event": "device not used", "time_s": t, "device": device})
        return frames

    def _log(self, entry: dict) -> None:
        self.counts[f"event: {entry['event']}"] += 1
        if self.events_file is not None:
            self.events_file.write(status_line(entry))

    def _outgoing(self, result: Step, status_json: str) -> bytes:
        stamp = time.time()  # every message carries its sending time
        if self._slicer is None or self._slicer[0] is not self.scene:  # once per registration
            self._slicer = (self.scene, slicer_transforms(self.scene))
        data = [transform_message(n, T, stamp) for n, T in self._slicer[1].items()]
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

    def record(self, frame: Frame, processed: bool = True) -> None:
        """Record a tracker frame: the tracker's time stamp and what it said of each tool (a
        tool not seen: the matrix it sent, its status), the arrival and processing times."""
        if self.recorder is None:
            return
        device_of = {tool: device for device, tool in self.tool_of.items()}
        transforms = {}
        for tool, T in frame.readings.items():
            if T is None:
                status = frame.said.get(tool, "MISSING")
                status = status if status.isupper() and " " not in status else "INVALID"
                transforms[device_of[tool]] = (np.eye(4), status)
            else:
                transforms[device_of[tool]] = (T, "OK")
        stamp = frame.tracker_s if frame.tracker_s is not None else frame.time_s
        fields = {ARRIVAL_FIELD: repr(frame.arrival_s)}
        if processed:
            fields[PROCESSED_FIELD] = repr(frame.time_s)
        self.recorder.add(TrackedFrame(stamp, transforms), fields)


def reading(m: Message) -> tuple[np.ndarray | None, str | None]:
    """A tool's pose in a message, or None with what the tracker said: a status not ``OK``,
    or the identity in a message without a status (PLUS sends that for a tool not seen)."""
    if m.status is not None and m.status != "OK":
        return None, m.status
    if m.status is None and m.message_type == "TRANSFORM" and is_identity(m.matrix):
        return None, "identity matrix, no status"
    return m.matrix, None


def group_frames(
    messages: Iterable[Message],
    t: float,
    counts: Counter,
    tool_of: dict[str, str] | None = None,
    others: Counter | None = None,
) -> list[Frame]:
    """The session's frames in a burst of messages, each with its tracker time stamp (the
    messages' header time, s, in ``tracker_s``; see the module docstring). ``tool_of``: device
    name to tool; ``others`` counts the devices not used."""
    tool_of = TOOL_OF if tool_of is None else tool_of
    frames: list[tuple[dict, dict, float]] = []
    for m in messages:
        if m.message_type not in ("TRANSFORM", "POSITION"):
            counts[f"ignored {m.message_type}"] += 1
            continue
        tool = tool_of.get(m.device_name)
        if tool is None:
            counts["other devices"] += 1
            if others is not None:
                others[m.device_name] += 1
            continue
        if not frames or abs(m.timestamp - frames[-1][2]) > SAME_FRAME_S or tool in frames[-1][0]:
            frames.append(({}, {}, m.timestamp))
        T, said = reading(m)
        frames[-1][0][tool] = T
        if said is not None:
            frames[-1][1][tool] = said
    return [Frame(t, r, arrival_s=t, said=w, tracker_s=st) for r, w, st in frames]


def superseded(frames: list[Frame]) -> list[bool]:
    """Which of the frames one read brought are superseded: a later one updates every tool
    they do (their poses would be shown as current when they are not)."""
    out, later = [], set()
    for f in reversed(frames):
        out.append(set(f.readings) <= later)
        later |= set(f.readings)
    return out[::-1]


def tick_due(session: Session, g: float) -> bool:
    """A watchdog tick at grid time ``g`` reports only when no frame came in the period."""
    return session.last_frame_s is None or session.last_frame_s <= g - TICK_S + 1e-9


def replay_events(
    frames: list[TrackedFrame],
    header: dict[str, str],
    times: dict[int, dict[str, float]] | None = None,
    tool_of: dict[str, str] | None = None,
) -> Iterator[tuple]:
    """A recording's events in the order the live loop met them: ``(time, kind, payload)``.

    ``times``: per frame index, the session's arrival and processing times (a recording of
    ours); without, a frame arrives and is processed at its time stamp (a file PLUS wrote).
    """
    tool_of = TOOL_OF if tool_of is None else tool_of
    times = times or {}
    events = []
    for k, f in enumerate(frames):
        readings, said = {}, {}
        for name, (T, status) in f.transforms.items():
            if name in tool_of:
                ok = status == "OK"
                readings[tool_of[name]] = T if ok else None
                if not ok:
                    said[tool_of[name]] = status
        at = times.get(k, {})
        if at and PROCESSED_FIELD not in at:
            continue  # superseded live: never processed
        t = at.get(PROCESSED_FIELD, f.timestamp_s)
        frame = Frame(t, readings, at.get(ARRIVAL_FIELD, t), said, f.timestamp_s)
        events.append((t, ORDER["frame"], "frame", frame))
    first = min((e[0] for e in events), default=0.0)
    last = max((e[0] for e in events), default=0.0)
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


_SESSION_FIELD = re.compile(
    rf"^Seq_Frame(\d+)_({ARRIVAL_FIELD}|{PROCESSED_FIELD})\s*=\s*(\S+)\s*$".encode()
)


def session_times(path: Path) -> dict[int, dict[str, float]]:
    """A recording of ours: per frame index, its arrival and processing times (empty for a
    file another program wrote)."""
    out: dict[int, dict[str, float]] = {}
    with Path(path).open("rb") as f:
        for raw in f:
            if raw.startswith(b"ElementDataFile"):
                break
            match = _SESSION_FIELD.match(raw)
            if match:
                with contextlib.suppress(ValueError):
                    value = float(match.group(3))
                    if math.isfinite(value):
                        out.setdefault(int(match.group(1)), {})[match.group(2).decode()] = value
    return out


def run_replay(session: Session, frames: list[TrackedFrame], path: Path) -> float:
    """Run a recorded session through ``session`` (as fast as it goes); returns its end."""
    header = read_header(path)
    for f in frames:  # a device not used: named once in the log, counted per frame
        for name in f.transforms:
            if name not in session.tool_of:
                if name not in session.other_devices:
                    session._log(
                        {"event": "device not used", "time_s": f.timestamp_s, "device": name}
                    )
                session.other_devices[name] += 1
    end = 0.0
    for t, _, kind, payload in replay_events(frames, header, session_times(path), session.tool_of):
        end = t
        if kind == "tick":
            if tick_due(session, t):
                session.handle(Tick(t))
        elif kind == "frame":
            session.handle(payload)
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
    tracker, server = links.tracker, links.server
    if server is not None:
        selector.register(server.listener, selectors.EVENT_READ)
        server.note = lambda text: session.note(text, clock())
    tracker.note = lambda text: session.note(text, clock())
    next_tick = TICK_S
    registered, connected_at = None, 0.0

    def ticks_until(t: float) -> None:
        """The watchdog ticks due by ``t``, in time order with the frames (as a replay)."""
        nonlocal next_tick
        while next_tick <= t + 1e-9:
            if tick_due(session, next_tick):
                last = tracker.last_message_s  # only what had arrived by the tick counts
                data = last if last is not None and last <= next_tick else None
                session.handle(Tick(round(next_tick, 6), data))
            next_tick = round(next_tick + TICK_S, 6)

    if started is not None:
        started()
    try:
        while True:
            now = clock()
            ticks_until(now)
            if seconds is not None and now >= seconds:
                return now
            if tracker.try_connect(time.monotonic()):
                selector.register(tracker.sock, selectors.EVENT_READ)
                registered, connected_at = tracker.sock, now
                links.connections.append(f"{now!r}:1")
                session.handle(Connection(now, True))
            last = max(tracker.last_message_s or 0.0, connected_at)
            if tracker.connected and now - last > TOL.live_no_data_s:
                session.note(f"no message for {now - last:.1f} s: reconnecting", now)
                tracker.close()  # connected but silent (or garbage): a hung tracker
            _read_tracker(session, tracker, clock, ticks_until)
            if registered is not None and not tracker.connected:
                selector.unregister(registered)
                registered = None
                now = clock()
                links.connections.append(f"{now!r}:0")
                session.handle(Connection(now, False))
            if server is not None:
                _serve(session, server)
            if registration_watch is not None:
                _reregister(session, links, registration_watch, clock())
            wait = max(0.0, min(next_tick - clock(), 0.05))
            if seconds is not None:
                wait = min(wait, max(0.0, seconds - clock()))
            if registered is None and not tracker.connected:
                wait = min(wait, max(0.0, tracker.next_attempt - time.monotonic()))
            selector.select(timeout=wait)
    finally:
        selector.close()
        tracker.close()


def _read_tracker(session: Session, tracker, clock, ticks_until) -> None:
    """One bounded read of the tracker: its frames processed, each at its own time (the ticks
    due before it first), those superseded within the read recorded and counted only."""
    frames = [
        f
        for arrival, messages in tracker.read(clock)[0]
        for f in session.frames_of(messages, arrival)
    ]
    for frame, old in zip(frames, superseded(frames), strict=True):
        if old:
            session.counts["frames superseded"] += 1
            session.record(frame, processed=False)
            continue
        frame = replace(frame, time_s=clock())
        ticks_until(frame.time_s)
        session.record(frame)
        session.handle(frame)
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


def summary(session: Session, links: LiveLinks | None, end_s: float, memory: dict) -> dict:
    """The session's summary (``summary.json``): counts, time in each state, latency."""
    tracker = links.tracker if links is not None else None
    return {
        "end_s": end_s,
        "frames": session.watch.frames,
        "statuses_by_state": dict(session.states),
        "corrections": session.corrections,
        "dropped": dict(tracker.deframer.dropped) if tracker is not None else {},
        "skipped_by_type": dict(tracker.deframer.skipped) if tracker is not None else {},
        "devices_not_used": dict(session.other_devices),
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
