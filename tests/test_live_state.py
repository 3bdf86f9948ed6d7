"""Issue 20: the live state machine (navigation.live.watchdog.step) as a pure function of its
inputs."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navigation.live.guidance import goal_guide_ct
from navigation.live.watchdog import (
    STATES,
    Connection,
    Frame,
    LiveScene,
    Reregistration,
    Tick,
    Watch,
    corrected,
    guide_deviation,
    step,
)
from navigation.screws import Screw, Trajectory
from navigation.tolerances import TOL
from robot.transforms import invert_transform, make_transform, pose_to_matrix

T_TRACKER_CT = pose_to_matrix(np.array([10, -20, 1400, 0.2, 0.1, 2.8]))
T_CT_REF = pose_to_matrix(np.array([0, 80, -60, 0.1, 0, 0]))
TRAJ = Trajectory(
    "L3 left", [20.0, 39.0, 10.0], [11.0, -5.0, 7.0], Screw(6.5, 45.0), {"margins": {}}
)
OTHER = Trajectory("L3 right", [-20.0, 39.0, 10.0], [-11.0, -5.0, 7.0], Screw(6.5, 45.0))
TIP = np.array([0.0, -160.0, 0.0])
T_RMG = pose_to_matrix(np.array([-40.0, 10.0, 120.0, 0.1, -0.2, 0.3]))
CP_CT = np.array([0.0, 55.0, -15.0])
SCENE = LiveScene(
    invert_transform(T_CT_REF),
    (TRAJ, OTHER),
    0,
    TIP,
    T_RMG,
    {"CP": (invert_transform(T_CT_REF) @ np.append(CP_CT, 1.0))[:3]},
)


def reference() -> np.ndarray:
    return T_TRACKER_CT @ T_CT_REF


def stylus_at(p_ct: np.ndarray, bump: np.ndarray | None = None) -> np.ndarray:
    """The pointer's pose with its tip at ``p_ct`` (the reference bumped by ``bump``: the
    bone point seen from an array that moved)."""
    R = pose_to_matrix(np.array([0, 0, 0, 0.2, 0.1, 0.0]))[:3, :3]
    return T_TRACKER_CT @ make_transform(R, p_ct - R @ TIP)


def robot_marker(offset_mm: float = 0.0, angle_deg: float = 0.0) -> np.ndarray:
    """The robot array with the tube ``offset_mm`` beside and ``angle_deg`` off the plan."""
    T_ct_guide = goal_guide_ct(TRAJ, TOL.standoff_mm) @ pose_to_matrix(
        np.array([offset_mm, 0, 0, 0, np.deg2rad(angle_deg), 0])
    )
    return T_TRACKER_CT @ T_ct_guide @ invert_transform(T_RMG)


def run(events, watch=None, scene=SCENE):
    watch = watch or Watch()
    out = []
    for e in events:
        s = step(watch, scene, e)
        watch = s.watch
        out.append(s)
    return out


def frame(t, **tools):
    return Frame(t, tools)


def full(t, offset=0.3, angle=0.1, tip=None):
    return frame(
        t,
        Reference=reference(),
        Stylus=stylus_at(TRAJ.entry_ct if tip is None else tip),
        RobotMarker=robot_marker(offset, angle),
    )


def test_states_from_no_tracker_to_ok_and_off_plan():
    steps = run([Tick(0.1), Connection(0.15, True), full(0.2), full(0.25, offset=2.0, angle=0.0)])
    assert [s.status["state"] for s in steps] == ["NO_TRACKER", "NO_TRACKER", "OK", "OFF_PLAN"]
    assert steps[2].status["pointer_to_entry_mm"] == pytest.approx(0.0, abs=1e-6)
    assert steps[2].status["pointer_to_entries_mm"]["L3 right"] == pytest.approx(40.0)
    assert steps[3].status["entry_offset_mm"] == pytest.approx(2.0, abs=1e-6)
    assert "2.00 mm" in steps[3].status["reason"]
    angled = run([full(0.2, offset=0.0, angle=2.0)])[0].status
    assert angled["state"] == "OFF_PLAN" and angled["angle_deg"] == pytest.approx(2.0, abs=1e-4)
    events = [e for s in steps for e in s.events if e["event"] == "state"]
    assert [(e["from"], e["to"], e["time_s"]) for e in events] == [
        ("NO_TRACKER", "OK", 0.2),
        ("OK", "OFF_PLAN", 0.25),
    ]


def test_deviation_against_hand_geometry():
    rng = np.random.default_rng(4)
    for _ in range(50):
        T = goal_guide_ct(TRAJ, 20.0) @ pose_to_matrix(
            np.concatenate([rng.normal(0, 3, 3), rng.normal(0, 0.05, 3)])
        )
        offset, angle, depth = guide_deviation(T, TRAJ)
        tip, axis = T[:3, 3], T[:3, 2]
        # The planned entry's distance from the tube's line, by projection.
        foot = tip + ((TRAJ.entry_ct - tip) @ axis) * axis
        assert offset == pytest.approx(np.linalg.norm(TRAJ.entry_ct - foot), abs=1e-9)
        cos = axis @ TRAJ.direction
        assert angle == pytest.approx(np.degrees(np.arccos(np.clip(cos, -1, 1))), abs=1e-9)
        assert depth == pytest.approx((tip - TRAJ.entry_ct) @ TRAJ.direction, abs=1e-9)
    at_goal = guide_deviation(goal_guide_ct(TRAJ, 20.0), TRAJ)
    assert at_goal == pytest.approx((0.0, 0.0, -20.0), abs=1e-9)  # standing off the entry


def test_a_tool_not_updated_for_half_a_second_is_stale():
    base = [full(0.0)]
    just = run([*base, frame(0.49, Reference=reference(), RobotMarker=robot_marker())])[-1]
    assert just.status["tools"]["Stylus"] == {"age_s": 0.49, "state": "OK"}
    late = run([*base, frame(0.51, Reference=reference(), RobotMarker=robot_marker())])[-1]
    assert late.status["state"] == "STALE" and late.status["tools"]["Stylus"]["state"] == "STALE"
    assert late.status["pointer_to_entry_mm"] is None  # a stale pointer shows nothing
    ticked = run([*base, Tick(0.6)])[-1].status
    assert ticked["state"] == "NO_REFERENCE" and ticked["tools"]["Reference"]["age_s"] == 0.6
    assert ticked["reason"] == "the reference array not updated for 0.5 s: Reference"
    gone = run([*base, Tick(TOL.live_no_data_s + 0.1)])[-1].status
    assert gone["state"] == "NO_TRACKER" and "no message" in gone["reason"]


@pytest.mark.parametrize("said", ["MISSING", "OUT_OF_VIEW", "identity matrix, no status"])
def test_a_tool_reported_not_seen_is_a_hidden_one_named(said):
    no_ref = run([frame(0.1, Stylus=stylus_at(TRAJ.entry_ct))])[-1].status
    assert (
        no_ref["state"] == "NO_REFERENCE" and no_ref["reason"] == "the reference array is not seen"
    )
    for tool, state in (("Stylus", "STALE"), ("Reference", "NO_REFERENCE")):
        reported, hidden = [full(0.0)], [full(0.0)]
        for k in range(1, 40):  # 60 Hz for 0.65 s: the tool not seen from 0.1 s
            t = k / 60
            readings = dict(full(t).readings)
            if t >= 0.1:
                readings[tool] = None
            reported.append(Frame(t, readings, said={tool: said} if t >= 0.1 else {}))
            hidden.append(Frame(t, {k: v for k, v in readings.items() if v is not None}))
        steps, hidden = run(reported), run(hidden)
        for a, b in zip(steps, hidden, strict=True):  # the same states as a hidden tool
            assert a.status["state"] == b.status["state"]
            assert a.status["tools"] == b.status["tools"]
        # OK until the last pose is live_stale_s old (0.0 + 0.5: the frame at 0.5 s is the
        # first past it), then STALE / NO_REFERENCE naming the tool and the tracker's word.
        first = next(s for s in steps if s.status["state"] != "OK")
        assert first.status["time_s"] > TOL.live_stale_s and first.status["state"] == state
        assert f"{tool} (tracker: {said})" in first.status["reason"]
        assert first.status["tools"][tool]["state"] == "STALE"
    assert run([full(0.1), Connection(0.2, False)])[-1].status["state"] == "NO_TRACKER"


def test_off_plan_has_hysteresis_at_the_boundary():
    """A tube held at 1.0 mm +- 0.05 mm chatters without hysteresis; with it, one change."""
    rng = np.random.default_rng(3)
    offsets = [0.5] + list(TOL.off_plan_mm + rng.uniform(-0.05, 0.05, 60))
    events = [full(k / 60, offset=o) for k, o in enumerate(offsets)]
    states = [s.status["state"] for s in run(events)]
    changes = sum(a != b for a, b in itertools.pairwise(states))
    assert changes == 1 and states[-1] == "OFF_PLAN"
    back = run([*events, full(1.1, offset=0.85 * TOL.off_plan_mm)])[-1].status["state"]
    assert back == "OFF_PLAN"  # above 80 %: still off
    out = run([*events, full(1.1, offset=0.75 * TOL.off_plan_mm)])[-1].status["state"]
    assert out == "OK"
    angle = run([full(0.0, angle=1.2 * TOL.off_plan_deg), full(0.1, angle=0.9 * TOL.off_plan_deg)])
    assert [s.status["state"] for s in angle] == ["OFF_PLAN", "OFF_PLAN"]


def test_a_late_frame_is_aged_from_its_arrival():
    """A frame processed 0.6 s after it arrived: its poses are STALE, its age shown."""
    late = Frame(1.0, full(0.0).readings, arrival_s=0.4, tracker_s=1234.5)
    status = run([full(0.0), late])[-1].status
    assert status["frame_age_s"] == 0.6 and status["tracker_time_s"] == 1234.5
    assert status["tools"]["Stylus"] == {"age_s": 0.6, "state": "STALE"}
    assert status["state"] == "NO_REFERENCE"


def _touch(t0: float, shift_ct: np.ndarray, seconds: float = 0.5, rate: float = 60.0):
    """The pointer held on the check point's bone point, the array bumped by ``shift_ct``."""
    bumped = make_transform(np.eye(3), shift_ct) @ T_CT_REF
    return [
        frame(
            t0 + k / rate,
            Reference=T_TRACKER_CT @ bumped,
            Stylus=stylus_at(CP_CT),
            RobotMarker=robot_marker(),
        )
        for k in range(int(seconds * rate))
    ]


def test_a_bumped_reference_is_found_at_the_check_point_and_latched():
    steps = run([full(0.0), *_touch(0.1, np.array([2.0, 0.0, 0.0]))])
    states = [s.status["state"] for s in steps]
    first = states.index("REFERENCE_MOVED")
    # Confirmed once the tip was held still for the dwell time, not before.
    assert steps[first].status["time_s"] == pytest.approx(0.1 + TOL.check_dwell_s, abs=0.02)
    moved = steps[first].status["reference_moved"]
    assert moved["point"] == "CP" and moved["shift_mm"] == pytest.approx(2.0, abs=1e-6)
    checks = [e for s in steps for e in s.events if e["event"] == "reference check"]
    assert len(checks) == 1  # one touch, one measurement
    # Latched: the pointer leaves, everything looks fine, the state stays.
    later = run([full(2.0), Tick(2.1), full(3.0)], watch=steps[-1].watch)
    assert {s.status["state"] for s in later} == {"REFERENCE_MOVED"}
    cleared = run([Reregistration(3.1), full(3.2)], watch=later[-1].watch)
    assert cleared[-1].status["state"] == "OK" and cleared[-1].status["reference_moved"] is None
    assert any(e["event"] == "latch cleared" for e in cleared[0].events)


@pytest.mark.parametrize("factor, alarm", [(0.97, False), (1.03, True)])
def test_reference_moved_at_its_limit(factor, alarm):
    steps = run([full(0.0), *_touch(0.1, np.array([0.0, 0.0, factor * TOL.reference_moved_mm]))])
    assert ("REFERENCE_MOVED" in [s.status["state"] for s in steps]) is alarm


def test_a_good_touch_is_measured_without_an_alarm_and_passing_by_is_no_touch():
    steps = run([full(0.0), *_touch(0.1, np.array([0.3, 0.0, 0.0]))])
    checks = [e for s in steps for e in s.events if e["event"] == "reference check"]
    assert len(checks) == 1 and checks[0]["shift_mm"] == pytest.approx(0.3, abs=1e-6)
    assert steps[-1].status["state"] == "OK"
    # The tip sweeping through the capture radius (never still): no measurement.
    sweep = [
        frame(
            0.1 + k / 60,
            Reference=reference(),
            Stylus=stylus_at(CP_CT + np.array([4.0 - 0.3 * k, 0.0, 0.0])),
            RobotMarker=robot_marker(),
        )
        for k in range(27)
    ]
    assert not [e for s in run(sweep) for e in s.events if e["event"] == "reference check"]


def test_a_correction_is_due_once_the_tube_settles_off_plan():
    still = [full(k / 60, offset=1.5) for k in range(60)]
    steps = run(still)
    due = [s.status["time_s"] for s in steps if s.correction_due]
    assert due and due[0] >= TOL.settle_s
    after = corrected(steps[-1].watch, steps[-1].status["time_s"])
    more = run([full(1.0 + k / 60, offset=1.5) for k in range(30)], watch=after)
    assert not any(s.correction_due for s in more)  # the robot did not move yet
    moved = run([full(1.6 + k / 60, offset=1.2) for k in range(45)], watch=more[-1].watch)
    assert any(s.correction_due for s in moved)  # it moved, settled, still off
    moving = run([full(k / 60, offset=1.5 + k / 20) for k in range(60)])
    assert not any(s.correction_due for s in moving)


def test_no_correction_when_a_worse_state_holds():
    steps = run([full(0.0), *_touch(0.1, np.array([2.0, 0.0, 0.0]), seconds=1.0)])
    assert steps[-1].status["state"] == "REFERENCE_MOVED"
    off = run([full(2.0 + k / 60, offset=3.0) for k in range(60)], watch=steps[-1].watch)
    assert not any(s.correction_due for s in off)


def test_outputs_for_viewers():
    s = run([full(0.1)])[0]
    T_ref_tip = s.outputs["StylusTipToReference"]
    tip_ct = (T_CT_REF @ T_ref_tip)[:3, 3]
    np.testing.assert_allclose(tip_ct, TRAJ.entry_ct, atol=1e-9)
    T_ref_guide = s.outputs["GuideToReference"]
    np.testing.assert_allclose(
        T_CT_REF @ T_ref_guide, goal_guide_ct(TRAJ, TOL.standoff_mm) @ pose_to_matrix(
            np.array([0.3, 0, 0, 0, np.deg2rad(0.1), 0])
        ), atol=1e-9
    )  # fmt: skip
    none = run([frame(0.1, Reference=reference())])[0].outputs
    assert none == {"StylusTipToReference": None, "GuideToReference": None}


TOOL_EVENTS = st.lists(
    st.tuples(
        st.floats(0.0, 0.8),
        st.sampled_from(["frame", "tick", "up", "down", "rereg"]),
        st.sets(st.sampled_from(["Reference", "Stylus", "RobotMarker", "Reference?"])),
        st.floats(0.0, 6.0),
    ),
    max_size=40,
)


@settings(max_examples=60, deadline=None)
@given(TOOL_EVENTS)
def test_any_sequence_of_events_gives_a_known_state_and_valid_json(items):
    t, watch = 0.0, Watch()
    for dt, kind, tools, offset in items:
        t += dt
        if kind == "frame":
            readings = {}
            for name in tools:
                tool = name.rstrip("?")
                poses = {"Reference": reference(), "Stylus": stylus_at(CP_CT)}
                poses["RobotMarker"] = robot_marker(offset)
                readings[tool] = None if name.endswith("?") else poses[tool]
            event = Frame(t, readings)
        elif kind == "tick":
            event = Tick(t)
        elif kind == "rereg":
            event = Reregistration(t)
        else:
            event = Connection(t, kind == "up")
        s = step(watch, SCENE, event)
        watch = s.watch
        assert s.status["state"] in STATES
        json.dumps(s.status, allow_nan=False)  # unknown numbers are null, never NaN
        for e in s.events:
            json.dumps(e, allow_nan=False)


# ---- the thresholds as documented (a test reading the constant cannot catch it changed) --------


def test_no_message_for_two_seconds_is_no_tracker_and_not_before():
    """The watchdog's documented 2 s (module docstring, TOL): at 1.9 s without a message the
    session is NO_REFERENCE (every tool older than 0.5 s, the reference among them), at 2.1 s
    NO_TRACKER."""
    assert run([full(0.0), Tick(1.9)])[-1].status["state"] == "NO_REFERENCE"
    gone = run([full(0.0), Tick(2.1)])[-1].status
    assert gone["state"] == "NO_TRACKER" and gone["reason"] == "no message for 2.1 s"
    assert run([full(0.0), Tick(0.45)])[-1].status["state"] == "OK"  # 0.5 s to STALE


@pytest.mark.parametrize(("shift_mm", "state"), [(1.7, "REFERENCE_MOVED"), (1.5, "OFF_PLAN")])
def test_a_check_point_just_past_its_1_6_mm_limit_is_reference_moved(shift_mm, state):
    """The documented 1.6 mm limit on a check point's shift (over twice the 0.74 mm a check
    point drifts with nothing wrong), tried on both sides of it with literal values (a test
    reading the limit from TOL passes a limit that has drifted). Under the limit the bumped
    array is not latched: the tube, seen through it, is merely 1.5 mm off the plan."""
    steps = run([full(0.0), *_touch(0.1, np.array([0.0, 0.0, shift_mm]))])
    checks = [e for s in steps for e in s.events if e["event"] == "reference check"]
    assert len(checks) == 1 and checks[0]["shift_mm"] == pytest.approx(shift_mm, abs=1e-6)
    assert steps[-1].status["state"] == state


def test_a_tool_reported_missing_feeds_no_touch_with_its_frozen_pose():
    """Frames that report the stylus MISSING keep its last pose for the state (STALE after
    0.5 s, as hidden) but are not samples: held on the check point they confirm no touch."""
    start = run([full(0.0), *_touch(0.1, np.zeros(3), seconds=0.05)])
    missing = [
        frame(
            0.2 + k / 60, Reference=T_TRACKER_CT @ T_CT_REF, Stylus=None, RobotMarker=robot_marker()
        )
        for k in range(20)
    ]
    for f in missing:
        f.said["Stylus"] = "MISSING"
    steps = run(missing, watch=start[-1].watch)
    assert not [e for s in steps for e in s.events if e["event"] == "reference check"]


# ---- tools never seen, and a new connection ------------------------------------------------


def _without(t: float, *tools: str) -> Frame:
    """A full frame at ``t`` without ``tools`` (never sent: a device the tracker does not
    have, or named otherwise)."""
    return Frame(t, {k: v for k, v in full(t).readings.items() if k not in tools})


@pytest.mark.parametrize("tool", ["RobotMarker", "Stylus"])
def test_a_tool_the_scene_needs_never_seen_is_stale_from_the_first_frame(tool):
    """A robot marker (or pointer) the tracker never sends is unknown: the tube 2 mm off the
    plan, seen through a marker of another name, must never read OK (not even for the 0.5 s
    a hidden tool's last pose stays current: there is no pose). STALE from the connection's
    first frame, naming the tool; a scene that does not navigate with the tool needs none."""
    events = [Connection(0.0, True), *[_without(k / 60, tool) for k in range(1, 40)]]
    steps = run(events)
    assert steps[0].status["state"] == "NO_TRACKER"
    for s in steps[1:]:
        status = s.status
        assert status["state"] == "STALE"
        assert status["tools"][tool] == {"age_s": None, "state": "MISSING"}
        assert status["reason"] == f"not seen since the tracker connected: {tool}"
    unused = {"RobotMarker": {"T_robot_marker_guide": None}, "Stylus": {"tip_stylus": None}}
    scene = replace(SCENE, **unused[tool])
    assert run(events, scene=scene)[-1].status["state"] == "OK"
    # Off the plan, the marker seen under the wrong name: never OK.
    off = [Connection(0.0, True)] + [
        Frame(k / 60, {"Reference": reference(), "Stylus": stylus_at(TRAJ.entry_ct)})
        for k in range(1, 60)
    ]
    assert {s.status["state"] for s in run(off)[1:]} == {"STALE"}


def test_a_hidden_and_a_never_seen_tool_are_both_named():
    steps = run(
        [
            Connection(0.0, True),
            full(0.01),
            *[_without(k / 60, "RobotMarker") for k in range(1, 40)],
        ]
    )
    assert (
        run(
            [
                Connection(0.0, True),
                *[_without(k / 60, "Stylus", "RobotMarker") for k in range(1, 40)],
            ]
        )[-1].status["reason"]
        == "not seen since the tracker connected: Stylus, RobotMarker"
    )
    assert steps[-1].status["reason"] == "not updated for 0.5 s: RobotMarker"
    both = run(
        [Connection(0.0, True), full(0.01)]
        + [_without(k / 60, "RobotMarker") for k in range(1, 20)]
        + [Connection(0.4, False), Connection(0.45, True)]
        + [_without(0.45 + k / 60, "Stylus") for k in range(1, 40)]
    )[-1].status
    assert both["reason"] == "not seen since the tracker connected: Stylus"


def test_a_new_connection_uses_nothing_of_the_last_ones():
    """Reconnected 0.1 s after a good frame, before any message: NO_TRACKER, every tool
    MISSING (the old poses are not current); the REFERENCE_MOVED latch survives it."""
    steps = run([full(0.0), Connection(0.05, False), Connection(0.1, True), Tick(0.2)])
    status = steps[-1].status
    assert status["state"] == "NO_TRACKER"
    assert status["reason"] == "connected: no message from the tracker yet"
    assert {s["state"] for s in status["tools"].values()} == {"MISSING"}
    assert status["pointer_to_entry_mm"] is None and status["entry_offset_mm"] is None
    assert (
        run([full(0.0), Connection(0.05, False), Connection(0.1, True), full(0.15)])[-1].status[
            "state"
        ]
        == "OK"
    )
    latched = run([full(0.0), *_touch(0.1, np.array([0.0, 0.0, 3.0]))])[-1].watch
    after = run([Connection(1.0, False), Connection(1.1, True), full(1.2)], watch=latched)
    assert after[-1].status["state"] == "REFERENCE_MOVED"


@pytest.mark.parametrize(
    ("status", "seen"), [(None, False), ("OK", True), ("MISSING", False), ("OUT_OF_VIEW", False)]
)
def test_the_identity_is_not_seen_only_without_a_status(status, seen):
    from navigation.live.watchdog import tool_reading

    pose, word = tool_reading(np.eye(4), status)
    assert (pose is not None) == seen
    assert word == (None if seen else status or "identity matrix, no status")
    near = np.eye(4)
    near[0, 3] = 2e-6  # a tool 2 um from the tracker's origin is a pose
    assert tool_reading(near, None)[0] is not None


# ---- the watchdog's and the correction's edges, with literal values (the mutation run's ------
# ---- survivors: docs/results.md, "make mutate: the live watchdog" ----------------------


def test_a_tool_exactly_half_a_second_old_is_still_current():
    """STALE is *older* than 0.5 s: at 0.5 s the last poses are current, 1/64 s later not."""
    at = run([full(0.0), Tick(0.5)])[-1].status
    assert at["state"] == "OK" and at["tools"]["Reference"] == {"age_s": 0.5, "state": "OK"}
    past = run([full(0.0), Tick(0.5 + 1 / 64)])[-1].status
    assert past["state"] == "NO_REFERENCE" and past["tools"]["Stylus"]["state"] == "STALE"


def test_the_trackers_word_is_named_and_forgotten_once_the_tool_is_seen_again():
    """A reading of None without a word is "not seen"; a tool seen again loses the word it had:
    hidden later, it is named without it."""
    hidden = {**full(0.1).readings, "Stylus": None}
    later = frame(0.8, Reference=reference(), RobotMarker=robot_marker())
    quiet = run([full(0.0), Frame(0.1, hidden), later])[-1].status
    assert quiet["reason"] == "not updated for 0.5 s: Stylus (tracker: not seen)"
    said = Frame(0.1, hidden, said={"Stylus": "MISSING"})
    back = run([full(0.0), said, full(0.2), later])[-1].status
    assert back["state"] == "STALE" and back["reason"] == "not updated for 0.5 s: Stylus"


def _tube(*samples: tuple[float, float]) -> tuple[tuple[float, np.ndarray], ...]:
    """A tube tip's history: (time s, x mm) pairs, the tip on the ct x axis. Dyadic times:
    the window's edges are hit exactly."""
    return tuple((float(s), np.array([x, 0.0, 0.0])) for s, x in samples)


def test_the_tube_is_settled_over_the_last_half_second_by_the_means_of_its_halves():
    """Settled: seen for 0.5 s at least (edge included), and the later quarter second's mean
    tip within 0.2 mm (edge included) of the earlier's; the sample at the window's start and
    the one at its middle count (to the earlier and to the later half)."""
    from navigation.live.watchdog import _settled

    still = _tube((0.0, 0.0), (0.25, 0.0), (0.5, 0.0))
    assert _settled(still, 0.5)  # spans exactly 0.5 s, the first sample in the window
    late_start = _tube((10.0, 0.0), (10.125, 0.0), (10.25, 0.0), (10.375, 0.0))
    assert not _settled(late_start, 10.375)  # seen for 0.375 s only
    assert _settled((*late_start, *_tube((10.5, 0.0))), 10.5)
    # The means: 0.3 mm in the last sample moves the later half's mean 0.15 mm (settled); the
    # sample at the middle is the later half's (with it the earlier half would read 0.15 mm).
    assert _settled(_tube((0.0, 0.0), (0.25, 0.0), (0.5, 0.3)), 0.5)
    assert not _settled(_tube((0.0, 0.0), (0.25, 0.3), (0.5, 0.3)), 0.5)
    assert _settled(_tube((0.0, 0.0), (0.5, 0.2)), 0.5)  # 0.2 mm: within
    assert not _settled(_tube((0.0, 0.0), (0.5, 0.25)), 0.5)
    assert not _settled(_tube((0.0, 0.0), (0.75, 0.0)), 0.75)  # nothing in the earlier half
    assert not _settled((), 1.0)


def test_a_correction_is_redone_when_the_tube_moved_or_after_two_seconds():
    """Where the tube is now: the mean tip over the last 0.25 s (edge included); moved when
    more than 0.2 mm from the corrected tip; retried when the correction is more than 2 s old
    even if the tube did not move. ``corrected`` records that mean and clears ``reached``."""
    from navigation.live.watchdog import _not_corrected_here

    zero = np.zeros(3)
    tube = _tube((0.0, 0.0), (0.125, 0.0), (0.25, 0.9), (0.375, 0.0), (0.5, 0.0))
    assert _not_corrected_here(Watch(tube=tube, corrected_s=0.0, corrected_tip=zero), 0.5)
    at_edge = Watch(tube=_tube((0.5, 0.2)), corrected_s=0.0, corrected_tip=zero)
    assert not _not_corrected_here(at_edge, 0.5)  # 0.2 mm: not moved
    put = Watch(tube=_tube((2.0, 0.0), (2.0 + 1 / 64, 0.0)), corrected_s=0.0, corrected_tip=zero)
    assert not _not_corrected_here(put, 2.0)  # 2 s old: not yet
    assert _not_corrected_here(put, 2.0 + 1 / 64)  # older: again
    assert _not_corrected_here(Watch(), 0.0)
    after = corrected(replace(Watch(tube=tube), reached=True), 0.5)
    assert after.corrected_s == 0.5 and after.reached is False
    np.testing.assert_allclose(after.corrected_tip, [0.3, 0.0, 0.0], atol=1e-12)  # mm
    assert corrected(Watch(), 1.0).corrected_tip is None


def test_a_registration_read_again_is_new_only_when_its_transform_or_points_differ():
    """A registration file re-saved or copied (the same numbers, as lists from JSON) does not
    clear the REFERENCE_MOVED latch; a moved transform, a check point moved 0.1 mm, added or
    dropped does."""
    from navigation.live.watchdog import is_new_registration

    T, points = SCENE.T_ref_ct, dict(SCENE.check_points_ref)
    assert not is_new_registration(SCENE, T.copy(), {k: v.copy() for k, v in points.items()})
    assert not is_new_registration(SCENE, T.tolist(), {k: v.tolist() for k, v in points.items()})
    moved = T.copy()
    moved[0, 3] += 0.1  # mm
    assert is_new_registration(SCENE, moved, points)
    shifted = {k: v + np.array([0.0, 0.1, 0.0]) for k, v in points.items()}
    assert is_new_registration(SCENE, T, shifted)
    assert is_new_registration(SCENE, T, {**points, "CP2": np.array([1.0, 2.0, 3.0])})
    assert is_new_registration(SCENE, T, {})


def test_the_log_records_each_change_once_with_its_time_and_frame():
    """The session log (the events): the connection, each tool's and the state's change once,
    with its time (s) and frame number; the status names its format, frame and trajectory."""
    steps = run(
        [
            Connection(0.0, True),
            full(0.1),
            Frame(0.2, full(0.2).readings, tracker_s=1234.56789012),
            frame(0.75, Reference=reference(), RobotMarker=robot_marker()),
        ]
    )
    ok = [{"event": "tool", "tool": t, "from": "MISSING", "to": "OK"} for t in TOOLS_ORDER]
    expected = [
        {"event": "connection", "connected": True, "time_s": 0.0, "frame": 0},
        *[{**e, "time_s": 0.1, "frame": 1} for e in ok],
        {
            "event": "state",
            "from": "NO_TRACKER",
            "to": "OK",
            "reason": "",
            "time_s": 0.1,
            "frame": 1,
        },
        {
            "event": "tool",
            "tool": "Stylus",
            "from": "OK",
            "to": "STALE",
            "time_s": 0.75,
            "frame": 3,
        },
        {
            "event": "state",
            "from": "OK",
            "to": "STALE",
            "reason": "not updated for 0.5 s: Stylus",
            "time_s": 0.75,
            "frame": 3,
        },
    ]
    assert [e for s in steps for e in s.events] == expected
    status = steps[2].status
    assert (status["format"], status["frame"], status["trajectory"]) == (
        "navigation-status/1",
        2,
        "L3 left",
    )
    assert status["tracker_time_s"] == 1234.56789  # s, to the microsecond
    assert status["depth_mm"] == pytest.approx(-TOL.standoff_mm, abs=1e-6)  # the tube stands off
    R_ref_tip = steps[2].outputs["StylusTipToReference"][:3, :3]  # the pointer's own rotation
    np.testing.assert_allclose(R_ref_tip @ R_ref_tip.T, np.eye(3), atol=1e-12)
    unseen = run([frame(0.1, Stylus=stylus_at(TRAJ.entry_ct))])[0]  # no reference: nothing shown
    assert unseen.outputs == {"StylusTipToReference": None, "GuideToReference": None}
    first = [e for e in run([full(0.0)])[0].events if e["event"] == "tool"]
    assert [(e["tool"], e["from"], e["to"]) for e in first] == [
        (t, "MISSING", "OK") for t in TOOLS_ORDER
    ]  # a first event a frame: from the unknown


TOOLS_ORDER = ("Reference", "Stylus", "RobotMarker")


def test_reached_is_set_once_the_tube_is_on_the_plan_after_a_correction():
    """``reached``: the tube seen OK since the last correction (the session's word on where
    the robot is); cleared by ``corrected``, set by an OK frame, kept when off again."""
    steps = run([full(k / 60, offset=1.5) for k in range(40)])
    after = corrected(steps[-1].watch, steps[-1].status["time_s"])
    off = run([full(1.0, offset=1.5)], watch=after)[-1].watch
    assert after.reached is False and off.reached is False
    on, again = run([full(1.1, offset=0.3), full(1.2, offset=1.5)], watch=off)
    assert on.status["state"] == "OK" and on.watch.reached is True
    assert again.status["state"] == "OFF_PLAN" and again.watch.reached is True


def test_a_message_of_another_type_keeps_the_tracker_alive():
    """A tick carrying the time of a STATUS or IMAGE message (``data_s``): no NO_TRACKER until
    2 s after it; an older data time never moves the last message back."""
    alive = run([full(0.0), Tick(1.5, data_s=1.5), Tick(3.0)])[-1].status
    assert alive["state"] == "NO_REFERENCE"  # 1.5 s since the last message
    gone = run([full(0.0), Tick(1.5, data_s=1.5), Tick(3.6)])[-1].status
    assert gone["state"] == "NO_TRACKER" and gone["reason"] == "no message for 2.1 s"
    older = run([full(1.0), Tick(1.5, data_s=0.5), Tick(2.9)])[-1].status
    assert older["state"] == "NO_REFERENCE"  # 1.9 s since the frame at 1.0 s


def test_a_reregistration_remeasures_a_pointer_still_on_the_check_point():
    """Re-registration clears the latch and the touch: the pointer held on the check point
    through it is measured afresh (the array still bumped 2 mm: latched again)."""
    shift = np.array([2.0, 0.0, 0.0])
    held = run([full(0.0), *_touch(0.1, shift)])
    assert held[-1].status["state"] == "REFERENCE_MOVED"
    assert held[-1].status["reference_moved"]["time_s"] == pytest.approx(0.4, abs=0.02)  # s
    again = run([Reregistration(0.7), *_touch(0.71, shift)], watch=held[-1].watch)
    frames = held[-1].watch.frames
    cleared = {"event": "latch cleared", "reason": "re-registration", "time_s": 0.7}
    assert again[0].events[0] == {**cleared, "frame": frames}  # then the state change
    checks = [e for s in again for e in s.events if e["event"] == "reference check"]
    assert len(checks) == 1 and checks[0]["shift_mm"] == pytest.approx(2.0, abs=1e-6)
    assert again[-1].status["state"] == "REFERENCE_MOVED"


def test_the_touch_is_measured_at_the_nearest_check_point_with_its_jitter():
    """Two check points: the touch is the nearest one's (not the first named). A tip
    jittering +-0.2 mm about the point (each sample within the 0.5 mm stillness) is still."""
    T_ref_ct = invert_transform(T_CT_REF)
    far = (T_ref_ct @ np.append(CP_CT + np.array([0.0, 0.0, 30.0]), 1.0))[:3]
    scene = replace(SCENE, check_points_ref={"A": far, **SCENE.check_points_ref})
    steps = run([full(0.0), *_touch(0.1, np.array([0.3, 0.0, 0.0]))], scene=scene)
    checks = [e for s in steps for e in s.events if e["event"] == "reference check"]
    assert [(c["point"], c["shift_mm"]) for c in checks] == [("CP", pytest.approx(0.3, abs=1e-6))]
    jitter = [
        frame(
            0.1 + k / 60,
            Reference=reference(),
            Stylus=stylus_at(CP_CT + np.array([0.2 * (-1) ** k, 0.0, 0.0])),
            RobotMarker=robot_marker(),
        )
        for k in range(30)
    ]
    checks = [
        e for s in run([full(0.0), *jitter]) for e in s.events if e["event"] == "reference check"
    ]
    assert len(checks) == 1 and checks[0]["shift_mm"] < 0.05  # mm: the mean of the jitter


def test_off_plan_past_1_mm_or_1_5_deg_and_back_below_0_8_of_them():
    """The documented limits with literal values: OK at 0.9 mm / 1.4 deg, OFF_PLAN at 1.1 mm /
    1.6 deg; once off, back only below 0.8 times both (1.2 deg: off at 1.25, OK at 1.15)."""
    for offset, angle, state in ((0.9, 0.0, "OK"), (0.0, 1.4, "OK"), (1.1, 0.0, "OFF_PLAN")):
        assert run([full(0.0, offset=offset, angle=angle)])[-1].status["state"] == state
    back = run([full(0.0, offset=0.0, angle=a) for a in (1.6, 1.25, 1.15)])
    assert [s.status["state"] for s in back] == ["OFF_PLAN", "OFF_PLAN", "OK"]
