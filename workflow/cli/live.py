"""``spine-nav navigate``: a live session over OpenIGTLink, or the replay of a recorded one
(the tracker it connects to: a PLUS Server, or ``spine-nav tracker-sim``, :mod:`.tracker`)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import re
import sys
from pathlib import Path

import numpy as np

from common.errors import InputError, SafetyCheckError, SpineNavError
from workflow.cli.options import integer, number, only_with, parse_numbers
from workflow.cli.registry import add_command

TRACKER_PORT, VIEWER_PORT = 18944, 18945
MAX_VIEWERS = 16


def tool_names(items: list[str] | None) -> dict[str, str]:
    """``--tool-name ROLE=DEVICE`` items: the session's device name to tool map (the roles
    not named keep their ``<Tool>ToTracker`` device)."""
    from workflow.live.session import DEVICE, ROLES

    device_of, named = dict(DEVICE), {}
    for item in items or ():
        role, sep, device = (part.strip() for part in item.partition("="))
        if not sep or role not in ROLES:
            raise InputError(
                "--tool-name", "ROLE=DEVICE", f"a role of {sorted(ROLES)} = a device", repr(item)
            )
        if not device or len(device) > 20 or not (device.isascii() and device.isprintable()):
            raise InputError(
                "--tool-name", role, "an OpenIGTLink device name (1-20 ASCII)", repr(device)
            )
        other = pose_frame(device)
        if other is not None and other != "Tracker":  # PLUS's <Tool>To<Frame>: not our frame
            raise InputError(
                "--tool-name", role, "a pose in the tracker's frame (<Tool>ToTracker)",
                f"{device} (in {other}'s frame)",
            )  # fmt: skip
        if ROLES[role] in named:
            raise InputError(
                "--tool-name", role, "one device per role", f"{named[ROLES[role]]}, {device}"
            )
        named[ROLES[role]] = device_of[ROLES[role]] = device
    tool_of = {device: tool for tool, device in device_of.items()}
    if len(tool_of) < len(device_of):
        raise InputError("--tool-name", "devices", "one device per role", str(device_of))
    return tool_of


def pose_frame(device: str) -> str | None:
    """The frame a PLUS device name says its pose is in (``StylusToReference``:
    ``Reference``), or None for a name that says none."""
    match = re.fullmatch(r"[A-Za-z0-9_]+?To([A-Z][A-Za-z0-9_]*)", device)
    return None if match is None else match.group(1)


class StartRefusedError(SpineNavError):
    """An input of the session fails its checks: refused at start (exit 2)."""


def load_scene(
    plan: str | Path,
    registration: str | Path,
    tool: str | Path,
    pointer: str | Path,
    robot: str | Path | None = None,
    trajectory: str | None = None,
):
    """The session's scene and robot from ``navigate``'s files, every check applied."""
    from navigation.formats.plan import load_plan
    from navigation.formats.registration import read_registration_file
    from navigation.formats.tool import read_pointer_file, read_tool_file
    from navigation.interlocks import check_plan, check_recorded, tube_roll
    from navigation.live.guidance import tube_in_marker
    from navigation.live.watchdog import LiveScene
    from navigation.tolerances import TOL
    from robot.formats import load_robot

    trajectories = load_plan(plan)
    names = [t.name for t in trajectories]
    if trajectory is not None and trajectory not in names:
        raise InputError(str(plan), "trajectory", f"one of {names}", repr(trajectory))
    selected = names.index(trajectory) if trajectory else 0
    T_ref_ct, check_points, checks = read_registration_file(registration)
    T_rmg, tool_checks, roll_from_design = read_tool_file(tool)
    tip, pointer_checks = read_pointer_file(pointer)
    model = load_robot(robot) if robot else None
    try:
        check_recorded(checks + tool_checks + pointer_checks)
        check_plan(trajectories, TOL.margin_mm)
        if model is not None:
            tube_roll(model.marker is not None, roll_from_design, str(tool))
            T_rmg = tube_in_marker(model, T_rmg)
    except SafetyCheckError as exc:
        raise StartRefusedError(f"refused at start: {exc}") from None
    scene = LiveScene(
        T_ref_ct, tuple(trajectories), selected, tip, T_rmg, check_points, TOL.standoff_mm
    )
    return scene, model


def _registration_watch(args: argparse.Namespace, scene):
    """A function of session time: a new, checked registration when the file changed."""
    from navigation.formats.registration import read_registration_file
    from navigation.interlocks import check_recorded
    from navigation.live.watchdog import is_new_registration

    path = Path(args.registration)
    state = {"stamp": _stamp(path), "next": 0.0, "scene": scene}

    def watch(now: float):
        if now < state["next"]:
            return None
        state["next"] = now + 0.5
        stamp = _stamp(path)
        if stamp == state["stamp"]:
            return None
        state["stamp"] = stamp
        try:
            T_ref_ct, points, checks = read_registration_file(path)
            check_recorded(checks)
        except SpineNavError as exc:
            print(f"re-registration not used: {' '.join(str(exc).split())}", file=sys.stderr)
            return None
        if not is_new_registration(state["scene"], T_ref_ct, points):  # re-saved, copied
            return None
        new = dataclasses.replace(state["scene"], T_ref_ct=T_ref_ct, check_points_ref=points)
        state["scene"] = new
        record = {
            "time_s": now,
            "T_ref_ct": T_ref_ct.tolist(),
            "check_points_ref": {k: v.tolist() for k, v in points.items()},
        }
        return {"scene": new, "record": record}

    return watch


def _stamp(path: Path):
    with contextlib.suppress(OSError):
        st = path.stat()
        return (st.st_mtime_ns, st.st_size)
    return None


def cmd_navigate(args: argparse.Namespace) -> int:
    from navigation.formats.plus import read_recording

    replay = args.replay is not None
    _check_options(args, replay)
    tool_of = tool_names(args.tool_name)
    inputs = _check_outputs(args)
    scene, robot = load_scene(
        args.plan, args.registration, args.tool, args.pointer, args.robot, args.trajectory
    )
    q_mm = parse_numbers(args.legs, 6, "--legs") if args.legs else np.zeros(6)
    recording = read_recording(args.replay) if replay else None
    links = None if replay else _links(args)
    try:
        session = _session(args, scene, robot, q_mm, tool_of, inputs, links, recording)
    finally:
        if links is not None:
            links.server.close()
    _report(session, links, args)
    return 0


def _check_options(args: argparse.Namespace, replay: bool) -> None:
    """Options that need another (one line, exit 2, before anything is read)."""
    for option, value in (
        ("--record", args.record),
        ("--tracker", args.tracker),
        ("--serve", args.serve),
        ("--allow-remote", args.allow_remote or None),
        ("--seconds", args.seconds),
        ("--view", args.view or None),
        ("--max-viewers", args.max_viewers),
    ):
        only_with(value, option, "a live session (not --replay)", not replay)
    only_with(args.command_out, "--command-out", "--robot", args.robot is not None)
    only_with(args.legs, "--legs", "--robot", args.robot is not None)
    only_with(
        args.overwrite or None,
        "--overwrite",
        "--out or --record",
        args.out is not None or args.record is not None,
    )
    if replay and args.out is None:
        raise InputError("--out", "options", "the folder for the replay's log", "none")


def _check_outputs(args: argparse.Namespace) -> dict:
    """The outputs checked before the session starts (none replaces what it did not write);
    returns the inputs, which no output may be."""
    from workflow.formats import ROBOT_COMMAND
    from workflow.outputs import (
        PLUS_SEQUENCE,
        check_file_output,
        check_output_folder,
        check_outside,
    )

    inputs = {
        "--plan": args.plan,
        "--registration": args.registration,
        "--tool": args.tool,
        "--pointer": args.pointer,
        "--robot": args.robot,
        "--replay": args.replay,
    }
    if args.out is not None:
        check_output_folder(args.out, "navigate", inputs, args.overwrite)
    outputs = {"--out": args.out, "--record": args.record, "--command-out": args.command_out}
    for option, path in outputs.items():
        if option != "--out" and path is not None and args.out is not None:
            check_outside(path, option, args.out, "--out")
    others = {k: v for k, v in outputs.items() if k != "--record"}
    if args.record is not None:
        # a recording cannot be made again: an earlier one of ours only with --overwrite
        check_file_output(
            args.record, "--record", PLUS_SEQUENCE, inputs, others, replace=args.overwrite
        )
    if args.command_out is not None:
        others = {k: v for k, v in outputs.items() if k != "--command-out"}
        check_file_output(args.command_out, "--command-out", ROBOT_COMMAND, inputs, others)
    return inputs


def _links(args: argparse.Namespace):
    """A live session's tracker client and viewers' server (the addresses checked)."""
    from workflow.live.igtl_link import BroadcastServer, TrackerClient, is_loopback, parse_address
    from workflow.live.loop import LiveLinks

    tracker_host, tracker_port = parse_address(args.tracker or "", TRACKER_PORT, "--tracker")
    serve_host, serve_port = parse_address(
        args.serve or f"127.0.0.1:{VIEWER_PORT}", VIEWER_PORT, "--serve", any_port=True
    )
    if not is_loopback(serve_host) and not args.allow_remote:
        raise InputError("--serve", "address", "a loopback address (or --allow-remote)", serve_host)
    server = BroadcastServer(serve_host, serve_port, max_peers=args.max_viewers or MAX_VIEWERS)
    return LiveLinks(TrackerClient(tracker_host, tracker_port), server)


def _session(args, scene, robot, q_mm, tool_of, inputs, links, recording):
    """The session, live or replayed, with its log, view and summary, then its recording put
    in place (after the log: a recording that cannot be still leaves the log); returns it."""
    from workflow.live.session import Session

    session = Session(scene, robot, q_mm if robot is not None else None)
    session.server = links.server if links is not None else None
    session.tool_of = tool_of
    session.command_out = Path(args.command_out) if args.command_out else None
    try:
        _run_logged(args, session, scene, inputs, links, recording)
    except BaseException:
        if session.recorder is not None:
            session.recorder.discard()
        raise
    _close_recording(args, session)
    return session


def _run_logged(args, session, scene, inputs, links, recording) -> None:
    """The session run with its ``--out`` log (status, events, summary) and ``--view``."""
    from workflow.live.replay import run_replay
    from workflow.live.session import summary, write_summary
    from workflow.outputs import output_folder

    with contextlib.ExitStack() as stack:
        work = None
        if args.out is not None:
            work = stack.enter_context(output_folder(args.out, "navigate", inputs, args.overwrite))
        view = _view(args, scene, stack) if args.view else None
        session.observer = view.submit if view is not None else None
        if work is not None:
            session.status_file = stack.enter_context((work / "status.jsonl").open("w"))
            session.events_file = stack.enter_context((work / "events.jsonl").open("w"))
        if recording is not None:
            end = run_replay(session, *recording)
        else:
            end = _live(args, session, links, scene)
        if work is not None:
            data = summary(session, links, end, _memory())
            if view is not None:
                data["view"] = view.close()  # statuses drawn, and dropped as superseded
            write_summary(work / "summary.json", data)


def _view(args, scene, stack):
    """``--view``: the session in the browser (:mod:`workflow.live.view`), closed with it."""
    from workflow.live.view import LiveView, plan_meshes

    view = LiveView(scene, plan_meshes(args.plan))

    def done() -> None:
        counts = view.close()
        print(f"live view: {counts['drawn']} statuses drawn, {counts['dropped']} superseded")

    stack.callback(done)
    print(f"navigate: live view at {view.url} (127.0.0.1 only)", flush=True)
    return view


def _live(args, session, links, scene) -> float:
    """The live loop with its recording; returns the session's end time."""
    from navigation.formats.plus import SequenceRecorder
    from workflow.live.loop import recording_fields, run_live

    recorder = SequenceRecorder(args.record) if args.record else None
    session.recorder = recorder
    host, port = links.server.host, links.server.port

    def started() -> None:
        print(
            f"navigate: tracker {links.tracker.host}:{links.tracker.port}, viewers on "
            f"{host}:{port} (OpenIGTLink); Ctrl-C stops",
            flush=True,
        )

    end = 0.0
    try:  # a session that fails: _session discards its recording
        end = run_live(session, links, args.seconds, _registration_watch(args, scene), started)
    except KeyboardInterrupt:  # Ctrl-C, SIGTERM, SIGHUP: the session ends cleanly
        end = session.watch.last_data_s or end
    finally:  # the viewers' descriptors back before anything is written (a full table: EMFILE)
        links.server.close()
    if recorder is not None:
        recorder.custom = recording_fields(session, links, end)
    return end


def _close_recording(args, session) -> None:
    """Put the session's recording in place, after its log: checked again (a file that
    appeared at ``--record`` during the session is never replaced). When it cannot be, the
    recording is kept beside it (``rec-1.igs.mha``), or, its folder gone, discarded; said in
    one line (exit 2), the log kept."""
    from workflow.outputs import PLUS_SEQUENCE, check_file_output

    recorder, session.recorder = session.recorder, None
    if recorder is None:
        return
    try:
        check_file_output(args.record, "--record", PLUS_SEQUENCE, replace=args.overwrite)
        recorder.close()
        return
    except SpineNavError as exc:  # something else is there now: the recording beside it
        why, recorder.path = exc.got or str(exc), _free_sibling(Path(args.record))
    except OSError as exc:  # its folder is gone: nowhere to keep it
        why = exc.strerror or type(exc).__name__
    log = f"; the log is in {args.out}" if args.out else ""
    try:
        kept = f"; the recording kept as {recorder.close()}"
    except OSError:
        recorder.discard()
        kept = "; the recording could not be kept"
    raise InputError(str(args.record), "--record", "a place for the recording", why + kept + log)


def _free_sibling(path: Path) -> Path:
    """A name beside ``path`` that nothing holds (``rec.igs.mha`` -> ``rec-1.igs.mha``)."""
    stem, dot, suffix = path.name.partition(".")
    for k in range(1, 1000):
        candidate = path.with_name(f"{stem}-{k}{dot}{suffix}")
        if not (candidate.exists() or candidate.is_symlink()):
            return candidate
    raise InputError(str(path), "--record", "a free name beside it", "none of 999")


def _memory() -> dict:
    import psutil

    info = psutil.Process().memory_info()
    return {"rss": round(info.rss / 2**20, 1)}


def _report(session, links, args) -> None:
    states = ", ".join(f"{k} {v}" for k, v in sorted(session.states.items()))
    print(f"{session.watch.frames} tracker frames; statuses: {states}")
    if links is not None:
        lat = session.latency
        dropped = dict(links.tracker.deframer.dropped)
        p50, p99 = lat.percentile_ms(50), lat.percentile_ms(99)
        timing = "no status sent" if p50 is None else f"p50 {p50} ms, p99 {p99} ms"
        print(f"latency arrival -> status sent: {timing}; dropped {dropped or 'nothing'}")
    if session.corrections:
        print(f"{session.corrections} robot corrections computed")
    written = [p for p in (args.out, args.record, args.command_out) if p]
    if written:
        print("wrote " + ", ".join(map(str, written)))


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``navigate``."""
    nav = add_command(sub, "navigate")
    _navigate_inputs(nav)
    _navigate_outputs(nav)
    nav.set_defaults(handler=cmd_navigate)


def _navigate_inputs(nav: argparse.ArgumentParser) -> None:
    """``navigate``'s files and the tracker."""
    nav.add_argument("--plan", required=True, help="screw-plan/1 JSON")
    nav.add_argument("--registration", required=True, help="registration/1 JSON (ct -> ref)")
    nav.add_argument("--tool", required=True, help="the guide tube's tool-calibration/1")
    nav.add_argument("--pointer", required=True, help="the pointer's tool-calibration/1")
    nav.add_argument("--robot", help="calibrated stewart-robot/1: corrections are computed")
    nav.add_argument("--legs", help="with --robot: the legs now, q1..q6 mm (default 0)")
    nav.add_argument("--trajectory", help="the trajectory the tube is guided to (default: first)")
    nav.add_argument(
        "--tracker", help=f"the tracker server HOST:PORT (PLUS; default 127.0.0.1:{TRACKER_PORT})"
    )
    nav.add_argument(
        "--serve", help=f"serve viewers on HOST:PORT (default 127.0.0.1:{VIEWER_PORT})"
    )
    nav.add_argument(
        "--allow-remote", action="store_true", help="allow --serve on a non-loopback address"
    )


def _navigate_outputs(nav: argparse.ArgumentParser) -> None:
    """``navigate``'s log, recording, viewers, view, replay and duration."""
    nav.add_argument("--out", help="folder for the session's log (status, events, summary)")
    nav.add_argument(
        "--overwrite", action="store_true", help="replace a previous --out log or --record file"
    )
    nav.add_argument("--record", help="record the tracker's frames (PLUS .igs.mha)")
    nav.add_argument(
        "--tool-name",
        action="append",
        metavar="ROLE=DEVICE",
        help="the tracker's device for a role: reference, stylus, robot-marker (e.g. "
        "stylus=PointerToTracker; default <Tool>ToTracker; repeatable)",
    )
    nav.add_argument(
        "--max-viewers",
        type=integer(1, 1000),
        help=f"viewers served at once (default {MAX_VIEWERS}; more are refused)",
    )
    nav.add_argument(
        "--replay", help="run a recorded session instead (PLUS .igs.mha/.igs.nrrd, Slicer .seq.mha)"
    )
    nav.add_argument(
        "--view", action="store_true", help="show the session in the browser (meshcat, 127.0.0.1)"
    )
    nav.add_argument("--command-out", help="with --robot: the latest correction (robot-command/1)")
    nav.add_argument(
        "--seconds",
        type=number(0.0, 1e7, lo_open=True, unit="s"),
        help="stop the live session after this long (default: until Ctrl-C)",
    )
