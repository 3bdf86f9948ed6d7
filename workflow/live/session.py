"""``spine-nav navigate``'s session: the tracker's frames in, statuses and transforms out, the
log, the recording, the robot corrections (the edge around :func:`navigation.live.watchdog.step`).

The session (:class:`Session`) is the same for a live session (:mod:`workflow.live.loop`:
the sockets, the loop) and a replayed one (:mod:`workflow.live.replay`): each tracker frame
goes through :meth:`Session.process` (recorded; superseded: counted only; else the step), each
watchdog tick and connection change through :meth:`Session.handle`. Messages are grouped into
frames (:func:`group_frames`): the TRANSFORMs (and POSITIONs) of the session's tools with one
header timestamp (within 5 ms: PLUS stamps one acquisition's tools alike, other servers as they
pack them); a tool repeated starts the next frame. A tool reported not OK
(``TransformStatus``), or sent as the identity by a stream without statuses (PLUS,
``SendValidTransformsOnly="FALSE"``), is not seen. The tracker's clock running backwards (it
restarted) is named in the log (``tracker clock reset``) and the recording's time base restarts
(:class:`navigation.formats.plus.SequenceRecorder`).

A caller may watch the session: ``Session.observer(status, outputs, scene)`` is called after
each status (the status dict as logged, the step's transforms, the scene they are in); it must
return quickly.
"""

from __future__ import annotations

import math
import sys
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import SpineNavError
from common.files import write_json
from navigation.formats.igtl import (
    Message,
    point_message,
    restamp,
    status_word,
    string_message,
    transform_message,
)
from navigation.formats.plus import CLOCK_RESET_S, SequenceRecorder, TrackedFrame
from navigation.formats.plus_session import ARRIVAL_FIELD, PROCESSED_FIELD
from navigation.formats.status import status_line
from navigation.live.guidance import TrackedScene, command_for
from navigation.live.watchdog import (
    IDENTITY_UNSTATED,
    TOOLS,
    Frame,
    LiveScene,
    Step,
    Watch,
    corrected,
    plan_points_ras,
    slicer_transforms,
    step,
    tool_reading,
)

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
    q_mm: np.ndarray | None = None  # the legs the robot is known to be at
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
    notes: list[dict] = field(default_factory=list)  # the transport notes (see note)
    # Called with each status, the step's transforms and the scene (``navigate --view``);
    # must not block.
    observer: object | None = None
    _slicer: tuple | None = None  # (scene, its static transforms packed once)
    _device_of: tuple | None = None  # (tool_of, its inverse)
    _last_frame: Frame | None = None  # the last frame processed or superseded
    last_command: object | None = None  # the last command, until the tube is seen on the plan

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
            self.observer(result.status, result.outputs, self.scene)
        return result

    def process(self, frame: Frame, superseded: bool = False) -> Step | None:
        """One tracker frame, live and replayed alike: a tracker clock reset named, the frame
        recorded; one superseded by a later frame of the same tools (its poses would be shown
        as current when they are not) counted only, the others handled (:meth:`handle`)."""
        last, self._last_frame = self._last_frame, frame
        before = None if last is None else last.tracker_s
        if None not in (before, frame.tracker_s) and frame.tracker_s < before - CLOCK_RESET_S:
            self._log(
                {
                    "event": "tracker clock reset",
                    "time_s": round(frame.time_s, 6),
                    "from_s": before,
                    "to_s": frame.tracker_s,
                }
            )
        arrivals = (None, None) if last is None else (last.arrival_s, frame.arrival_s)
        elapsed = None if None in arrivals else arrivals[1] - arrivals[0]
        self.record(frame, not superseded, elapsed)
        if superseded:
            self.counts["frames superseded"] += 1
            return None
        return self.handle(frame)

    def note(self, text: str, t: float | None = None, echo: bool = True) -> None:
        """A transport note (a viewer refused, the tracker unreachable): the log, stderr
        (``echo``: not when replayed) and :attr:`notes` (a recording's, for its replay)."""
        if echo:
            print(f"navigate: {text}", file=sys.stderr, flush=True)
        entry = {"event": "transport", "time_s": t, "note": text}
        self.notes.append(entry)
        self._log(entry)

    def frames_of(self, messages: Iterable[Message], t: float) -> list[Frame]:
        """The session's frames in a burst (:func:`group_frames`), a device not used named once
        in the log."""
        before = set(self.other_devices)
        frames = group_frames(messages, t, self.counts, self.tool_of, self.other_devices)
        for device in sorted(set(self.other_devices) - before):
            self._log({"event": "device not used", "time_s": t, "device": device})
        return frames

    def not_used(self, device: str, t: float) -> None:
        """A device of the tracker's not used by the session: named once in the log, counted."""
        if device not in self.other_devices:
            self._log({"event": "device not used", "time_s": t, "device": device})
        self.other_devices[device] += 1

    def _log(self, entry: dict) -> None:
        self.counts[f"event: {entry['event']}"] += 1
        if self.events_file is not None:
            self.events_file.write(status_line(entry))

    def _outgoing(self, result: Step, status_json: str) -> bytes:
        stamp = time.time()  # every message carries its sending time
        if self._slicer is None or self._slicer[0] is not self.scene:  # once per registration
            static = slicer_transforms(self.scene).items()
            self._slicer = (self.scene, [transform_message(n, T, 0.0) for n, T in static])
        data = [restamp(m, stamp) for m in self._slicer[1]]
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
        if self.last_command is not None:  # the last command: reached, or not
            if not w.reached:  # never on the plan since: where the robot is, is unknown
                self._command_again(entry, t, status)
                return
            self.q_mm, self.last_command = self.last_command.q_mm, None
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
            self.last_command = cmd  # its legs the robot's once the tube is seen on the plan
            self.corrections += 1
            self._log({**entry, "result": "commanded", "legs_mm": [round(v, 4) for v in cmd.q_mm]})
            if self.command_out is not None:
                self._write_command(cmd, t, status)
        self.watch = corrected(self.watch, t)

    def _command_again(self, entry: dict, t: float, status: dict) -> None:
        """The last command again, unchanged: the tube was not seen on the plan since it was
        sent (the robot did not move, stopped short or went astray), so no leg position is
        known to compute a new one from (one from assumed legs compounds or misleads)."""
        cmd = self.last_command
        self.corrections += 1
        why = "the tube not on the plan since the last command: the same command again"
        legs = [round(v, 4) for v in cmd.q_mm]
        self._log({**entry, "robot": why, "result": "commanded", "legs_mm": legs})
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

    def record(self, frame: Frame, processed: bool = True, elapsed_s: float | None = None) -> None:
        """Record a tracker frame: the tracker's time stamp and what it said of each tool (a
        tool not seen: the matrix it sent, its status), the arrival and processing times
        (``elapsed_s``: since the previous frame's arrival, for a restarted tracker clock)."""
        if self.recorder is None:
            return
        if self._device_of is None or self._device_of[0] is not self.tool_of:
            self._device_of = (self.tool_of, {t: d for d, t in self.tool_of.items()})
        device_of = self._device_of[1]
        transforms, unstated = {}, set()
        for tool, T in frame.readings.items():
            status = "OK" if T is not None else frame.said.get(tool, "MISSING")
            if status == IDENTITY_UNSTATED:  # recorded as sent: the identity, no status
                status = "OK"
                unstated.add(device_of[tool])
            elif status_word(status) != status:  # a word a sequence file can hold
                status = "INVALID"
            transforms[device_of[tool]] = (T if T is not None else np.eye(4), status)
        stamp = frame.tracker_s if frame.tracker_s is not None else frame.time_s
        arrival = frame.time_s if frame.arrival_s is None else frame.arrival_s
        fields = {ARRIVAL_FIELD: repr(arrival)}
        if processed:
            fields[PROCESSED_FIELD] = repr(frame.time_s)
        recorded = TrackedFrame(stamp, transforms, unstated=frozenset(unstated))
        self.recorder.add(recorded, fields, elapsed_s or 0.0)


def reading(m: Message) -> tuple[np.ndarray | None, str | None]:
    """A tool's pose in a message, or None with what the tracker said: a status not ``OK``,
    or the identity in a message without a status (PLUS sends that for a tool not seen)."""
    if m.message_type != "TRANSFORM":  # a POSITION: no status, its quaternion a pose
        return m.matrix, None
    return tool_reading(m.matrix, m.status)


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


def summary(session: Session, links, end_s: float, memory: dict) -> dict:
    """The session's summary (``summary.json``): counts, time in each state, latency
    (``links``: a live session's :class:`workflow.live.loop.LiveLinks`, None for a
    replay)."""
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
