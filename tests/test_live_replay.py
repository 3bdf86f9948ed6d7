"""Issue 34: a replay behaves as the live session did (the same per-frame path: superseded
frames, the tracker's liveness between frames, transport notes, a tracker clock reset), without
sockets: the live loop's own reading and ticking functions fed a scripted tracker."""

from __future__ import annotations

import io

import numpy as np
import pytest
from test_live_state import SCENE, reference, robot_marker, stylus_at

from navigation.formats.igtl import HEADER, Deframer, Message, restamp, transform_message
from navigation.formats.plus import SequenceRecorder, TrackedFrame, read_recording
from navigation.live import Connection
from workflow.navigate import Session
from workflow.navigate_live import LiveLinks, _read_tracker, _Ticks, recording_fields
from workflow.navigate_replay import run_replay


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
