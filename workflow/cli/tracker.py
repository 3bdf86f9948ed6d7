"""``spine-nav tracker-sim``: the simulated world streamed as PLUS Server streams a tracker
(:mod:`workflow.live.tracker_sim`), for ``spine-nav navigate`` (:mod:`.live`) to follow."""

from __future__ import annotations

import argparse
import signal
from pathlib import Path

from common.errors import InputError
from workflow.cli.live import TRACKER_PORT
from workflow.cli.options import integer, number, seed_option
from workflow.cli.registry import add_command


def cmd_tracker_sim(args: argparse.Namespace) -> int:
    from phantoms.tracker_stream import Fault, TrackerStream, World
    from workflow.live.igtl_link import BroadcastServer, is_loopback
    from workflow.live.tracker_sim import serve_stream
    from workflow.outputs import JSON_LINES, check_file_output

    # Ctrl-C stops the stream even when started with SIGINT ignored (a background job, nohup):
    # the default handler, as Python installs it in a foreground process.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if not is_loopback(args.host) and not args.allow_remote:
        raise InputError("--host", "address", "a loopback address (or --allow-remote)", args.host)
    if args.events_out:
        check_file_output(args.events_out, "--events-out", JSON_LINES, {"--world": args.world})
    faults = tuple(Fault.parse(f) for f in args.fault or ())
    world = World.from_folder(args.world, args.trajectory)
    stream = TrackerStream(world, args.seed, faults, args.dropout)
    server = BroadcastServer(args.host, args.port, "--port")

    def started() -> None:
        print(
            f"tracker-sim: streaming {Path(args.world)} at {args.rate:g} Hz on "
            f"{server.host}:{server.port} (OpenIGTLink); Ctrl-C stops",
            flush=True,
        )

    counts = serve_stream(
        stream,
        server,
        args.rate,
        args.seconds,
        faults,
        Path(args.events_out) if args.events_out else None,
        started,
    )
    ended = "interrupted" if counts["interrupted"] else "done"
    print(f"tracker-sim: {ended}: {counts['frames']} frames sent in {counts['seconds']:.1f} s")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``tracker-sim``."""
    sim = add_command(sub, "tracker-sim")
    _tracker_sim_options(sim)
    sim.set_defaults(handler=cmd_tracker_sim)


def _tracker_sim_options(sim: argparse.ArgumentParser) -> None:
    """``tracker-sim``'s world, address, rate and faults."""
    sim.add_argument("--world", required=True, help="a demo output folder (spine-nav demo)")
    sim.add_argument("--host", default="127.0.0.1", help="address to listen on (loopback)")
    sim.add_argument("--allow-remote", action="store_true", help="allow a non-loopback --host")
    sim.add_argument(
        "--port",
        type=integer(0, 65535),
        default=TRACKER_PORT,
        help=f"port (default {TRACKER_PORT}; 0: any free one, printed)",
    )
    sim.add_argument(
        "--rate", type=number(0.0, 1000.0, lo_open=True, unit="Hz"), default=60.0,
        help="frames per second (default 60)",
    )  # fmt: skip
    sim.add_argument(
        "--seconds", type=number(0.0, 1e7, lo_open=True, unit="s"), help="stop after this long"
    )
    seed_option(sim, 0, "the tracker's error model and dropouts")
    sim.add_argument(
        "--fault",
        action="append",
        help="hide:TOOL:START:END, bump:MM:AT, kill:AT, garbage:AT (seconds; repeatable)",
    )
    sim.add_argument(
        "--dropout",
        type=number(0.0, 0.99, unit=""),
        default=0.0,
        help="probability a tool is missing from a frame (default 0)",
    )
    sim.add_argument("--trajectory", help="the trajectory the scripted tube goes to")
    sim.add_argument("--events-out", help="JSON lines: each fault with its wall-clock time")
