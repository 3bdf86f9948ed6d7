"""The demo's short live session: ``tracker-sim`` streaming the demo's own world and
``navigate`` following it over a loopback OpenIGTLink connection, both in threads of the demo's
process; the log goes to ``live/`` and the tube's deviation trace into the report."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

LIVE_SECONDS = 6.0


def live_session(out: Path, trajectory: str, seconds: float = LIVE_SECONDS) -> dict:
    """Run the session on the demo folder ``out``; writes ``out/live/`` (status, events,
    summary, ``trace.png``) and returns the summary."""
    from phantoms.tracker_stream import TrackerStream, World
    from workflow.cli.live import load_scene
    from workflow.live.igtl_link import BroadcastServer, TrackerClient
    from workflow.live.loop import LiveLinks, run_live
    from workflow.live.session import Session, summary, write_summary
    from workflow.live.tracker_sim import serve_stream

    files = ("plan", "registration", "tool", "pointer", "calibrated_robot")
    scene, robot = load_scene(*(out / f"{name}.json" for name in files), trajectory)
    stream = TrackerStream(World.from_folder(out, trajectory), seed=1)
    tracker_server = BroadcastServer("127.0.0.1", 0, "tracker-sim")
    viewers = BroadcastServer("127.0.0.1", 0, "--serve")
    streaming = threading.Event()
    sim = threading.Thread(
        target=serve_stream,
        args=(stream, tracker_server, 60.0, seconds + 1.0),
        kwargs={"started": streaming.set},
        daemon=True,
    )
    sim.start()
    streaming.wait(10)
    folder = out / "live"
    folder.mkdir()
    links = LiveLinks(TrackerClient("127.0.0.1", tracker_server.port), viewers)
    with (folder / "status.jsonl").open("w") as status, (folder / "events.jsonl").open("w") as ev:
        session = Session(scene, robot, np.zeros(6), status, ev, viewers)
        end = run_live(session, links, seconds)
    viewers.close()
    sim.join(10)
    result = summary(session, links, end, {})
    write_summary(folder / "summary.json", result)
    result["trace"] = trace_figure(folder, trajectory)
    return result


def trace_figure(folder: Path, trajectory: str) -> Path:
    """The tube's entry offset and angle against time, with the OFF_PLAN tolerances and the
    corrections computed (``trace.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from navigation.formats.status import read_status_log
    from navigation.tolerances import TOL

    statuses = [s for s in read_status_log(folder / "status.jsonl") if s.get("entry_offset_mm")]
    events = read_status_log(folder / "events.jsonl")
    t = np.array([s["time_s"] for s in statuses])
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 4.6), dpi=110, sharex=True)
    a.plot(t, [s["entry_offset_mm"] for s in statuses], color="tab:blue", lw=1)
    a.axhline(TOL.off_plan_mm, color="tab:red", ls="--", lw=1, label="OFF_PLAN tolerance")
    a.set_ylabel("entry offset, mm")
    b.plot(t, [s["angle_deg"] for s in statuses], color="tab:blue", lw=1)
    b.axhline(TOL.off_plan_deg, color="tab:red", ls="--", lw=1)
    b.set_ylabel("angle, deg")
    b.set_xlabel("session time, s")
    for e in events:
        if e["event"] == "correction" and e.get("result") == "commanded":
            for ax in (a, b):
                ax.axvline(e["time_s"], color="tab:green", lw=1)
    a.plot([], [], color="tab:green", lw=1, label="robot correction computed")
    a.legend(loc="upper right", fontsize=8)
    a.set_title(f"{trajectory}: the guide tube against the plan, live (60 Hz, OpenIGTLink)")
    for ax in (a, b):
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = folder / "trace.png"
    fig.savefig(path)
    plt.close(fig)
    return path
