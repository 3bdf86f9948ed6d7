"""Issue 20: OpenIGTLink in and out, PLUS recordings, and ``spine-nav navigate`` /
``tracker-sim`` on real sockets against real pyigtl peers."""

from __future__ import annotations

import json
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from live_helpers import (
    DEADLINE_S,
    ROOT,
    Navigate,
    SimulatedTracker,
    Viewer,
    navigate_args,
    run_navigate,
)

from navigation.formats.igtl import (
    HEADER,
    Deframer,
    parse_header,
    point_message,
    rigid,
    string_message,
    transform_message,
)
from navigation.formats.plus import read_sequence, write_sequence
from robot.transforms import pose_to_matrix

DATA = Path(__file__).resolve().parent / "data" / "plus"
PLUS_FILE = DATA / "StylusPivot.igs.mha"
T = pose_to_matrix(np.array([10.0, -20.0, 1400.0, 0.3, -0.2, 0.1]))


@pytest.fixture(scope="module")
def world(live_world):
    return live_world


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---- the wire format --------------------------------------------------------------------------


def test_our_messages_and_pyigtls_read_each_other():
    import pyigtl

    ours = transform_message("ReferenceToTracker", T, 1234.5)
    fields = pyigtl.MessageBase.parse_header(ours[:58])
    theirs = pyigtl.MessageBase.create_message(fields["message_type"])
    theirs.unpack(fields, ours[58:])
    np.testing.assert_allclose(theirs.matrix, T, atol=1e-3)  # float32 on the wire
    assert theirs.device_name == "ReferenceToTracker"
    v3 = pyigtl.TransformMessage(T, timestamp=5.0, device_name="StylusToTracker")
    v3.header_version = 2
    v3.metadata = {"TransformStatus": "MISSING"}
    text = pyigtl.StringMessage("hello", device_name="Note").pack()
    got = Deframer().feed(v3.pack() + text + point_message("Plan", {"e": np.ones(3)}, 1.0))
    assert [m.message_type for m in got] == ["TRANSFORM", "STRING", "POINT"]
    assert got[0].status == "MISSING" and got[1].text == "hello"
    np.testing.assert_allclose(got[2].points["e"], np.ones(3))
    with pytest.raises(Exception, match="20 ASCII bytes"):
        transform_message("AVeryLongDeviceNameOver20", T, 1.0)


def _with_header(
    kind: str, name: str, body: bytes, crc: int | None = None, size=None, version: int = 1
) -> bytes:
    from pyigtl.messages import CRC64

    header = HEADER.pack(
        version,
        kind.encode(),
        name.encode(),
        1,
        0,
        len(body) if size is None else size,
        CRC64(body) if crc is None else crc,
    )
    return header + body


def test_malformed_messages_are_dropped_counted_and_the_stream_goes_on():
    good = transform_message("ReferenceToTracker", T, 1.0)
    nan = np.array(T)
    nan[0, 0] = np.nan
    skew = np.array(T)
    skew[:3, :3] *= 1.5
    matrix_body = good[58:]
    cases = {
        "garbage": b"\x00\x13not a message at all\xff" * 4,
        "bad crc": _with_header("TRANSFORM", "ReferenceToTracker", matrix_body, crc=12345),
        "unknown type": _with_header("FOO", "Thing", b"\x00" * 16),
        "image": _with_header("IMAGE", "Video", b"\x00" * 100),
        "nan": _nan_message(nan),
        "not rigid": _nan_message(skew),
        "short body": _with_header("TRANSFORM", "ReferenceToTracker", matrix_body[:40]),
        "1 GB body": HEADER.pack(1, b"TRANSFORM", b"ReferenceToTracker", 1, 0, 2**30, 0),
        # Issue 34's bad input: 20 bytes with a 20-byte name (no NUL), v3 metadata sizes
        # beyond the body, a body of 2**64 - 1.
        "20 bytes, no NUL": _with_header("TRANSFORM", "A" * 20, matrix_body[:20]),
        "metadata past the body": _with_header(
            "TRANSFORM", "ReferenceToTracker",
            struct.pack(">HHII", 12, 5000, 70000, 0) + matrix_body, version=2,
        ),
        "2**64-1 body": HEADER.pack(1, b"TRANSFORM", b"StylusToTracker", 1, 0, 2**64 - 1, 0),
        "position": _with_header("POSITION", "ReferenceToTracker", struct.pack(">7f", *POSE7)),
        "status": _with_header("STATUS", "Tracker", b"\x00" * 30),
    }  # fmt: skip
    stream = b"".join(good + bad for bad in cases.values()) + good
    d = Deframer()
    messages = d.feed(stream)
    assert len(messages) == len(cases) + 2  # every good message and the POSITION, nothing else
    assert all(m.device_name == "ReferenceToTracker" for m in messages)
    position = [m for m in messages if m.message_type == "POSITION"]
    assert len(position) == 1 and rigid(position[0].matrix)
    np.testing.assert_allclose(position[0].matrix[:3, 3], POSE7[:3], atol=1e-4)
    assert d.dropped["crc"] >= 1 and d.dropped["type"] == 0 and d.dropped["content"] == 5
    assert d.dropped["body_size"] == 2  # 1 GB and 2**64 - 1: never believed, never allocated
    assert d.skipped == {"FOO": 1, "IMAGE": 1, "STATUS": 1}  # passed by, by their size
    assert d.dropped["garbage_bytes"] > 0 and len(d.buffer) == 0 and d.fatal is None
    # Byte by byte, the same messages (bodies split across reads).
    d2 = Deframer()
    one = [m for k in range(len(stream)) for m in d2.feed(stream[k : k + 1])]
    assert len(one) == len(messages) and d2.dropped == d.dropped and d2.skipped == d.skipped


POSE7 = (10.0, -20.0, 1300.0, 0.0, 0.0, np.sin(0.2), np.cos(0.2))


def test_other_types_are_streamed_past_and_a_huge_body_ends_the_stream():
    """A 2.4 MB IMAGE between two TRANSFORMs is skipped as it arrives (never held); a body
    beyond 256 MiB cannot be skipped within reason: the stream is declared ended."""
    good = transform_message("ReferenceToTracker", T, 1.0)
    image = _with_header("IMAGE", "Video", bytes(1024 * 768 * 3 + 72))
    stream = good + image + good
    d = Deframer()
    got = []
    for k in range(0, len(stream), 65536):
        got += d.feed(stream[k : k + 65536])
        assert len(d.buffer) < 70_000  # the image is never held
    assert len(got) == 2 and d.skipped == {"IMAGE": 1} and not d.dropped
    huge = HEADER.pack(1, b"IMAGE", b"Video", 1, 0, 2**64 - 1, 0)
    d = Deframer()
    assert len(d.feed(good + huge + good)) == 1
    assert d.fatal is not None and "18446744073709551615" in d.fatal
    assert d.dropped["body_size"] == 1
    assert parse_header(huge) is not None  # framing intact: the size is what is refused


def _nan_message(matrix: np.ndarray) -> bytes:
    R, t = matrix[:3, :3], matrix[:3, 3]
    values = [*R[:, 0], *R[:, 1], *R[:, 2], *t]
    return _with_header("TRANSFORM", "ReferenceToTracker", struct.pack(">12f", *values))


# ---- PLUS sequence files ---------------------------------------------------------------------


def test_a_file_in_plus_layout_reads_and_round_trips_exactly(tmp_path):
    frames = read_sequence(PLUS_FILE)
    assert len(frames) == 75
    assert set(frames[0].transforms) == {"ReferenceToTracker", "StylusToTracker"}
    assert frames[0].timestamp_s == pytest.approx(412.3816663212673)
    assert frames[-1].timestamp_s == pytest.approx(417.27304680960833)
    T_ref, status = frames[0].transforms["ReferenceToTracker"]
    assert status == "OK" and T_ref[0, 3] == -42.15 and T_ref[1, 3] == 88.24
    hidden = [k for k, f in enumerate(frames) if f.transforms["StylusToTracker"][1] != "OK"]
    assert hidden == list(range(30, 36))
    assert frames[30].transforms["StylusToTracker"][1] == "INVALID"
    out = write_sequence(tmp_path / "copy.igs.mha", frames, {"SpineNav_SessionEnd_s": "3.5"})
    back = read_sequence(out)
    for a, b in zip(frames, back, strict=True):
        assert a.timestamp_s == b.timestamp_s
        for k in a.transforms:
            assert np.array_equal(a.transforms[k][0], b.transforms[k][0])


def test_broken_plus_files_are_refused(tmp_path):
    from common.errors import InputError

    text = PLUS_FILE.read_text()
    cases = {
        "no end": text.replace("ElementDataFile = LOCAL", ""),
        "backwards": text.replace(
            "Seq_Frame0001_Timestamp = 412.45151231993106", "Seq_Frame0001_Timestamp = 1.0"
        ),
        "bad number": text.replace("-42.15", "sixty", 1),
        "not metaio": "hello\n" + text,
        "no frames": "ObjectType = Image\nElementDataFile = LOCAL\n",
    }
    for name, content in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.igs.mha"
        path.write_text(content)
        with pytest.raises(InputError):
            read_sequence(path)


# ---- the links ---------------------------------------------------------------------------------


def test_viewers_come_and_go_and_one_that_stops_reading_is_dropped():
    import pyigtl

    from workflow.live.igtl_link import BroadcastServer

    server = BroadcastServer("127.0.0.1", 0, max_unsent=256 * 1024)
    try:
        viewers = [pyigtl.OpenIGTLinkClient("127.0.0.1", server.port) for _ in range(3)]
        deadline = time.monotonic() + 5
        while len(server.peers) < 3 and time.monotonic() < deadline:
            server.accept()
            time.sleep(0.01)
        assert len(server.peers) == 3
        server.send(string_message("NavigationStatus", '{"state": "OK"}', 1.0))
        got = [v.wait_for_message("NavigationStatus", timeout=5) for v in viewers]
        assert all(m is not None and json.loads(m.string)["state"] == "OK" for m in got)
        viewers[0].stop()  # one leaves
        deadline = time.monotonic() + 5
        while len(server.peers) > 2 and time.monotonic() < deadline:
            server.discard_incoming()
            time.sleep(0.01)
        assert len(server.peers) == 2 and server.counts["peers gone"] == 1
        stuck = socket.create_connection(("127.0.0.1", server.port))  # connects, never reads
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        server.accept()
        blob = string_message("NavigationStatus", json.dumps({"pad": "x" * 60000}), 2.0)
        for _ in range(200):
            server.send(blob)
            for v in viewers[1:]:
                v.get_latest_messages()
            if server.counts["peers dropped (not reading)"]:
                break
            time.sleep(0.005)
        assert server.counts["peers dropped (not reading)"] == 1
        for v in viewers[1:]:
            v.stop()
        stuck.close()
    finally:
        server.close()


def test_the_tracker_client_backs_off_and_reconnects():
    from workflow.live.igtl_link import BACKOFF_S, TrackerClient

    port = free_port()
    client = TrackerClient("127.0.0.1", port)
    now = time.monotonic()
    assert not client.try_connect(now)  # nothing listens: refused, retried later
    waits = []
    for _ in range(6):
        waits.append(client.next_attempt - now)
        now = client.next_attempt
        assert not client.try_connect(now)
    assert waits[0] == pytest.approx(BACKOFF_S[0], abs=0.05)
    assert waits[-1] == pytest.approx(BACKOFF_S[1], abs=0.05)  # doubling, capped
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", port))
    listener.listen(1)
    assert client.try_connect(client.next_attempt)
    conn, _ = listener.accept()
    conn.sendall(transform_message("ReferenceToTracker", T, 3.0))
    deadline = time.monotonic() + 5
    got = []
    while not got and time.monotonic() < deadline:
        got, up = client.read()
    assert got and got[0][1][0].device_name == "ReferenceToTracker" and up
    hello = conn.recv(4096)  # the client spoke header v2 first (PLUS then answers in v2)
    assert struct.unpack(">H12s", hello[:14]) == (2, b"GET_STATUS\0\0")
    conn.close()
    deadline = time.monotonic() + 5
    while client.connected and time.monotonic() < deadline:
        client.read()
    assert not client.connected and client.counts["disconnections"] == 1
    listener.close()


# ---- live sessions on real sockets ------------------------------------------------------------


@pytest.mark.slow  # end to end: real sockets or processes, seconds of wall clock
def test_a_live_session_against_pyigtls_server_and_client(world, tmp_path):
    """The tracker is pyigtl's own server; a viewer is pyigtl's own client."""
    import pyigtl

    from phantoms.tracker_stream import TrackerStream, World

    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    server = pyigtl.OpenIGTLinkServer(port=0)
    for s, handler in previous.items():  # pyigtl's server installs its own handlers
        signal.signal(s, handler)
    port = server.server_address[1]
    stream = TrackerStream(World.from_folder(world), seed=3)
    stop = threading.Event()

    def feed() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            t = time.monotonic() - t0
            stamp = time.time()
            for tool, pose in stream.frame(6.0 + t).items():  # the tube settled on the plan
                server.send_message(
                    pyigtl.TransformMessage(pose, timestamp=stamp, device_name=f"{tool}ToTracker"),
                    wait=False,
                )
            time.sleep(1 / 30)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    out = tmp_path / "log"
    args = navigate_args(
        world, "--tracker", f"127.0.0.1:{port}", "--serve", "127.0.0.1:0", "--out", str(out)
    )
    # Waited on by what it sends, not by the clock: the session runs until the viewer has
    # seen the tube on the plan for 30 frames (a loaded machine takes seconds to get there).
    try:
        with Navigate(args) as nav, Viewer(nav.wait_started()) as viewer:
            data = viewer.status_when(
                lambda s: s["state"] in ("OK", "OFF_PLAN") and s["frame"] > 30,
                "a status on the plan after 30 frames",
            )
            ras = viewer.message("ReferenceToRAS")
            guide = viewer.message("GuideToReference")
            p = nav.stop()
    finally:
        stop.set()
        feeder.join(DEADLINE_S)
        server.stop()
    assert p.returncode == 0, p.stderr
    assert data["format"] == "navigation-status/1" and data["state"] in ("OK", "OFF_PLAN")
    assert data["tools"]["Reference"]["state"] == "OK"
    reg = json.loads((world / "registration.json").read_text())
    F = np.diag([-1.0, -1.0, 1.0, 1.0])
    np.testing.assert_allclose(ras.matrix, F @ np.linalg.inv(reg["T_moving_fixed"]), atol=1e-3)
    assert guide is not None
    statuses = [json.loads(line) for line in (out / "status.jsonl").read_text().splitlines()]
    assert statuses and all(s["format"] == "navigation-status/1" for s in statuses)
    ok = [s for s in statuses if s["state"] == "OK"]
    assert ok and max(s["entry_offset_mm"] for s in ok) < 1.0  # the tube on the plan
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] > 30 and summary["viewers"]["peers connected"] >= 1


class RawTracker:
    """A tracker server of the test's own that sends what it is given (good or broken)."""

    def __init__(self) -> None:
        self.listener = socket.socket()
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(1)
        self.port = self.listener.getsockname()[1]

    def serve(self, chunks: list[bytes], period: float) -> None:
        conn, _ = self.listener.accept()
        with conn:
            for chunk in chunks:
                conn.sendall(chunk)
                time.sleep(period)
        self.listener.close()


def test_malformed_messages_never_crash_a_session(world, tmp_path):
    from phantoms.tracker_stream import TrackerStream, World

    stream = TrackerStream(World.from_folder(world), seed=5)
    frames = []
    for k in range(90):
        frames.append(
            b"".join(
                transform_message(f"{tool}ToTracker", pose, 100.0 + k / 30)
                for tool, pose in stream.frame(6.0 + k / 30).items()
            )
        )
    bad = {
        10: b"\xde\xad\xbe\xef" * 50,
        20: _with_header("TRANSFORM", "ReferenceToTracker", frames[0][58:106], crc=7),
        30: _with_header("IMAGE", "Video", b"\x01" * 500),
        40: _nan_message(np.full((4, 4), np.nan)),
        50: HEADER.pack(1, b"TRANSFORM", b"StylusToTracker", 1, 0, 2**30, 0),
        60: _with_header("TRANSFORM", "ReferenceToTracker", frames[0][58:100]),
        # Issue 34: 20 bytes under a 20-byte name without a NUL, v3 metadata sizes past the
        # body, a body of 2**64 - 1, a 2.4 MB IMAGE (skipped by its size, not scanned).
        65: _with_header("TRANSFORM", "B" * 20, frames[0][58:78]),
        70: _with_header(
            "TRANSFORM", "StylusToTracker",
            struct.pack(">HHII", 12, 9000, 9000, 0) + frames[0][58:106], version=2,
        ),
        75: HEADER.pack(1, b"TRANSFORM", b"StylusToTracker", 1, 0, 2**64 - 1, 0),
        80: _with_header("IMAGE", "Video", bytes(1024 * 768 * 3 + 72)),
    }  # fmt: skip
    chunks = [bad.get(k, b"") + f for k, f in enumerate(frames)]
    tracker = RawTracker()
    thread = threading.Thread(target=tracker.serve, args=(chunks, 1 / 30), daemon=True)
    thread.start()
    out = tmp_path / "log"
    args = navigate_args(
        world,
        "--tracker", f"127.0.0.1:{tracker.port}",
        "--serve", "127.0.0.1:0",
        "--seconds", "4.5",
        "--out", str(out),
    )  # fmt: skip
    p = run_navigate(args)
    thread.join(10)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    dropped = summary["dropped"]
    assert dropped["crc"] >= 1 and dropped["content"] >= 4 and dropped["body_size"] == 2
    assert dropped["garbage_bytes"] > 0
    assert summary["skipped_by_type"] == {"IMAGE": 2}
    processed = summary["frames"] + summary["ignored"].get("frames superseded", 0)
    assert processed >= 85  # every good frame arrived (one may join a broken burst)
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    states = [e["to"] for e in events if e["event"] == "state"]
    assert states[-1] == "NO_TRACKER"  # the test's tracker closed at the end


@pytest.mark.slow  # end to end: real sockets or processes, seconds of wall clock
def test_a_tracker_that_dies_gives_no_tracker_and_is_reconnected(world, tmp_path):
    out = tmp_path / "log"
    port = free_port()
    args = navigate_args(
        world, "--tracker", f"127.0.0.1:{port}", "--serve", "127.0.0.1:0", "--out", str(out)
    )
    with Navigate(args) as nav, Viewer(nav.wait_started()) as viewer:
        # A status proves the loop ran: its first attempt, with nothing listening, failed.
        viewer.status_when(lambda s: s["state"] == "NO_TRACKER", "a status without a tracker")
        with SimulatedTracker(world, 1.5, port=port):
            pass  # streams 1.5 s from navigate's connection, then the tracker is gone
        gone = viewer.status_when(
            lambda s: s["state"] == "NO_TRACKER" and s["frame"] > 0, "the first tracker gone"
        )
        with SimulatedTracker(world, 1.5, port=port):
            pass
        viewer.status_when(
            lambda s: s["state"] == "NO_TRACKER" and s["frame"] > gone["frame"],
            "the second tracker gone",
        )
        p = nav.stop()
    assert p.returncode == 0, p.stderr
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    links = [(e["connected"], e["time_s"]) for e in events if e["event"] == "connection"]
    assert [c for c, _ in links] == [True, False, True, False]
    states = [e["to"] for e in events if e["event"] == "state"]
    assert states.count("NO_TRACKER") >= 2 and states[0] != "NO_TRACKER"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tracker"]["connections"] == 2 and summary["tracker"]["connect failures"] >= 1


@pytest.mark.slow  # end to end: real sockets or processes, seconds of wall clock
def test_a_navigate_that_does_not_end_shows_where_it_is(world):
    """What a stop that times out reports (``Navigate.stop``): the session's threads' stacks
    (SIGUSR1, faulthandler under SPINE_NAV_DEBUG), so a session that ignores Ctrl-C on a
    loaded machine says where it was."""
    args = navigate_args(world, "--tracker", f"127.0.0.1:{free_port()}", "--serve", "127.0.0.1:0")
    with Navigate(args) as nav:
        nav.wait_started()
        stacks = nav._stacks()
    assert "most recent call first" in stacks and "run_live" in stacks, stacks


@pytest.mark.slow  # end to end: real sockets or processes, seconds of wall clock
def test_record_and_replay_give_the_same_log_and_plus_files_replay(world, tmp_path):
    out, rec = tmp_path / "live", tmp_path / "session.igs.mha"
    # The script's clock starts when navigate has connected (however long it took to start):
    # the tube settles off the plan from 3 s (a correction), the stylus hides from 4 s.
    with SimulatedTracker(world, 8.0, faults=("hide:Stylus:4.0:5.0",)) as sim:
        args = navigate_args(
            world,
            "--robot", str(world / "calibrated_robot.json"),
            "--tracker", f"127.0.0.1:{sim.port}",
            "--serve", "127.0.0.1:0",
            "--seconds", "6.5",
            "--out", str(out),
            "--record", str(rec),
            "--command-out", str(tmp_path / "command.json"),
        )  # fmt: skip
        p = run_navigate(args)
    assert p.returncode == 0, p.stderr
    again = tmp_path / "replay"
    replay = navigate_args(
        world, "--robot", str(world / "calibrated_robot.json"), "--replay", str(rec), "--out",
        str(again),
    )  # fmt: skip
    q = run_navigate(replay)
    assert q.returncode == 0, q.stderr
    for name in ("status.jsonl", "events.jsonl"):
        assert (out / name).read_bytes() == (again / name).read_bytes(), name
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "state" and e["to"] == "STALE" for e in events)
    assert any(e["event"] == "correction" and e["result"] == "commanded" for e in events)
    command = json.loads((tmp_path / "command.json").read_text())
    assert command["format"] == "robot-command/1" and len(command["legs_mm"]) == 6
    # A file in PLUS's own layout replays too; the stylus out of view there is seen as such.
    plus = tmp_path / "plus"
    r = run_navigate(navigate_args(world, "--replay", str(PLUS_FILE), "--out", str(plus)))
    assert r.returncode == 0, r.stderr
    statuses = [json.loads(line) for line in (plus / "status.jsonl").read_text().splitlines()]
    assert sum(s["frame"] > 0 for s in statuses) >= 75
    assert any(s["tools"]["Stylus"]["state"] != "OK" for s in statuses)
    assert statuses[-1]["tools"]["Stylus"]["state"] == "OK"
    assert statuses[-1]["tools"]["RobotMarker"]["state"] == "MISSING"


def test_bad_starts_are_one_line_exit_2_and_write_nothing(world, tmp_path):
    out = tmp_path / "log"
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    busy = taken.getsockname()[1]
    bad_plan = tmp_path / "plan.json"
    plan = json.loads((world / "plan.json").read_text())
    plan["trajectories"][0]["info"]["margins"]["grade"] = "D"
    bad_plan.write_text(json.dumps(plan))
    bad_reg = tmp_path / "reg.json"
    reg = json.loads((world / "registration.json").read_text())
    reg["checks"] = [{"name": "FRE within bound", "passed": False}]
    bad_reg.write_text(json.dumps(reg))
    log = ["--out", str(out)]
    cases = [
        (["--serve", f"127.0.0.1:{busy}", *log], "in use"),
        (["--serve", "0.0.0.0:0", *log], "--allow-remote"),
        (["--replay", str(PLUS_FILE)], "--out"),
        (["--replay", str(PLUS_FILE), *log, "--record", "x.igs.mha"], "--record"),
        (["--command-out", str(tmp_path / "c.json"), *log], "--robot"),
        (["--tracker", "host:port", *log], "HOST:PORT"),
        (["--seconds", "nan", *log], "--seconds"),
    ]
    for extra, words in cases:
        p = run_navigate([*navigate_args(world), *extra])
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and words in lines[0], (extra, p.stderr)
    argv = navigate_args(world, "--serve", "127.0.0.1:0", "--seconds", "1", "--out", str(out))
    for flag, path in (("--plan", bad_plan), ("--registration", bad_reg)):
        args = list(argv)
        args[args.index(flag) + 1] = str(path)
        p = run_navigate(args)
        assert p.returncode == 2 and "refused at start" in p.stderr, p.stderr
    assert not out.exists()
    taken.close()


def test_tracker_sim_command_streams_and_refuses_bad_faults(world, tmp_path):

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "workflow.cli", "tracker-sim", "--world", str(world)]
    p = subprocess.run(
        [*cmd, "--port", "0", "--seconds", "0.5", "--events-out", str(tmp_path / "f.jsonl"),
         "--fault", "garbage:0.1"],
        cwd=root, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert p.returncode == 0 and "streaming" in p.stdout, p.stderr
    assert re.search(r"tracker-sim: done: \d+ frames sent in 0\.\d s\n$", p.stdout), p.stdout
    faults = [json.loads(line) for line in (tmp_path / "f.jsonl").read_text().splitlines()]
    assert faults[0]["fault"] == "garbage" and faults[0]["epoch_s"] > 1e9
    for fault in ("hide:Nobody:1:2", "bump:x:3", "kill", "hide:Stylus:5:2"):
        p = subprocess.run([*cmd, "--fault", fault], cwd=root, capture_output=True, text=True)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, (fault, p.stderr)
    p = subprocess.run([*cmd, "--host", "0.0.0.0"], cwd=root, capture_output=True, text=True)
    assert p.returncode == 2 and "--allow-remote" in p.stderr


def test_a_correction_beyond_the_limits_is_refused_never_commanded(world, tmp_path):
    """The tube 30 deg off the trajectory: the correction would tilt the platform beyond
    +/-20 deg. The solver refuses, the session logs it, nothing is commanded or written."""
    import io

    from navigation.live.guidance import goal_guide_ct
    from navigation.live.watchdog import Frame
    from phantoms.tracker_stream import TrackerStream, World
    from workflow.cli.live import load_scene
    from workflow.live.session import Session

    files = ("plan", "registration", "tool", "pointer", "calibrated_robot")
    scene, robot = load_scene(*(world / f"{name}.json" for name in files))
    w = World.from_folder(world)
    truth = TrackerStream(w, 0).truth(0.0)
    tilted = goal_guide_ct(scene.trajectory, 20.0) @ pose_to_matrix(
        np.array([0.0, 0.0, 0.0, 0.0, np.deg2rad(30.0), 0.0])
    )
    marker = w.T_tracker_ct @ tilted @ np.linalg.inv(w.T_robot_marker_guide)
    events = io.StringIO()
    out = tmp_path / "command.json"
    session = Session(scene, robot, np.zeros(6), io.StringIO(), events, command_out=out)
    for k in range(60):
        readings = {"Reference": truth["Reference"], "Stylus": truth["Stylus"]}
        session.handle(Frame(k / 60, {**readings, "RobotMarker": marker}))
    logged = [json.loads(line) for line in events.getvalue().splitlines()]
    corrections = [e for e in logged if e["event"] == "correction"]
    assert corrections and all(e["result"].startswith("refused") for e in corrections)
    assert "beyond" in corrections[0]["result"] or "limit" in corrections[0]["result"]
    assert session.corrections == 0 and not out.exists()
    assert (session.q_mm == 0).all()  # the legs assumed unchanged


def _off_plan_session(world, tmp_path):
    import io

    from navigation.live.guidance import goal_guide_ct
    from phantoms.tracker_stream import TrackerStream, World
    from workflow.cli.live import load_scene
    from workflow.live.session import Session

    files = ("plan", "registration", "tool", "pointer", "calibrated_robot")
    scene, robot = load_scene(*(world / f"{name}.json" for name in files))
    w = World.from_folder(world)
    truth = TrackerStream(w, 0).truth(0.0)

    def marker(offset_mm: float) -> np.ndarray:
        T_ct_guide = goal_guide_ct(scene.trajectory, scene.standoff_mm) @ pose_to_matrix(
            np.array([offset_mm, 0.0, 0.0, 0.0, 0.0, 0.0])
        )
        return w.T_tracker_ct @ T_ct_guide @ np.linalg.inv(w.T_robot_marker_guide)

    events = io.StringIO()
    session = Session(scene, robot, np.zeros(6), io.StringIO(), events)
    readings = {"Reference": truth["Reference"], "Stylus": truth["Stylus"]}
    return session, events, marker, readings


@pytest.mark.parametrize("reached", [0.0, 0.3, 0.6])
def test_a_robot_that_does_not_reach_is_commanded_the_same_legs_again(world, tmp_path, reached):
    """The tube stays 3 mm off the plan after each command, or comes 30 % / 60 % of the way
    (the robot did not move, or stopped short): every retry (2 s apart) commands the very legs
    of the first, never one computed from legs the robot may not be at (larger each time, or
    overshooting); the log says why."""
    from navigation.live.watchdog import Frame

    session, events, marker, readings = _off_plan_session(world, tmp_path)
    pose = marker(3.0)
    for k in range(int(7.5 * 30)):
        if session.corrections >= 1:
            pose = marker(3.0 * (1.0 - reached))
        session.handle(Frame(k / 30, {**readings, "RobotMarker": pose}))
    logged = [json.loads(line) for line in events.getvalue().splitlines()]
    commanded = [e for e in logged if e["event"] == "correction" and e["result"] == "commanded"]
    assert len(commanded) >= 3
    first = np.array(commanded[0]["legs_mm"])
    for e in commanded[1:]:
        np.testing.assert_allclose(e["legs_mm"], first, atol=1e-9)  # mm
        assert e["robot"].startswith("the tube not on the plan since the last command")
    assert np.abs(first).max() > 0.5  # a real move: 3 mm is corrected


def test_a_robot_that_reached_is_corrected_from_there_when_the_tube_drifts(world, tmp_path):
    """The robot reaches the first command (the tube on the plan: OK), then the tube drifts
    3 mm off again: the next correction starts from the first command's legs (a new one)."""
    from navigation.live.watchdog import Frame

    session, events, marker, readings = _off_plan_session(world, tmp_path)
    pose, reached_at = marker(3.0), None
    for k in range(int(6.0 * 30)):
        t = k / 30
        if session.corrections == 1 and reached_at is None:
            pose, reached_at = marker(0.0), t  # the robot went there
        if reached_at is not None and t > reached_at + 1.0:
            pose = marker(-3.0)  # then the tube drifts the other way
        session.handle(Frame(t, {**readings, "RobotMarker": pose}))
    logged = [json.loads(line) for line in events.getvalue().splitlines()]
    commanded = [e for e in logged if e["event"] == "correction" and e["result"] == "commanded"]
    assert len(commanded) >= 2 and "robot" not in commanded[1]
    first, second = (np.array(e["legs_mm"]) for e in commanded[:2])
    # From the first command's legs the tube must move back by what the first moved it (the
    # drift mirrors the first error): the legs go back to where they started (0), never the
    # first's again (computed from legs 0 instead, it would be the first's opposite).
    assert np.abs(second - first).max() > 0.5
    np.testing.assert_allclose(second, np.zeros(6), atol=0.05)  # mm


def test_messages_group_into_tracker_frames():
    from collections import Counter

    from navigation.formats.igtl import Message
    from workflow.live.session import group_frames

    def m(device, stamp, status="OK", kind="TRANSFORM"):
        return Message(kind, device, stamp, matrix=T, status=status)

    counts = Counter()
    messages = [
        m("ReferenceToTracker", 10.0),
        m("StylusToTracker", 10.000003),  # stamped as packed: the same acquisition
        m("RobotMarkerToTracker", 10.0, status="MISSING"),
        m("ProbeToTracker", 10.0),
        m("NavigationStatus", 10.0, kind="STRING"),
        m("ReferenceToTracker", 10.0),  # the same tool again: the next frame
        m("StylusToTracker", 10.0167),  # a later acquisition
    ]
    frames = group_frames(messages, 2.5, counts)
    assert [f.tracker_s for f in frames] == [10.0, 10.0, 10.0167]
    assert [sorted(f.readings) for f in frames] == [
        ["Reference", "RobotMarker", "Stylus"],
        ["Reference"],
        ["Stylus"],
    ]
    assert frames[0].readings["RobotMarker"] is None and all(f.time_s == 2.5 for f in frames)
    assert frames[0].said == {"RobotMarker": "MISSING"}
    assert counts == Counter({"other devices": 1, "ignored STRING": 1})


def test_tracker_sim_stopped_by_ctrl_c_says_what_it_sent(world):

    cmd = [sys.executable, "-m", "workflow.cli", "tracker-sim", "--world", str(world), "--port"]
    proc = subprocess.Popen([*cmd, "0"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    with proc:
        assert "Ctrl-C stops" in proc.stdout.readline()  # streaming: waited for, not slept
        proc.send_signal(signal.SIGINT)
        rest = proc.stdout.read()
    assert proc.returncode == 0
    assert re.fullmatch(r"tracker-sim: interrupted: \d+ frames sent in \d+\.\d s\n", rest), rest


def test_only_a_new_registration_clears_the_latch_not_a_file_touched_or_resaved(world, tmp_path):
    """The session watches --registration: a file touched, re-saved with other formatting or
    copied unchanged is not a re-registration (a REFERENCE_MOVED latch would clear with the
    array still moved); a changed transform is, once."""
    import argparse
    import os
    import shutil

    from workflow.cli.live import _registration_watch, load_scene

    files = ("plan", "registration", "tool", "pointer")
    scene, _ = load_scene(*(world / f"{name}.json" for name in files))
    path = tmp_path / "registration.json"
    shutil.copy(world / "registration.json", path)
    watch = _registration_watch(argparse.Namespace(registration=str(path)), scene)
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # touched
    assert watch(1.0) is None
    data = json.loads(path.read_text())
    path.write_text(json.dumps(data, indent=1))  # re-saved: other bytes, the same registration
    assert watch(2.0) is None
    data["T_moving_fixed"][0][3] += 1.0  # a new registration: 1 mm
    path.write_text(json.dumps(data))
    change = watch(3.0)
    assert change is not None
    assert change["scene"].T_ref_ct[0, 3] == pytest.approx(scene.T_ref_ct[0, 3] + 1.0)
    path.write_text(json.dumps(data, indent=2))  # the new one re-saved: nothing new
    assert watch(4.0) is None


def test_a_file_that_appears_at_record_during_the_session_is_never_replaced(tmp_path):
    """The recording is put in place after the log, checked again: a PLUS file copied to
    the --record path mid-session stays byte for byte, the recording is kept beside it (no
    temporary left), one line naming --record and both; a folder removed mid-session: one
    line."""
    import argparse
    import shutil

    from test_live_state import SCENE

    from common.errors import InputError
    from navigation.formats.plus import SequenceRecorder, TrackedFrame
    from workflow.cli.live import _close_recording
    from workflow.live.session import Session

    path = tmp_path / "rec.igs.mha"
    session = Session(SCENE)
    session.recorder = SequenceRecorder(path)
    session.recorder.add(TrackedFrame(1.0, {"ReferenceToTracker": (np.eye(4), "OK")}))
    shutil.copy(PLUS_FILE, path)  # someone's file appears there
    args = argparse.Namespace(record=str(path), overwrite=True, out=str(tmp_path / "log"))
    with pytest.raises(InputError) as caught:
        _close_recording(args, session)
    message = str(caught.value)
    assert "--record" in message and "log" in message and "rec-1.igs.mha" in message
    assert path.read_bytes() == PLUS_FILE.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec-1.igs.mha", "rec.igs.mha"]
    assert len(read_sequence(tmp_path / "rec-1.igs.mha")) == 1  # the session's, kept
    folder = tmp_path / "sub"
    folder.mkdir()
    session.recorder = SequenceRecorder(folder / "rec.igs.mha")
    shutil.rmtree(folder)
    args = argparse.Namespace(record=str(folder / "rec.igs.mha"), overwrite=False, out=None)
    with pytest.raises(InputError):
        _close_recording(args, session)


def test_record_at_another_outputs_place_is_refused_at_start(world, tmp_path):
    log = tmp_path / "log"
    cases = [
        ("--record", str(tmp_path / "x.out"), "--command-out", str(tmp_path / "x.out")),
        ("--out", str(log), "--record", str(log / "rec.igs.mha")),
        ("--out", str(log), "--record", str(log)),
    ]
    for extra in cases:
        robot = ("--robot", str(world / "calibrated_robot.json"))
        args = navigate_args(world, *robot, "--tracker", "127.0.0.1:1", "--seconds", "0.2", *extra)
        p = run_navigate(args)
        lines = p.stderr.strip().splitlines()
        assert (p.returncode == 2 and len(lines) == 1 and "--record" in lines[0]) or (
            p.returncode == 2 and "--command-out" in lines[0]
        ), (extra, p.stderr)
        assert not log.exists() and not (tmp_path / "x.out").exists()


@pytest.mark.parametrize(
    ("item", "refused"),
    [("stylus=PointerToTracker", False), ("stylus=Pointer", False), ("reference=DRB", False),
     ("stylus=StylusToReference", True), ("robot-marker=RobotToProbe", True),
     ("stylus=Pointér", True), ("stylus=" + "P" * 21, True), ("stylus=", True)],
)  # fmt: skip
def test_tool_names_must_be_ascii_poses_in_the_trackers_frame(item, refused):
    """PLUS names a pose by its frames: ``StylusToReference`` is the pointer in the
    reference's frame, not the tracker's (taken as one, the pointer is 1 m off)."""
    from common.errors import InputError
    from workflow.cli.live import tool_names

    if refused:
        with pytest.raises(InputError):
            tool_names([item])
    else:
        device = item.partition("=")[2]
        assert device in tool_names([item])


def test_a_new_tracker_connection_is_not_alive_by_the_last_ones_messages():
    """The tracker's liveness restarts with each connection: a silent new one is
    "connected: no message yet", not alive by what the old one sent."""
    from workflow.live.igtl_link import TrackerClient

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    client = TrackerClient("127.0.0.1", listener.getsockname()[1])
    client.last_message_s = 5.0  # the previous connection's last message
    assert client.try_connect(10.0)
    assert client.last_message_s is None
    client.close()
    listener.close()
