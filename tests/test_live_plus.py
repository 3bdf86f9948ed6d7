"""Issue 34: ``navigate`` against a tracker that behaves as PLUS Server does (the benchmark's
server, written from the OpenIGTLink protocol, not ``tracker-sim``), viewers that would exhaust
the session, tool names of the lab's choosing and recordings a PLUS user can open."""

from __future__ import annotations

import json
import resource
import select
import socket
import subprocess
import sys
import threading
import time
from collections import Counter

import numpy as np
import pytest
from live_helpers import ROOT, navigate_args, run_navigate

from benchmarks.live_sessions import Viewer
from benchmarks.plus_like_server import PlusLikeServer
from navigation.formats.igtl import Deframer, hello_message, is_identity
from navigation.formats.plus import RECORDER_MARK, TrackedFrame, read_sequence, write_sequence
from workflow.live.session import group_frames

pytestmark = pytest.mark.slow  # real sockets and processes, seconds of wall clock


@pytest.fixture(scope="module")
def world(live_world):
    return live_world


class Serving:
    """A :class:`PlusLikeServer` in a thread for ``seconds`` (stopped on exit)."""

    def __init__(self, world, seconds: float = 30.0, **kwargs) -> None:
        self.server = PlusLikeServer(world, **kwargs)
        self.port = self.server.port
        self.ready = threading.Event()
        self.thread = threading.Thread(
            target=self.server.serve, args=(seconds, self.ready.set), daemon=True
        )

    def __enter__(self) -> PlusLikeServer:
        self.thread.start()
        self.ready.wait(10)
        return self.server

    def __exit__(self, *exc) -> None:
        self.server.stop.set()
        self.thread.join(10)


def _messages(sock: socket.socket, deframer: Deframer, count: int) -> list:
    """At least ``count`` messages from ``sock`` (waiting on the socket, 10 s at most)."""
    got, deadline = [], time.monotonic() + 10
    while len(got) < count and time.monotonic() < deadline:
        if select.select([sock], [], [], 1.0)[0]:
            got += deframer.feed(sock.recv(65536))
    return got


def test_plus_answers_v1_until_spoken_to_in_v2_and_sends_identity_for_an_unseen_tool(world):
    """The server's dialect as read by our parser: v1 headers, identity for the MISSING
    stylus (read as not seen); once the client sends a v2 GET_STATUS, statuses arrive."""
    with Serving(world, missing=[("Stylus", 0.0, 1e9)], video=True) as server:
        sock = socket.create_connection(("127.0.0.1", server.port))
        d = Deframer()
        v1 = _messages(sock, d, 12)
        stylus = [m for m in v1 if m.device_name == "StylusToTracker"]
        assert stylus and all(m.status is None and is_identity(m.matrix) for m in stylus)
        frames = group_frames(v1, 0.0, Counter())
        assert all(f.readings["Stylus"] is None for f in frames)
        assert all(f.said["Stylus"] == "identity matrix, no status" for f in frames)
        assert all(f.readings["Reference"] is not None for f in frames)
        sock.sendall(hello_message(time.time()))
        deadline = time.monotonic() + 10
        v2 = []
        while not any(m.status == "MISSING" for m in v2) and time.monotonic() < deadline:
            v2 += _messages(sock, d, 3)
        assert any(m.status == "MISSING" and m.device_name == "StylusToTracker" for m in v2)
        assert any(m.status == "OK" and m.device_name == "ReferenceToTracker" for m in v2)
        _messages(sock, d, 200)  # long enough for an IMAGE (every 0.5 s)
        sock.close()
    assert d.skipped["IMAGE"] >= 1 and not d.dropped  # the video passed by, nothing dropped


def test_a_session_against_plus_with_video_and_a_tool_reported_missing(world, tmp_path):
    """navigate speaks v2 to PLUS; the stylus reported MISSING from 1.5 s gives STALE naming
    the tracker's word; the video on the same connection is skipped, never garbage; a viewer
    gets a status per frame with its age; the recording is PLUS's layout."""
    out, rec = tmp_path / "log", tmp_path / "session.igs.mha"
    with Serving(world, missing=[("Stylus", 1.5, 1e9)], video=True) as server:
        args = navigate_args(
            world, "--tracker", f"127.0.0.1:{server.port}", "--serve", "127.0.0.1:0",
            "--seconds", "3.5", "--out", str(out), "--record", str(rec),
        )  # fmt: skip
        p = run_navigate(args)
        sent = dict(server.sent)
    assert p.returncode == 0, p.stderr
    assert sent["v2 clients"] == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped_by_type"]["IMAGE"] >= 3 and "garbage_bytes" not in summary["dropped"]
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    stale = [e for e in events if e["event"] == "state" and e["to"] == "STALE"]
    assert stale and "Stylus (tracker: MISSING)" in stale[0]["reason"]
    statuses = [json.loads(x) for x in (out / "status.jsonl").read_text().splitlines()]
    framed = [s for s in statuses if s["tracker_time_s"] is not None]
    assert framed and all(0.0 <= s["frame_age_s"] < 0.5 for s in framed)
    frames = read_sequence(rec)
    stamps = [f.timestamp_s for f in frames]
    assert len(frames) >= summary["frames"] and np.all(np.diff(stamps) > 0)
    assert any(f.transforms["StylusToTracker"][1] == "MISSING" for f in frames)
    text = rec.read_text()
    assert f"{RECORDER_MARK[0]} = {RECORDER_MARK[1]}" in text
    assert "Seq_Frame0001_FrameNumber = 1" in text and "Seq_Frame0001_UnfilteredTimestamp" in text


def test_viewers_beyond_the_limit_and_the_descriptors_cannot_end_the_session(world, tmp_path):
    """100 viewers against a session limited to 64 open files (``ulimit -n 64``): refused with
    a log line, the session runs to its end and writes its log, and a viewer connected before
    the flood receives every status the session logged from its first on (none lost, none
    out of order: the flood takes nothing from it); with --max-viewers above what the
    descriptors allow, EMFILE is met and survived alike."""

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))

    for extra in ((), ("--max-viewers", "500")):
        out = tmp_path / f"log{len(extra)}"
        with Serving(world) as server:
            args = navigate_args(
                world, "--tracker", f"127.0.0.1:{server.port}", "--serve", "127.0.0.1:0",
                "--seconds", "6", "--out", str(out), *extra,
            )  # fmt: skip
            nav = subprocess.Popen(
                [sys.executable, "-m", "workflow.cli", *args], cwd=ROOT, text=True,
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=cap,
            )  # fmt: skip
            port = int(nav.stdout.readline().split(" on ")[1].split(":")[1].split()[0])
            first = Viewer(port)
            first.start()
            socks = [socket.create_connection(("127.0.0.1", port)) for _ in range(100)]
            _, err = nav.communicate(timeout=120)
            first.done.set()
            first.join(5)
            for s in socks:
                s.close()
        assert nav.returncode == 0, err
        summary = json.loads((out / "summary.json").read_text())
        refused = sum(v for k, v in summary["viewers"].items() if "refused" in k)
        assert refused >= 40 and "refused" in err
        logged = [json.loads(x) for x in (out / "status.jsonl").read_text().splitlines()]
        received = [s for _, s in first.statuses]
        assert len(received) > 100  # the first viewer was served all along
        assert received == logged[len(logged) - len(received) :]


def test_tool_names_map_the_labs_devices_and_others_are_named_once(world, tmp_path):
    from phantoms.tracker_stream import TrackerStream, World

    stream = TrackerStream(World.from_folder(world), seed=2)
    names = {
        "Reference": "DRBToTracker",
        "Stylus": "PointerToTracker",
        "RobotMarker": "RobotToTracker",
    }
    frames = [
        TrackedFrame(
            10.0 + k / 30,
            {
                **{names[tool]: (T, "OK") for tool, T in stream.frame(6.0 + k / 30).items()},
                "ProbeToTracker": (np.eye(4), "OK"),
            },
        )
        for k in range(60)
    ]
    rec = write_sequence(tmp_path / "lab.igs.mha", frames)
    out = tmp_path / "log"
    mapped = [
        "--tool-name", "reference=DRBToTracker", "--tool-name", "stylus=PointerToTracker",
        "--tool-name", "robot-marker=RobotToTracker",
    ]  # fmt: skip
    p = run_navigate(navigate_args(world, "--replay", str(rec), "--out", str(out), *mapped))
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["devices_not_used"] == {"ProbeToTracker": 60}
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    assert [e["device"] for e in events if e["event"] == "device not used"] == ["ProbeToTracker"]
    assert (
        summary["statuses_by_state"].get("OK", 0) + summary["statuses_by_state"].get("OFF_PLAN", 0)
        >= 55
    )
    for wrong in (["pointer=X"], ["stylus=A", "stylus=B"]):  # no such role; one role twice
        named = [x for item in wrong for x in ("--tool-name", item)]
        bad = run_navigate(navigate_args(world, "--replay", str(rec), "--out", str(out),
                                         "--overwrite", *named))  # fmt: skip
        lines = bad.stderr.strip().splitlines()
        assert bad.returncode == 2 and len(lines) == 1 and "--tool-name" in lines[0], bad.stderr
    # The robot marker named as a device the recording does not have: its tube never seen,
    # never OK (STALE, named), whatever the tube's real place.
    wrong = run_navigate(navigate_args(world, "--replay", str(rec), "--out", str(out),
                                       "--overwrite", *mapped[:4], "--tool-name",
                                       "robot-marker=NoSuchTool"))  # fmt: skip
    assert wrong.returncode == 0, wrong.stderr
    statuses = [json.loads(x) for x in (out / "status.jsonl").read_text().splitlines()]
    late = [s for s in statuses if s["time_s"] > statuses[0]["time_s"] + 0.6]
    assert late and {s["state"] for s in late} == {"STALE"}
    assert "not seen since the tracker connected: RobotMarker" in late[-1]["reason"]


def test_record_refuses_a_plus_recording_it_did_not_write(world, tmp_path):
    """A PLUS recording (no mark of ours) is refused with and without --overwrite, byte for
    byte untouched; an empty session writes a valid empty recording that it may replace."""
    plus = ROOT / "tests" / "data" / "plus" / "StylusPivot.igs.mha"
    theirs = tmp_path / "theirs.igs.mha"
    theirs.write_bytes(plus.read_bytes())
    out = tmp_path / "log"
    for extra in ((), ("--overwrite",)):
        args = navigate_args(
            world, "--tracker", "127.0.0.1:1", "--serve", "127.0.0.1:0", "--seconds", "0.3",
            "--record", str(theirs), "--out", str(out), *extra,
        )  # fmt: skip
        p = run_navigate(args)
        assert p.returncode == 2 and "--record" in p.stderr, p.stderr
        assert theirs.read_bytes() == plus.read_bytes()
    ours = tmp_path / "empty.mha"  # PLUS's older name: check knows it by its content
    for k, extra in enumerate(((), (), ("--overwrite",))):
        # a recording cannot be made again: even one of ours is replaced only with --overwrite
        args = navigate_args(
            world, "--tracker", "127.0.0.1:1", "--serve", "127.0.0.1:0", "--seconds", "0.5",
            "--record", str(ours), *extra,
        )  # fmt: skip
        before = ours.read_bytes() if ours.exists() else None
        p = run_navigate(args)
        if k == 1:
            lines = p.stderr.strip().splitlines()
            assert p.returncode == 2 and len(lines) == 1 and "--overwrite" in lines[0], p.stderr
            assert ours.read_bytes() == before
            continue
        assert p.returncode == 0, p.stderr
        assert "cannot reach the tracker at 127.0.0.1:1" in p.stderr  # said once
        assert p.stderr.count("cannot reach") == 1
    text = ours.read_text()
    assert "DimSize = 0 0 0" in text and "Seq_Frame" not in text
    assert text.rstrip().endswith("ElementDataFile = LOCAL") and RECORDER_MARK[0] in text
    # valid: check reads it, and a replay of it runs (no frames, no statuses)
    check = subprocess.run(
        [sys.executable, "-m", "workflow.cli", "check", str(ours)], capture_output=True, text=True
    )
    assert check.returncode == 0 and ": ok" in check.stdout, check.stdout + check.stderr
    assert read_sequence(ours) == []
