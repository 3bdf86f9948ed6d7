"""Live navigation, frame by frame: what the tracker's stream means for the plan (pure).

:func:`step` takes the session's state (:class:`Watch`), the static scene (:class:`LiveScene`:
registration, plan, tool calibrations, check points) and one event (a tracker :class:`Frame`,
a watchdog :class:`Tick`, a :class:`Connection` change, a :class:`Reregistration`) and returns
the new state, the ``navigation-status/1`` status, the state changes and checks to log, and the
transforms to send to viewers. No clock, no socket, no file: a recorded session replayed through
it gives the same statuses, frame by frame.

The events and the state are values of :mod:`navigation.live.events`. The watchdog
(SlicerIGT's conventions, thresholds from :data:`navigation.tolerances.TOL`): a
tool whose last valid pose is older than 0.5 s (from the arrival of its frame) is STALE, whether
its frames stopped or the tracker reports it not seen (its word is named in the reason); a tool
never seen is MISSING. The session's state, most severe first:

- ``NO_TRACKER``: no connection, or no message for ``live_no_data_s`` (a new connection
  starts afresh: no pose of an earlier one is current);
- ``REFERENCE_MOVED`` (latched until re-registration): the pointer, held still on a
  registration check point, finds it more than ``reference_moved_mm`` from where
  registration saw it (in the reference array's frame): the array moved on the bone;
- ``NO_REFERENCE``: the reference array never seen, or not updated for ``live_stale_s``;
- ``STALE``: a tool seen on this connection not updated for ``live_stale_s``, or a tool the
  scene navigates with (the pointer, the robot marker, when calibrated) not seen on it yet;
- ``OFF_PLAN``: the guide tube's axis misses the planned entry by more than ``off_plan_mm`` or
  is more than ``off_plan_deg`` from the trajectory (left below ``off_plan_exit`` times them);
- ``OK``.

Per frame: the pointer tip in ct and its distance to every planned entry; the tube's entry
offset (the planned entry's distance from the tube axis), angle and depth (the tube tip along
the trajectory from the entry, positive past it). ``correction_due`` says when a robot
correction may be computed: OFF_PLAN and nothing worse, the tube settled, and not already
corrected for this position.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from navigation.formats import NAVIGATION_STATUS
from navigation.formats.igtl import is_identity
from navigation.live.events import (
    DECIMALS,
    F_RAS_LPS,
    IDENTITY_UNSTATED,
    STATES,  # noqa: F401 (the states, for the step's callers)
    TOOLS,
    Connection,
    Frame,
    LiveScene,
    Reregistration,
    Step,
    Tick,
    Touch,
    Watch,
)
from navigation.screws import Trajectory
from navigation.tolerances import TOL
from robot.transforms import invert_transform, make_transform


def tool_reading(
    T_tracker_tool: np.ndarray, status: str | None
) -> tuple[np.ndarray | None, str | None]:
    """A tool's pose as the tracker gave it, or None with what the tracker said: a status
    other than ``OK`` (``MISSING``, ``OUT_OF_VIEW``...), or, where no status came with it
    (``status`` None), the identity to 1e-6: what PLUS sends for a tool it does not see with
    ``SendValidTransformsOnly="FALSE"`` (no tracked tool sits exactly at the tracker's origin).
    The same rule for a live message and a recorded frame."""
    if status is not None and status != "OK":
        return None, status
    if status is None and is_identity(T_tracker_tool):
        return None, IDENTITY_UNSTATED
    return T_tracker_tool, None


def _round(value: float | None) -> float | None:
    return None if value is None else round(float(value), DECIMALS)


def _tool_states(watch: Watch, t: float) -> dict[str, dict]:
    out = {}
    for tool in TOOLS:
        seen = watch.seen_s.get(tool)
        age = None if seen is None else t - seen
        if seen is None:
            state = "MISSING"
        elif age > TOL.live_stale_s:
            state = "STALE"
        else:
            state = "OK"
        out[tool] = {"age_s": _round(age), "state": state}
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (written out: ``np.cross`` costs ~20 us a call, per frame)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def guide_deviation(T_ct_guide: np.ndarray, trajectory: Trajectory) -> tuple[float, float, float]:
    """The tube (``T_ct_guide``: tip origin, z along the axis) against a trajectory: the
    planned entry's distance from the tube axis (mm), the angle between them (deg), and the
    tube tip's depth along the trajectory from the entry (mm, positive past it)."""
    tip, axis = T_ct_guide[:3, 3], T_ct_guide[:3, 2]
    d = trajectory.direction
    offset = float(np.linalg.norm(_cross(trajectory.entry_ct - tip, axis)))
    angle = float(np.degrees(np.arctan2(np.linalg.norm(_cross(axis, d)), axis @ d)))
    depth = float((tip - trajectory.entry_ct) @ d)
    return offset, angle, depth


def _read_frame(watch: Watch, frame: Frame) -> Watch:
    """The state after a frame: a tool the tracker reports not seen keeps its last pose and
    ages as a hidden one does (STALE after ``live_stale_s``); what the tracker said is kept."""
    arrival = frame.time_s if frame.arrival_s is None else frame.arrival_s
    poses, seen, said = dict(watch.poses), dict(watch.seen_s), dict(watch.said)
    for tool, T in frame.readings.items():
        if T is None:
            said[tool] = frame.said.get(tool, "not seen")
        else:
            poses[tool], seen[tool] = np.asarray(T, float), arrival
            said.pop(tool, None)
    return replace(
        watch,
        connected=True,
        connected_s=watch.connected_s if watch.connected else arrival,
        frames=watch.frames + 1,
        last_data_s=max(watch.last_data_s or arrival, arrival),
        poses=poses,
        seen_s=seen,
        said=said,
        arrival_s=arrival,
        tracker_s=frame.tracker_s,
    )


def _touch(touch: Touch | None, scene: LiveScene, t: float, tip_ref: np.ndarray):
    """The touch after this sample, and the shift it measured when it is first confirmed
    (the tip still for ``check_dwell_s`` within the capture radius of one check point)."""
    if not scene.check_points_ref:
        return None, None
    name, distance = min(
        ((n, float(np.linalg.norm(tip_ref - p))) for n, p in scene.check_points_ref.items()),
        key=lambda item: item[1],
    )
    if distance > TOL.check_capture_mm:
        return None, None
    if touch is None or touch.point != name:
        touch = Touch(name, t)
    window = tuple(s for s in (*touch.samples, (t, tip_ref)) if s[0] >= t - TOL.check_dwell_s)
    touch = replace(touch, samples=window)
    if touch.reported or t - touch.start_s < TOL.check_dwell_s:
        return touch, None
    points = np.array([p for _, p in window])
    centre = points.mean(axis=0)
    if np.max(np.linalg.norm(points - centre, axis=1)) > TOL.check_still_mm:
        return replace(touch, start_s=t, samples=((t, tip_ref),)), None  # moving: start again
    shift = float(np.linalg.norm(centre - scene.check_points_ref[name]))
    return replace(touch, reported=True), shift


def _settled(tube: tuple[tuple[float, np.ndarray], ...], t: float) -> bool:
    """Whether the tube tip stayed put over the last ``settle_s``: the mean of the window's
    later half within ``settle_mm`` of its earlier half's (means: the tracker's jitter on a tip
    far from its array is a few tenths of a mm per frame; a moving robot moves the mean)."""
    if not tube or t - tube[0][0] < TOL.settle_s:
        return False
    window = [(s, p) for s, p in tube if s >= t - TOL.settle_s]
    middle = t - TOL.settle_s / 2
    early = [p for s, p in window if s < middle]
    late = [p for s, p in window if s >= middle]
    if not early or not late:
        return False
    return bool(np.linalg.norm(np.mean(late, axis=0) - np.mean(early, axis=0)) <= TOL.settle_mm)


def step(watch: Watch, scene: LiveScene, event: Frame | Tick | Connection | Reregistration) -> Step:
    """The session after one event (see the module docstring)."""
    t = float(event.time_s)
    watch, events = _applied(watch, event, t)
    tools = _tool_states(watch, t)
    fresh = {tool for tool, s in tools.items() if s["state"] == "OK"}
    watch, seen = _measured(watch, scene, event, t, fresh, events)
    state, reason = _state(watch, t, tools, seen.numbers, _needed(scene))
    due = state == "OFF_PLAN" and _settled(watch.tube, t) and _not_corrected_here(watch, t)
    for tool, s in tools.items():
        if watch.tools.get(tool, "MISSING") != s["state"]:
            was = watch.tools.get(tool, "MISSING")
            events.append({"event": "tool", "tool": tool, "from": was, "to": s["state"]})
    if state != watch.state:
        events.append({"event": "state", "from": watch.state, "to": state, "reason": reason})
    reached = watch.reached or state == "OK"  # the tube on the plan since the correction
    watch = replace(
        watch, state=state, tools={k: v["state"] for k, v in tools.items()}, reached=reached
    )
    for e in events:
        e.setdefault("time_s", _round(t))
        e.setdefault("frame", watch.frames)
    status = {
        "format": NAVIGATION_STATUS,
        "time_s": _round(t),
        "frame": watch.frames,
        "state": state,
        "trajectory": scene.trajectory.name,
        **{k: _round(v) for k, v in seen.numbers.items()},
        "pointer_to_entries_mm": seen.distances or None,
        "tools": tools,
        "frame_age_s": _round(None if watch.arrival_s is None else t - watch.arrival_s),
        "tracker_time_s": None if watch.tracker_s is None else round(watch.tracker_s, 6),
        "reason": reason,
        "reference_moved": dict(watch.moved) if watch.moved is not None else None,
    }
    return Step(watch, status, events, seen.outputs, due)


def _applied(watch: Watch, event, t: float) -> tuple[Watch, list[dict]]:
    """The watch after the event itself (a connection's change, a re-registration clearing
    the latch, a frame's readings, a tick's data time), and the events it logs."""
    events: list[dict] = []
    if isinstance(event, Connection):
        if event.connected:
            watch = _reconnected(watch, t)
        watch = replace(watch, connected=event.connected)
        events.append({"event": "connection", "connected": event.connected, "time_s": _round(t)})
    elif isinstance(event, Reregistration):
        if watch.moved is not None:
            events.append({"event": "latch cleared", "reason": "re-registration"})
        watch = replace(watch, moved=None, touch=None)
    elif isinstance(event, Frame):
        watch = _read_frame(watch, event)
    elif isinstance(event, Tick) and event.data_s is not None:
        watch = replace(watch, last_data_s=max(watch.last_data_s or event.data_s, event.data_s))
    return watch, events


def _reconnected(watch: Watch, t: float) -> Watch:
    """The state when a tracker connection opens: nothing of an earlier connection's is
    current (its poses, ages, words, touch, tube are dropped: every tool MISSING until this
    connection shows it); the REFERENCE_MOVED latch, the counts and the last states stay."""
    kept = ("frames", "moved", "state", "tools", "corrected_s", "corrected_tip", "reached")
    return replace(Watch(), connected_s=t, **{name: getattr(watch, name) for name in kept})


@dataclass(frozen=True)
class _Seen:
    """What the fresh tools show: the status's numbers (mm, deg), the pointer's distance to
    each entry (mm), the outgoing transforms (ref, mm; None when not seen)."""

    numbers: dict
    distances: dict
    outputs: dict


def _measured(
    watch: Watch, scene: LiveScene, event, t: float, fresh: set[str], events: list[dict]
) -> tuple[Watch, _Seen]:
    """The pointer and the tube measured against the plan when the reference is fresh; a new
    stylus reading feeds the check-point touch (its shift logged, REFERENCE_MOVED latched
    beyond ``TOL.reference_moved_mm``), a new robot-marker reading the tube's settling."""
    traj = scene.trajectory
    numbers: dict[str, float | None] = dict.fromkeys(
        ("entry_offset_mm", "angle_deg", "depth_mm", "pointer_to_entry_mm")
    )
    distances: dict[str, float] = {}
    outputs: dict[str, np.ndarray | None] = dict.fromkeys(
        ("StylusTipToReference", "GuideToReference")
    )
    if "Reference" not in fresh:
        return watch, _Seen(numbers, distances, outputs)
    T_ref_tracker = invert_transform(watch.poses["Reference"])
    T_ct_ref = invert_transform(scene.T_ref_ct)
    if "Stylus" in fresh and scene.tip_stylus is not None:
        tip = make_transform(np.eye(3), scene.tip_stylus)
        T_ref_tip = T_ref_tracker @ watch.poses["Stylus"] @ tip
        outputs["StylusTipToReference"] = T_ref_tip
        tip_ct = (T_ct_ref @ T_ref_tip)[:3, 3]
        distances = {
            tr.name: _round(np.linalg.norm(tip_ct - tr.entry_ct)) for tr in scene.trajectories
        }
        numbers["pointer_to_entry_mm"] = distances[traj.name]
        if isinstance(event, Frame) and event.readings.get("Stylus") is not None:
            touch, shift = _touch(watch.touch, scene, t, T_ref_tip[:3, 3])
            watch = replace(watch, touch=touch)
            if shift is not None:
                check = {"point": touch.point, "shift_mm": _round(shift)}
                events.append({"event": "reference check", **check})
                if shift > TOL.reference_moved_mm and watch.moved is None:
                    watch = replace(watch, moved={**check, "time_s": _round(t)})
    if "RobotMarker" in fresh and scene.T_robot_marker_guide is not None:
        T_ref_guide = T_ref_tracker @ watch.poses["RobotMarker"] @ scene.T_robot_marker_guide
        outputs["GuideToReference"] = T_ref_guide
        offset, angle, depth = guide_deviation(T_ct_ref @ T_ref_guide, traj)
        numbers |= {"entry_offset_mm": offset, "angle_deg": angle, "depth_mm": depth}
        if isinstance(event, Frame) and event.readings.get("RobotMarker") is not None:
            tip = (T_ct_ref @ T_ref_guide)[:3, 3]
            window = tuple(s for s in watch.tube if s[0] >= t - 2 * TOL.settle_s)
            watch = replace(watch, tube=(*window, (t, tip)))
    return watch, _Seen(numbers, distances, outputs)


def _said(watch: Watch, tool: str) -> str:
    """What the tracker said of a tool not seen (`` (tracker: MISSING)``), or nothing."""
    return f" (tracker: {watch.said[tool]})" if tool in watch.said else ""


def _named(watch: Watch, tools: list[str]) -> str:
    """Tools with what the tracker said of them (``Stylus (tracker: MISSING)``)."""
    return ", ".join(tool + _said(watch, tool) for tool in tools)


def _needed(scene: LiveScene) -> tuple[str, ...]:
    """The tools the session navigates with: the pointer when its tip is calibrated, the
    robot marker when the guide tube is (the reference always)."""
    used = {"Stylus": scene.tip_stylus, "RobotMarker": scene.T_robot_marker_guide}
    return tuple(tool for tool in TOOLS if tool == "Reference" or used.get(tool) is not None)


def _not_updated(watch: Watch, tools: dict, needed: tuple[str, ...]) -> str:
    """Why tools other than the reference are not current, or "": seen and not updated for
    ``live_stale_s``, or needed and not seen since the connection opened (a tool the tracker
    never shows is unknown: never OK with the tube's or the pointer's place unknown)."""
    stale = [tool for tool, s in tools.items() if s["state"] == "STALE"]
    never = [tool for tool in needed if tools[tool]["state"] == "MISSING"]
    parts = []
    if stale:
        parts.append(f"not updated for {TOL.live_stale_s:g} s: {_named(watch, stale)}")
    if never:
        parts.append(f"not seen since the tracker connected: {_named(watch, never)}")
    return "; ".join(parts)


def _state(
    watch: Watch, t: float, tools: dict, numbers: dict, needed: tuple[str, ...] = TOOLS
) -> tuple[str, str]:
    if not watch.connected:
        return "NO_TRACKER", "no tracker connection"
    if watch.last_data_s is None:
        return "NO_TRACKER", "connected: no message from the tracker yet"
    if t - watch.last_data_s > TOL.live_no_data_s:
        return "NO_TRACKER", f"no message for {t - watch.last_data_s:.1f} s"
    if watch.moved is not None:
        m = watch.moved
        return "REFERENCE_MOVED", (
            f"check point {m['point']} {m['shift_mm']:.2f} mm from registration (limit "
            f"{TOL.reference_moved_mm:g} mm): re-register"
        )
    if tools["Reference"]["state"] == "MISSING":
        return "NO_REFERENCE", f"the reference array is not seen{_said(watch, 'Reference')}"
    if tools["Reference"]["state"] == "STALE":
        return "NO_REFERENCE", (
            f"the reference array not updated for {TOL.live_stale_s:g} s: "
            f"{_named(watch, ['Reference'])}"
        )
    stale = _not_updated(watch, tools, needed)
    if stale:
        return "STALE", stale
    if _off_plan(watch.state == "OFF_PLAN", numbers):
        offset, angle = numbers["entry_offset_mm"], numbers["angle_deg"]
        return "OFF_PLAN", f"guide {offset:.2f} mm / {angle:.2f} deg off the plan"
    return "OK", ""


def _off_plan(was_off: bool, numbers: dict) -> bool:
    """OFF_PLAN with hysteresis: entered past ``off_plan_mm`` or ``off_plan_deg``, left only
    below ``off_plan_exit`` times both (a tube held at the boundary does not chatter)."""
    offset, angle = numbers["entry_offset_mm"], numbers["angle_deg"]
    if offset is None:
        return False
    k = TOL.off_plan_exit if was_off else 1.0
    return bool(offset > k * TOL.off_plan_mm or angle > k * TOL.off_plan_deg)


def _not_corrected_here(watch: Watch, t: float) -> bool:
    """No correction yet for where the tube is now: none made, the tube moved since, or the
    last one is old (the robot did not move)."""
    if watch.corrected_s is None:
        return True
    if t - watch.corrected_s > TOL.correction_retry_s:
        return True
    recent = [p for s, p in watch.tube if s >= t - TOL.settle_s / 2]
    return bool(np.linalg.norm(np.mean(recent, axis=0) - watch.corrected_tip) > TOL.settle_mm)


def corrected(watch: Watch, t: float) -> Watch:
    """The state after a correction was computed at ``t`` (for where the tube is now: the
    mean tip over the last half settle time)."""
    recent = [p for s, p in watch.tube if s >= t - TOL.settle_s / 2]
    tip = np.mean(recent, axis=0) if recent else None
    return replace(watch, corrected_s=t, corrected_tip=tip, reached=False)


def is_new_registration(
    scene: LiveScene, T_ref_ct: np.ndarray, check_points_ref: Mapping[str, np.ndarray]
) -> bool:
    """Whether a registration read during a session is a new one (it clears the
    REFERENCE_MOVED latch): its transform or its check points differ from the scene's. A
    file re-saved, touched or copied unchanged is not (the moved array is still moved)."""
    if not np.array_equal(np.asarray(T_ref_ct, float), scene.T_ref_ct):
        return True
    if set(check_points_ref) != set(scene.check_points_ref):
        return True
    return any(
        not np.array_equal(np.asarray(p, float), scene.check_points_ref[name])
        for name, p in check_points_ref.items()
    )


def slicer_transforms(scene: LiveScene) -> dict[str, np.ndarray]:
    """What 3D Slicer needs once: ``ReferenceToRAS`` = F @ T_ct_ref (ref into Slicer's RAS)."""
    return {"ReferenceToRAS": F_RAS_LPS @ invert_transform(scene.T_ref_ct)}


def plan_points_ras(scene: LiveScene) -> dict[str, np.ndarray]:
    """The plan's entry and target points in Slicer's RAS world (mm), named."""
    out = {}
    for t in scene.trajectories:
        out[f"{t.name} entry"] = F_RAS_LPS[:3, :3] @ t.entry_ct
        out[f"{t.name} target"] = F_RAS_LPS[:3, :3] @ t.target_ct
    return out
