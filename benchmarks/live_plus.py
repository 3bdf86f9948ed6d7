"""Issue 34's live figures: ``spine-nav navigate`` against the PLUS-like server
(:mod:`benchmarks.plus_like_server`), with and without its video: latency to a viewer, the
watchdog's delays, many viewers under a descriptor limit, the check point's drift with
nothing wrong; their tables (:func:`run_plus`, ``python -m benchmarks.bench_live --plus``)."""

from __future__ import annotations

import contextlib
import json
import socket
import time
from pathlib import Path

import numpy as np

from benchmarks.common import print_table
from benchmarks.live_sessions import (
    Viewer,
    navigate,
    navigate_args,
    plus_server,
    port_of,
    spine_nav,
)


def _frame_latencies(statuses: list[tuple[float, dict]]) -> tuple[list[float], float]:
    """Per frame status: receipt minus the tracker's stamp (the PLUS-like server's send time,
    so transit and the server's own packing are included); and the largest gap (s)."""
    lat, seen = [], set()
    for received, s in statuses:
        stamp = s.get("tracker_time_s")
        if stamp is not None and stamp not in seen:
            seen.add(stamp)
            lat.append(received - stamp)
    times = [r for r, _ in statuses]
    gap = max(np.diff(times)) if len(times) > 1 else float("nan")
    return lat, float(gap)


def plus_latency(w: Path, folder: Path, video: bool, seconds: float = 20.0) -> dict:
    server, port = plus_server(w, "--seconds", "1000", *(["--video"] if video else []))
    out = folder / f"plus-latency-{int(video)}"
    nav = navigate(w, port, seconds, out)
    viewer = Viewer(port_of(nav))
    viewer.start()
    nav.wait()
    viewer.done.set()
    viewer.join(10)
    early = server.poll()  # the server must outlive the session
    server.kill()
    _, err = server.communicate()
    if early is not None:
        raise RuntimeError(f"the PLUS-like server ended early ({early}): {err[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    settled = [(r, s) for r, s in viewer.statuses if s["time_s"] >= 2.0]  # after start-up
    lat, gap = _frame_latencies(settled)
    ms = np.array(lat) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)) if lat else None,
        "p99_ms": float(np.percentile(ms, 99)) if lat else None,
        "frames": len(lat),
        "gap_ms": gap * 1e3,
        "superseded": summary["ignored"].get("frames superseded", 0),
        "skipped": summary["skipped_by_type"],
        "states": summary["statuses_by_state"],
        "nav_latency": summary["latency_ms"],
    }


def _state_times(out: Path) -> tuple[list[tuple[float, str]], dict]:
    summary = json.loads((out / "summary.json").read_text())
    start = summary["started_epoch_s"]
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    changes = [(start + e["time_s"], e["to"]) for e in events if e["event"] == "state"]
    return changes, summary


def _delays(changes, faults: list[float], state: str | tuple) -> list[float]:
    """From each fault (epoch s) to the first change to ``state`` (or one of them) after it."""
    states = (state,) if isinstance(state, str) else state
    out = []
    for f in faults:
        before = [s for t, s in changes if t < f - 0.05]
        if not before or before[-1] not in ("OK", "OFF_PLAN"):
            continue  # not recovered from the previous fault: not a measurement of this one
        later = [t - f for t, s in changes if s in states and t >= f - 0.05]
        if later:
            out.append(min(later))
    return out


def _dog_tools(w: Path, folder: Path, repeats: int) -> list[tuple]:
    """The pointer hidden (not sent) and reported MISSING, ``repeats`` times each, in one
    session: the delays to STALE."""
    hide = [f"Stylus:{2 + 4 * k}:{3 + 4 * k}" for k in range(repeats)]
    missing = [f"Stylus:{4 + 4 * k}:{5 + 4 * k}" for k in range(repeats)]
    span = 4 * repeats + 3
    args = [x for h in hide for x in ("--hide", h)] + [x for m in missing for x in ("--missing", m)]
    server, port = plus_server(w, "--seconds", "1000", *args)
    out = folder / "plus-dog-tools"
    nav = navigate(w, port, span, out)
    nav.wait()
    t0 = json.loads(server.stdout.readline())["first_client_epoch"]
    server.kill()
    server.wait()
    changes, _ = _state_times(out)
    # The pointer's last pose is from the last frame before the fault: STALE 0.5 s after it.
    hidden = _delays(changes, [t0 + 2 + 4 * k for k in range(repeats)], "STALE")
    reported = _delays(changes, [t0 + 4 + 4 * k for k in range(repeats)], "STALE")
    return [
        ("pointer hidden (not sent)", "STALE", hidden, "<= 0.6 s"),
        ("pointer reported MISSING", "STALE", reported, "<= 0.6 s"),
    ]


def _dog_hang(w: Path, folder: Path, repeats: int) -> list[tuple]:
    """The tracker hung with its socket open (SIGSTOP for 3 s), ``repeats`` times: the delays
    to the first state not OK and to NO_TRACKER."""
    import signal

    server, port = plus_server(w, "--seconds", "1000")
    out = folder / "plus-dog-hang"
    nav = navigate(w, port, 6 * repeats + 10, out)
    port_of(nav)  # its loop runs
    stops = []
    time.sleep(3.0)
    for _ in range(repeats):
        stops.append(time.time())
        server.send_signal(signal.SIGSTOP)
        time.sleep(3.0)
        server.send_signal(signal.SIGCONT)
        time.sleep(3.0)
    nav.wait()
    server.kill()
    server.wait()
    changes, _ = _state_times(out)
    hung = _delays(changes, stops, "NO_TRACKER")
    first = _delays(changes, stops, ("NO_REFERENCE", "STALE", "NO_TRACKER"))
    return [
        ("tracker hung, socket open (SIGSTOP)", "not OK", first, "tools stale: 0.5 s"),
        ("tracker hung, socket open (SIGSTOP)", "NO_TRACKER", hung, "live_no_data_s 2 s"),
    ]


def _dog_kill(w: Path, folder: Path, repeats: int) -> list[tuple]:
    """The tracker killed and restarted on its port, ``repeats`` times: the delays to
    NO_TRACKER."""
    import signal

    out = folder / "plus-dog-kill"
    server, port = plus_server(w, "--seconds", "1000")
    nav = navigate(w, port, 1000, out)
    port_of(nav)
    kills = []
    time.sleep(3.0)
    for _ in range(repeats):
        kills.append(time.time())
        server.kill()
        server.wait()
        time.sleep(1.0)
        server, _ = plus_server(w, "--seconds", "1000", "--port", str(port))  # listening
        time.sleep(3.0)  # navigate's back-off is at most 2 s
    nav.send_signal(signal.SIGTERM)  # the session ends cleanly (its log written)
    nav.wait()
    server.kill()
    server.wait()
    changes, _ = _state_times(out)
    killed = _delays(changes, kills, "NO_TRACKER")
    return [("tracker killed", "NO_TRACKER", killed, "connection lost")]


def plus_watchdog(w: Path, folder: Path, repeats: int = 20) -> list[tuple]:
    """The watchdog against the PLUS-like server, ``repeats`` times per fault: the pointer
    hidden (not sent) and reported MISSING (one session), the tracker hung with its socket
    open (SIGSTOP, 3 s) and killed (restarted on its port each time)."""
    return (
        _dog_tools(w, folder, repeats)
        + _dog_hang(w, folder, repeats)
        + _dog_kill(w, folder, repeats)
    )


def many_viewers(w: Path, folder: Path, viewers: int = 200, limit: int = 128) -> dict:
    """``viewers`` connections to a session whose process may open ``limit`` files: the
    session goes on, and a viewer connected before the flood keeps its status rate."""
    import resource

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (limit, limit))

    server, port = plus_server(w, "--seconds", "1000")
    result = {}
    for max_viewers in (None, 1000):  # the default (16) and one the descriptors run out first
        out = folder / f"viewers-{max_viewers}"
        extra = () if max_viewers is None else ("--max-viewers", str(max_viewers))
        nav = spine_nav(*navigate_args(w, port, 12.0, out), *extra, preexec_fn=cap)
        first = Viewer(port_of(nav))
        first.start()
        time.sleep(3.0)
        flood_at = time.time()
        socks = []
        for _ in range(viewers):
            with contextlib.suppress(OSError):
                socks.append(socket.create_connection(("127.0.0.1", first.sock.getpeername()[1])))
        code = nav.wait()
        first.done.set()
        first.join(5)
        for s in socks:
            s.close()
        before = [r for r, _ in first.statuses if flood_at - 3 <= r < flood_at]
        after = [r for r, _ in first.statuses if flood_at <= r < flood_at + 3]
        summary = json.loads((out / "summary.json").read_text())
        result[max_viewers or 16] = {
            "exit": code,
            "rate_before": len(before) / 3.0,
            "rate_after": len(after) / 3.0,
            "viewers": summary["viewers"],
        }
    server.kill()
    server.wait()
    return result


def check_drift(w: Path, seeds: int = 20, seconds: float = 24.0, only=None) -> dict:
    """The check point's shift with nothing wrong (no fault): every touch of the scripted
    pointer over ``seconds`` at 60 Hz, for ``seeds`` tracker set-ups, through the pure step (no
    sockets); then with one source removed at a time: the tracker's jitter, its systematic
    field, the pointer's calibration (the true tip), the registration's check point (where the
    bone point truly is in the reference array's frame). ``only``: the variants to run (their
    labels' first words, e.g. ``("everything", "with the check point's")``), default all."""
    import dataclasses

    from navigation.live.watchdog import Frame, Watch, step
    from phantoms.tool_sim import POINTER_TIP_MM
    from phantoms.tracker_stream import TrackerStream, World
    from robot.transforms import invert_transform, transform_points
    from workflow.cli.live import load_scene

    scene, _ = load_scene(*(w / f"{n}.json" for n in ("plan", "registration", "tool", "pointer")))
    world = World.from_folder(w)
    cps = json.loads((w / "registration.json").read_text())["check_points"]
    true_cp = {
        c["name"]: transform_points(invert_transform(world.T_ct_ref), np.array([c["ct_mm"]]))[0]
        for c in cps
    }
    variants = {
        "everything (tracker field + jitter, calibrated tip, registered check point)": (1, 1, 0, 0),
        "without the jitter": (0, 1, 0, 0),
        "without the systematic field": (1, 0, 0, 0),
        "with the pointer's true tip": (1, 1, 1, 0),
        "with the check point's true position": (1, 1, 0, 1),
        "with neither tracker error": (0, 0, 0, 0),
    }
    out = {}
    for label, (jitter, field, true_tip, exact_cp) in variants.items():
        if only is not None and not any(label.startswith(o) for o in only):
            continue
        used = dataclasses.replace(
            scene,
            tip_stylus=np.asarray(POINTER_TIP_MM, float) if true_tip else scene.tip_stylus,
            check_points_ref=true_cp if exact_cp else scene.check_points_ref,
        )
        shifts = []
        for seed in range(seeds):
            stream = TrackerStream(world, seed)
            m = stream.tracker
            stream.tracker = dataclasses.replace(
                m, jitter_mm=m.jitter_mm * jitter, amplitudes=m.amplitudes * field
            )
            watch = Watch(connected=True)
            for k in range(int(seconds * 60)):
                result = step(watch, used, Frame(k / 60, stream.frame(k / 60)))
                watch = result.watch
                shifts += [e["shift_mm"] for e in result.events if e["event"] == "reference check"]
        out[label] = {
            "touches": len(shifts),
            "median_mm": float(np.median(shifts)) if shifts else None,
            "max_mm": float(np.max(shifts)) if shifts else None,
        }
    return out


def _spread(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{np.median(values):.3f} / {np.max(values):.3f} s ({len(values)})"


def run_plus(w: Path, folder: Path, repeats: int = 20) -> dict:
    """Issue 34's figures: against the PLUS-like server, with and without its video."""
    latency = {video: plus_latency(w, folder, video) for video in (False, True)}
    rows = []
    for video, r in latency.items():
        rows.append(
            (
                "with 2 Hz 1024x768 RGB video" if video else "tools only",
                f"{r['p50_ms']:.2f} / {r['p99_ms']:.2f} ms",
                f"largest status gap {r['gap_ms']:.1f} ms; {r['superseded']} superseded; "
                f"{r['frames']} frames; skipped {r['skipped'] or 'nothing'}",
                "p99 <= 5 ms",
            )
        )
    print_table(
        "Live vs a PLUS-like server (60 Hz, 3 tools): tracker send -> viewer receipt, p50 / p99",
        rows,
    )
    dog = plus_watchdog(w, folder, repeats)
    print_table(
        f"Live: the watchdog vs the PLUS-like server, {repeats} repeats (median / max)",
        [(fault, state, _spread(t), note) for fault, state, t, note in dog],
    )
    flood = many_viewers(w, folder)
    print_table(
        "Live: 200 viewers against navigate under ulimit -n 128",
        [
            (
                f"--max-viewers {k}",
                f"exit {v['exit']}",
                f"statuses/s before {v['rate_before']:.0f}, during {v['rate_after']:.0f}",
                ", ".join(f"{a} {b}" for a, b in sorted(v["viewers"].items())),
            )
            for k, v in flood.items()
        ],
    )
    drift = check_drift(w)
    print_table(
        "Live: the check point's shift with nothing wrong (20 tracker set-ups, every touch)",
        [
            (
                k,
                f"median {v['median_mm']:.3f} mm, max {v['max_mm']:.3f} mm",
                f"{v['touches']} touches",
                "",
            )
            for k, v in drift.items()
        ],
    )
    return {"latency": latency, "watchdog": dog, "viewers": flood, "drift": drift}
