"""Issue 34: a replay behaves as the live session did (the same per-frame path: superseded
frames, the tracker's liveness between frames, transport notes, a tracker clock reset), without
sockets: the live loop's own reading and ticking functions fed a scripted tracker."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest
from test_live_state import SCENE, reference, robot_marker, stylus_at

from navigation.formats.igtl import HEADER, Deframer, Message, restamp, transform_message
from navigation.formats.plus import SequenceRecorder, TrackedFrame, read_recording
from navigation.live.watchdog import Connection
from workflow.live.loop import LiveLinks, _read_tracker, _Ticks, recording_fields
from workflow.live.replay import run_replay
from workflow.live.session import Session


class ScriptedTracker:
    """A tracker connection whose reads are scripted: ``(arrival, frames stamps)`` with the
    tools' messages, and ``(arrival, None)``: a message of another type (an IMAGE) only."""

    def __init__(self, script) -> None:
        self.script = list(script)
        self.last_message_s = None

    def read(self, clock):
        now, chunks = clock(), []
        while self.script and self.script[0][0] <= now + 1e-9:
            arrival, stamps = self.script.pop(0)
            self.last_message_s = arrival
            if stamps is not None:
                chunks.append((arrival, [m for s in stamps for m in _messages(s)]))
        return chunks, True


def _messages(stamp: float) -> list[Message]:
    poses = {
        "Reference": reference(),
        "Stylus": stylus_at(SCENE.trajectory.entry_ct),
        "RobotMarker": robot_marker(0.3, 0.1),
    }
    return [Message("TRANSFORM", f"{k}ToTracker", stamp, matrix=T) for k, T in poses.items()]


def _live(script, end_s: float, path) -> tuple[Session, str, str]:
    """The live loop's steps, turn by turn every 10 ms of a scripted clock."""
    status, events = io.StringIO(), io.StringIO()
    session = Session(SCENE, status_file=status, events_file=events)
    session.recorder = SequenceRecorder(path)
    links = LiveLinks(ScriptedTracker(script), None, connections=["0.0:1"])
    ticks = _Ticks(session, links)
    now = {"t": 0.0}
    session.handle(Connection(0.0, True))
    for k in range(1, int(end_s * 100) + 1):
        now["t"] = round(k / 100, 6)
        ticks.until(now["t"])
        if now["t"] == 1.5:
            session.note("a viewer refused (test)", now["t"], echo=False)
        _read_tracker(session, links.tracker, lambda: now["t"], ticks.until)
    session.recorder.custom = recording_fields(session, links, end_s)
    session.recorder.close()
    return session, status.getvalue(), events.getvalue()


def test_a_replay_gives_the_live_sessions_statuses_and_events(tmp_path):
    """Frames at 50 Hz, two in one read (the first superseded), then 2.5 s of video only (the
    tracker alive, no frames: not NO_TRACKER), then the tracker's clock restarted."""
    script = [(round(0.05 + k / 50, 6), [1000.0 + k / 50]) for k in range(40)]
    script.insert(10, (0.25, [1000.19, 1000.195]))  # a burst: two frames of the same tools
    script += [(round(0.9 + k / 2, 6), None) for k in range(1, 6)]  # IMAGEs at 2 Hz
    script += [(round(3.5 + k / 50, 6), [5.0 + k / 50]) for k in range(20)]  # clock reset
    rec = tmp_path / "live.igs.mha"
    live, status, events = _live(script, 4.2, rec)
    assert live.counts["frames superseded"] >= 1
    assert '"event":"tracker clock reset"' in events and events.count("clock reset") == 1
    header, frames = read_recording(rec)
    replayed_status, replayed_events = io.StringIO(), io.StringIO()
    again = Session(SCENE, status_file=replayed_status, events_file=replayed_events)
    run_replay(again, header, frames)
    assert replayed_status.getvalue() == status
    assert replayed_events.getvalue() == events
    assert again.counts["frames superseded"] == live.counts["frames superseded"]
    # The video kept the tracker alive live: never NO_TRACKER for lack of messages.
    assert "no message for" not in status
    # The recording's time base restarted: increasing, its intervals kept, none 1 us apart.
    stamps = np.array([f.timestamp_s for f in frames])
    steps = np.diff(stamps)
    assert np.all(steps > 0) and steps.min() > 1e-3
    raw = [f.unfiltered_s for f in frames]
    assert min(raw) == pytest.approx(5.0) and max(raw) > 1000.0


def test_the_recorder_restarts_its_time_base_when_the_tracker_clock_resets(tmp_path):
    recorder = SequenceRecorder(tmp_path / "r.igs.mha")
    resets = [
        recorder.add(TrackedFrame(s, {"ReferenceToTracker": (np.eye(4), "OK")}), None, 0.02)
        for s in (100.0, 100.02, 100.02, 0.5, 0.52)
    ]
    recorder.close()
    assert resets == [None, None, None, (100.02, 0.5), None]
    _, frames = read_recording(tmp_path / "r.igs.mha")
    stamps = [f.timestamp_s for f in frames]
    np.testing.assert_allclose(np.diff(stamps), [0.02, 1e-6, 0.02, 0.02], atol=1e-9)
    assert [f.unfiltered_s for f in frames] == [100.0, 100.02, 100.02, 0.5, 0.52]


def test_a_static_message_restamped_is_the_message_packed_at_that_time():
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    packed = restamp(transform_message("ReferenceToRAS", T, 0.0), 1_700_000_000.25)
    fields = HEADER.unpack(packed[:58])
    assert fields[3] == 1_700_000_000 and abs(fields[4] / 2**32 - 0.25) < 1e-9
    (message,) = Deframer().feed(packed)  # the CRC (of the body) still holds
    assert message.timestamp == pytest.approx(1_700_000_000.25, abs=1e-6)
    np.testing.assert_allclose(message.matrix, T)


def _foreign(kind: str, body: bytes, version: int = 1, crc: int | None = None) -> bytes:
    from pyigtl.messages import CRC64

    stamp = (1, 0)
    crc = CRC64(body) if crc is None else crc
    return HEADER.pack(version, kind.encode(), b"Video", *stamp, len(body), crc) + body


def test_a_foreign_header_is_believed_only_when_plausible_and_its_crc_checked():
    """Another type's body is skipped by its size only when its v2 extended header is one
    (its size, a metadata index of 2 + 8n bytes, both within the body); a body whose CRC does
    not match its header is a CRC drop, not a skipped message; byte by byte alike."""
    import struct

    good = transform_message("ReferenceToTracker", reference(), 1.0)
    pixels = bytes(range(256)) * 40
    v2 = struct.pack(">HHII", 12, 2, 0, 0) + pixels + b"\x00\x00"
    cases = [
        _foreign("IMAGE", pixels),  # v1: skipped
        _foreign("IMAGE", v2, version=2),  # v2, plausible: skipped
        _foreign("IMAGE", struct.pack(">HHII", 12, 7, 0, 0) + pixels, version=2),  # index 7 B
        _foreign("IMAGE", struct.pack(">HHII", 12, 2, 2**31, 0) + pixels, version=2),  # past
        _foreign("STATUS", bytes(30), crc=99),  # its CRC wrong: a CRC drop
    ]
    stream = b"".join(good + c for c in cases) + good
    d = Deframer()
    got = d.feed(stream)
    assert len(got) == len(cases) + 1  # every TRANSFORM, whatever came between
    assert d.skipped == {"IMAGE": 2}
    assert d.dropped["crc"] == 1 and d.dropped["garbage_bytes"] > 0
    d2 = Deframer()
    one = [m for k in range(0, len(stream), 7) for m in d2.feed(stream[k : k + 7])]
    assert len(one) == len(got) and d2.skipped == d.skipped and d2.dropped == d.dropped


# ---- recordings written elsewhere: what a replay takes as a pose -------------------------------


def _plus_text(frames: list[dict[str, str]], dim: int | None = None, status: bool = True) -> str:
    """A tracked sequence laid out as PLUS writes one (by hand, not by our writer): per frame
    ``{device: "16 numbers"}``, stamped 0.02 s apart from 100 s; ``status``: with each
    ``...TransformStatus = OK``."""
    lines = [
        "ObjectType = Image", "NDims = 3", "AnatomicalOrientation = RAI", "BinaryData = True",
        "CompressedData = False", f"DimSize = 0 0 {len(frames) if dim is None else dim}",
        "ElementType = MET_UCHAR",
    ]  # fmt: skip
    for k, tools in enumerate(frames):
        for device, numbers in tools.items():
            lines.append(f"Seq_Frame{k:04d}_{device}Transform = {numbers}")
            if status:
                lines.append(f"Seq_Frame{k:04d}_{device}TransformStatus = OK")
        lines.append(f"Seq_Frame{k:04d}_Timestamp = {100 + 0.02 * k:.6f}")
    return "\n".join([*lines, "ElementDataFile = LOCAL", ""])


def _numbers(T: np.ndarray) -> str:
    return " ".join(f"{v:.6f}" for v in np.asarray(T).ravel())


def _replayed(path) -> list[dict]:
    import json

    out = io.StringIO()
    session = Session(SCENE, status_file=out)
    run_replay(session, *read_recording(path))
    return [json.loads(line) for line in out.getvalue().splitlines()]


def test_a_replayed_identity_without_a_status_is_a_tool_not_seen(tmp_path):
    """PLUS with ``SendValidTransformsOnly="FALSE"`` and no status: the pointer sent as the
    identity is not seen (as live), never a pointer at the tracker's origin; with a status
    ``OK`` the same identity is a pose, as the file says."""
    frames = [
        {
            "ReferenceToTracker": _numbers(reference()),
            "StylusToTracker": _numbers(np.eye(4)),
            "RobotMarkerToTracker": _numbers(robot_marker(0.3, 0.1)),
        }
        for _ in range(40)
    ]
    path = tmp_path / "plus.igs.mha"
    path.write_text(_plus_text(frames, status=False))
    statuses = _replayed(path)
    assert all(s["pointer_to_entry_mm"] is None for s in statuses)
    last = statuses[-1]
    assert last["state"] == "STALE" and last["tools"]["Stylus"]["state"] == "MISSING"
    assert "Stylus (tracker: identity matrix, no status)" in last["reason"]
    path.write_text(_plus_text(frames, status=True))
    stated = [s for s in _replayed(path) if s["frame"] > 0]
    assert stated and all(s["pointer_to_entry_mm"] is not None for s in stated)


def test_an_identity_sent_without_a_status_is_recorded_so_and_replays_alike(tmp_path):
    """Live, the stylus as the identity without a status: recorded as sent (no status field),
    so that the replay names it as live did, byte for byte."""
    global _messages
    plain = _messages

    def with_identity(stamp: float) -> list[Message]:
        out = plain(stamp)
        if stamp >= 1000.2:
            out[1] = Message("TRANSFORM", "StylusToTracker", stamp, matrix=np.eye(4))
        return out

    _messages = with_identity
    try:
        script = [(round(0.05 + k / 50, 6), [1000.0 + k / 50]) for k in range(60)]
        rec = tmp_path / "live.igs.mha"
        _, status, events = _live(script, 1.4, rec)
    finally:
        _messages = plain
    assert "identity matrix, no status" in status
    text = rec.read_text()
    assert "Seq_Frame0030_StylusToTrackerTransformStatus" not in text
    assert "Seq_Frame0030_ReferenceToTrackerTransformStatus = OK" in text
    header, frames = read_recording(rec)
    replayed_status, replayed_events = io.StringIO(), io.StringIO()
    run_replay(
        Session(SCENE, status_file=replayed_status, events_file=replayed_events), header, frames
    )
    assert replayed_status.getvalue() == status and replayed_events.getvalue() == events


def _refusal(tmp_path, text: str):
    from common.errors import InputError

    path = tmp_path / "bad.igs.mha"
    path.write_text(text)
    with pytest.raises(InputError) as caught:
        read_recording(path)
    message = str(caught.value)
    assert message.count(str(path)) == 1, message  # the file named once
    return message


def test_a_recorded_pose_that_is_not_rigid_is_refused(tmp_path):
    """A transform the file says is OK must be a rotation and a translation: a scaled one
    (1 %), a reflection, a shear are refused naming the frame's field; not OK, it is no pose
    and may be anything."""
    good = {"ReferenceToTracker": _numbers(reference())}
    for T in (np.diag([1.01, 1.01, 1.01, 1.0]), np.diag([1.0, 1.0, -1.0, 1.0])):
        bad = reference() @ T
        text = _plus_text([good, {"ReferenceToTracker": _numbers(bad)}, good])
        message = _refusal(tmp_path, text)
        assert "Seq_Frame0001_ReferenceToTrackerTransform" in message and "rigid" in message
    sheared = np.eye(4)
    sheared[0, 1] = 0.05
    text = _plus_text([good, {"ReferenceToTracker": _numbers(reference() @ sheared)}])
    assert "Seq_Frame0001_ReferenceToTrackerTransform" in _refusal(tmp_path, text)
    missing = _plus_text([good, {"ReferenceToTracker": _numbers(np.zeros((4, 4)))}]).replace(
        "Seq_Frame0001_ReferenceToTrackerTransformStatus = OK",
        "Seq_Frame0001_ReferenceToTrackerTransformStatus = MISSING",
    )
    path = tmp_path / "missing.igs.mha"
    path.write_text(missing)
    assert read_recording(path)[1][1].transforms["ReferenceToTracker"][1] == "MISSING"


def test_a_frame_count_or_a_frame_given_twice_is_refused(tmp_path):
    good = {"ReferenceToTracker": _numbers(reference())}
    three = [good, good, good]
    message = _refusal(tmp_path, _plus_text(three, dim=5))
    assert "DimSize" in message and "3 frames" in message
    twice = _plus_text(three).replace("DimSize = 0 0 3", "DimSize = 0 0 3\nDimSize = 0 0 5")
    assert "DimSize: expected once in the header" in _refusal(tmp_path, twice)
    text = _plus_text(three)
    block = "\n".join(line for line in text.splitlines() if line.startswith("Seq_Frame0001_"))
    doubled = text.replace("ElementDataFile", block + "\nElementDataFile")
    message = _refusal(tmp_path, doubled.replace("DimSize = 0 0 3", "DimSize = 0 0 4"))
    assert "Seq_Frame0001_ReferenceToTrackerTransform" in message and "once per frame" in message
    bad_stamp = text.replace(
        "Seq_Frame0001_Timestamp = 100.020000", "Seq_Frame0001_Timestamp = soon"
    )
    message = _refusal(tmp_path, bad_stamp)
    assert "a finite number" in message and "Seq_Frame0001_Timestamp" in message


@pytest.mark.parametrize(
    ("sent", "word"),
    [("OUT OF VIEW", "OUT_OF_VIEW"), ("missing", "MISSING"), ("X\nGARBAGE", "INVALID"),
     ("out-of-view", "OUT_OF_VIEW"), (" ", "OK")],
)  # fmt: skip
def test_a_trackers_status_is_one_word_live_recorded_and_replayed(tmp_path, sent, word):
    """Whatever text a tracker sends as ``TransformStatus`` (spaces, a newline, another
    alphabet), the session names one word, records it in a file that reads back, and the
    replay names the same word."""
    from navigation.formats.igtl import status_word, transform_message
    from navigation.live.watchdog import Frame

    (message,) = Deframer().feed(transform_message("StylusToTracker", np.eye(4), 1.0, sent))
    assert message.status == word
    assert status_word("Vue perdue é") == "INVALID"  # another alphabet (pyigtl sends ASCII)
    seen = word == "OK"
    recorder = SequenceRecorder(tmp_path / "s.igs.mha")
    session = Session(SCENE, recorder=recorder)
    reading = None if not seen else np.eye(4)
    said = {} if seen else {"Stylus": message.status}
    session.record(Frame(0.1, {"Reference": reference(), "Stylus": reading}, said=said))
    recorder.close()
    _, (frame,) = read_recording(tmp_path / "s.igs.mha")
    assert frame.transforms["StylusToTracker"][1] == word


def _session_recording(tmp_path):
    script = [(round(0.05 + k / 50, 6), [1000.0 + k / 50]) for k in range(20)]
    rec = tmp_path / "live.igs.mha"
    _live(script, 0.6, rec)
    return rec.read_text()


def test_a_recordings_session_fields_are_checked_where_it_is_read(tmp_path):
    """A recording's own fields, edited, are refused in one line naming the file and field
    (never a traceback, never a tick list for 1e9 s): by ``check`` and ``--replay`` alike."""
    import json
    import re

    from common.errors import InputError

    text = _session_recording(tmp_path)
    assert "SpineNav_SessionEnd_s" in text and "SpineNav_Connections = 0.0:1" in text
    T = np.diag([3.0, 3.0, 3.0, 1.0]).tolist()
    rereg = json.dumps({"time_s": 0.3, "T_ref_ct": T, "check_points_ref": {}})
    cp = {"CP": [0, float("nan"), 0]}
    nan_point = json.dumps({"time_s": 0.3, "T_ref_ct": np.eye(4).tolist(), "check_points_ref": cp})
    values = {
        "SpineNav_SessionEnd_s": ("inf", "1e9", "abc"),
        "SpineNav_Connections": ("abc:1", "0.0:2"),
        "SpineNav_Reregistration_000": (rereg, "{not json", nan_point),
        "SpineNav_Note_0000": ('{"note": "x"}', '{"time_s": "1", "note": "x"}'),
        "SpineNav_Liveness": ("abc", "inf:nan"),
        "session": (
            "SpineNav_Liveness = 1e9:1e9",
            'SpineNav_Note_0000 = {"time_s": 1e9, "note": "x"}',
        ),
    }
    cases = {key: [v if " = " in v else f"{key} = {v}" for v in vs] for key, vs in values.items()}
    cases["SpineNavProcessed_s"] = ["Seq_Frame0003_SpineNavProcessed_s = abc"]
    for field, lines in cases.items():
        for line in lines:
            key = line.partition(" = ")[0]
            edited = re.sub(rf"^{key} = .*$", line, text, flags=re.M)
            if edited == text:  # not in the recording: add it
                edited = text.replace("ElementDataFile", f"{line}\nElementDataFile")
            path = tmp_path / "edited.igs.mha"
            path.write_text(edited)
            with pytest.raises(InputError) as caught:
                read_recording(path)
            message = str(caught.value)
            assert str(path) in message and "\n" not in message, line
            assert field in message or "session" in message, (line, message)


def test_a_recording_of_a_session_that_never_connected_replays_no_connection(tmp_path):
    text = _session_recording(tmp_path)
    never = re.sub(r"^SpineNav_Connections = .*$", "SpineNav_Connections = ", text, flags=re.M)
    kept = [line for line in never.splitlines() if not line.startswith("Seq_Frame")]
    frames_removed = "\n".join(kept)
    path = tmp_path / "never.igs.mha"
    path.write_text(
        frames_removed.replace(
            re.search(r"DimSize = .*", frames_removed).group(0), "DimSize = 0 0 0"
        )
    )
    out = io.StringIO()
    events = io.StringIO()
    run_replay(Session(SCENE, status_file=out, events_file=events), *read_recording(path))
    assert '"connection"' not in events.getvalue()
