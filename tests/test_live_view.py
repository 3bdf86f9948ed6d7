"""Issue 34 (8): ``navigate --view``, the live session in the browser (meshcat on 127.0.0.1),
looked at in headless Chromium through its DevTools protocol: the scene's nodes as the page
holds them (the vertebrae, the plan, the pointer and the tube moving, the state's colour)."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from live_helpers import ROOT, SimulatedTracker, navigate_args, wait_until

CHROMIUM = shutil.which("chromium")

LOADED_JS = "typeof viewer !== 'undefined'"
# meshcat's page: a path's transform and visibility are its node's (a group), its geometry and
# material its "<object>" child's.
FIND_JS = """
const find = p => viewer.scene_tree.find(["meshcat", ...p]);
const meshes = p => Object.values(find(p).children).filter(
  c => c.children["<object>"] && c.children["<object>"].object.geometry).length;
"""
SCENE_JS = f"""(() => {{ {FIND_JS}
  return !!find(["review", "live", "tube", "<object>"]).object.material
    && meshes(["review", "spine"]) > 0;
}})()"""
# Sampled every 20 ms for 3 s: the moving nodes' matrices and visibility, the tube's colour;
# then what does not move: the vertebrae, the plan, the text panel.
SAMPLE_JS = f"""new Promise(resolve => {{ {FIND_JS}
  const out = {{samples: []}};
  const start = performance.now();
  const tick = () => {{
    const tube = find(["review", "live", "tube"]).object;
    const pointer = find(["review", "live", "pointer"]).object;
    out.samples.push({{
      t: performance.now() - start,
      tube: Array.from(tube.matrix.elements), tube_visible: tube.visible,
      color: find(["review", "live", "tube", "<object>"]).object.material.color.getHex(),
      pointer: Array.from(pointer.matrix.elements), pointer_visible: pointer.visible,
    }});
    if (performance.now() - start < 3000) {{ setTimeout(tick, 20); return; }}
    out.spine = meshes(["review", "spine"]);
    out.plan = meshes(["review", "plan"]);
    const label = find(["label", "<object>"]).object;
    out.label = !!(label.material && label.material.map);
    resolve(JSON.stringify(out));
  }};
  tick();
}})"""


@pytest.fixture(scope="module")
def world(live_world):
    return live_world


def _evaluate(ws_url: str, expressions: list[str], timeout_s: float = 180.0) -> dict:
    """In the page, over the DevTools protocol (tornado's websocket client: tornado comes
    with meshcat): each of ``expressions`` but the last is evaluated again until it is true
    (the page loading, the scene arriving: a poll of what the page says); the last (a
    promise) gives the result. One connection per evaluation: a connection made on
    about:blank does not follow the page it loads."""
    from tornado import gen
    from tornado.ioloop import IOLoop
    from tornado.websocket import websocket_connect

    async def evaluate(expression: str) -> dict:
        conn = await websocket_connect(ws_url)
        params = {"expression": expression, "awaitPromise": True, "returnByValue": True}
        conn.write_message(json.dumps({"id": 1, "method": "Runtime.evaluate", "params": params}))
        while True:
            reply = json.loads(await conn.read_message())
            if reply.get("id") == 1:  # an error (the page between two loads): not yet
                conn.close()
                return reply.get("result") or {"exceptionDetails": reply.get("error")}

    async def run():
        for condition in expressions[:-1]:
            while not (await evaluate(condition)).get("result", {}).get("value"):
                await gen.sleep(0.05)
        return await evaluate(expressions[-1])

    return IOLoop.current().run_sync(run, timeout=timeout_s)


def _page(url: str, profile: str) -> tuple[subprocess.Popen, str]:
    """Headless Chromium on ``url`` with its DevTools on a free port; the page's socket."""
    import urllib.request

    browser = subprocess.Popen(
        [
            CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
            "--no-first-run", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", f"--user-data-dir={profile}", "--remote-debugging-port=0",
            "--window-size=800,600", url,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    active = Path(profile) / "DevToolsActivePort"  # Chromium writes its port there
    for _ in range(1200):
        if active.exists() and active.read_text().strip():
            break
        time.sleep(0.05)
    port = int(active.read_text().split()[0])
    for _ in range(600):  # the page appears once loaded: wait on its target, not a time
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list") as listing:
            targets = json.loads(listing.read())
        pages = [t for t in targets if t["type"] == "page" and t["url"].startswith(url)]
        if pages:
            return browser, pages[0]["webSocketDebuggerUrl"]
        time.sleep(0.05)
    raise AssertionError("chromium opened no page")


def _feed(session, stop: threading.Event) -> None:
    """A tracker at 60 Hz: the reference still, the pointer and the robot's marker moving."""
    from navigation.live.watchdog import Connection, Frame
    from robot.transforms import pose_to_matrix

    session.handle(Connection(0.0, True))
    k = 0
    while not stop.wait(1 / 60):  # the simulated tracker's own pace
        k += 1
        t = round(k / 60, 6)
        wave = np.sin(k / 20)
        readings = {
            "Reference": pose_to_matrix(np.array([10.0, -20.0, 1400.0, 0.1, 0.2, 0.3])),
            "Stylus": pose_to_matrix(np.array([40.0 + 20 * wave, 0.0, 1350.0, 0.0, 0.4, 0.0])),
            "RobotMarker": pose_to_matrix(np.array([-80.0, 30.0 * wave, 1300.0, 0.2, 0, 0.1])),
        }
        session.handle(Frame(t, readings))


@pytest.mark.slow
@pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"),
    reason="Debian's chromium is not installed (make test-deps installs it as root)",
)
def test_the_live_view_shows_the_session_moving_in_chromium(world):
    """The session's statuses (its Session, fed tracker frames) drawn by the view's thread,
    as the page in Chromium holds them."""
    from workflow.cli.live import load_scene
    from workflow.live.session import Session
    from workflow.live.view import STATE_COLORS, LiveView, plan_meshes

    assert CHROMIUM is not None, "CI must have chromium (Makefile test-deps)"
    files = [world / n for n in ("plan.json", "registration.json", "tool.json", "pointer.json")]
    scene, _ = load_scene(*files)
    view = LiveView(scene, plan_meshes(world / "plan.json"))
    assert view.url.startswith("http://127.0.0.1:")
    session = Session(scene)
    session.observer = view.submit
    stop = threading.Event()
    feeder = threading.Thread(target=_feed, args=(session, stop), daemon=True)
    profile = tempfile.mkdtemp()
    browser = None
    try:
        feeder.start()
        browser, page = _page(view.url, profile)
        reply = _evaluate(page, [LOADED_JS, SCENE_JS, SAMPLE_JS])
    finally:
        stop.set()
        feeder.join(30)
        counts = view.close()
        if browser is not None:
            browser.terminate()
            browser.wait(30)
        shutil.rmtree(profile, ignore_errors=True)
    assert "exceptionDetails" not in reply, reply
    seen = json.loads(reply["result"]["value"])
    samples = seen["samples"]
    planned = json.loads((world / "plan.json").read_text())["trajectories"]
    assert seen["spine"] >= 1 and seen["plan"] == len(planned) and seen["label"]
    changes = sum(a["tube"] != b["tube"] for a, b in itertools.pairwise(samples))
    print(f"view: {changes / 3.0:.1f} tube updates/s in the page; {counts}")
    tubes = {tuple(np.round(s["tube"], 4)) for s in samples if s["tube_visible"]}
    pointers = {tuple(np.round(s["pointer"], 4)) for s in samples if s["pointer_visible"]}
    # They move as the tracker sees them (how often the page gets them is a rate on a shared
    # machine: printed above, not asserted).
    assert len(tubes) >= 2 and len(pointers) >= 2
    # The tube's colour is the state's, one of the states the session was in.
    assert {s["color"] for s in samples} <= {STATE_COLORS[s] for s in session.states}
    assert counts["drawn"] >= 10  # a status not yet drawn at the end is neither
    drawn_or_dropped = counts["drawn"] + counts["dropped"]
    assert drawn_or_dropped <= counts["submitted"] <= drawn_or_dropped + 1


@pytest.mark.slow
def test_navigate_view_counts_what_it_drew(world, tmp_path):
    """``navigate --view``: the view's URL printed, its statuses drawn and superseded in the
    summary and on the last lines; the session's own statuses all there."""
    out = tmp_path / "log"
    with SimulatedTracker(world, 12.0) as sim:
        args = navigate_args(
            world,
            "--tracker", f"127.0.0.1:{sim.port}",
            "--serve", "127.0.0.1:0",
            "--seconds", "6",
            "--out", str(out),
            "--view",
        )  # fmt: skip
        p = subprocess.run(
            [sys.executable, "-m", "workflow.cli", *args],
            cwd=ROOT, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "live view at http://127.0.0.1:" in p.stdout and "statuses drawn" in p.stdout
    summary = json.loads((out / "summary.json").read_text())
    view = summary["view"]
    statuses = (out / "status.jsonl").read_text().splitlines()
    assert view["submitted"] == len(statuses) and view["drawn"] >= 10
    assert view["drawn"] + view["dropped"] <= view["submitted"]


@pytest.mark.slow
def test_a_meshcat_client_receives_every_drawn_update_and_the_rest_are_counted(world):
    """A known number of statuses at 60 Hz (the world's scripted tracker frames) through the
    session with its view: a meshcat client of our own receives one tube update per status
    drawn (waited on: its notifications); the rest are counted as superseded, never queued;
    every status reaches the session's log; never more drawn than the view's own cap. How
    many are drawn per second is the machine's (bench_live_view measures it: >= 10 Hz is the
    target), printed here, not asserted."""
    from benchmarks.bench_live_view import RATE_HZ, SceneClient, feed
    from navigation.live.watchdog import Connection
    from workflow.cli.live import load_scene
    from workflow.live.session import Session
    from workflow.live.view import DRAW_HZ, LiveView

    files = [world / n for n in ("plan.json", "registration.json", "tool.json", "pointer.json")]
    scene, _ = load_scene(*files)
    view = LiveView(scene, [])
    client = SceneClient(view.url)
    client.start()
    assert client.connected.wait(60) and client.error is None, client.error
    session = Session(scene)
    session.handle(Connection(0.0, True))  # before the view: every status it gets shows the tube
    session.observer = view.submit
    count = 360
    try:
        feed(session, world, count)
        wait_until(
            lambda: view.counts["drawn"] + view.counts["dropped"] == view.counts["submitted"],
            "the view's last status drawn",
        )
        drawn = view.counts["drawn"]
        assert client.wait_for(drawn, 120), (len(client.received), drawn, client.error)
    finally:
        counts = view.close()
    client.join(30)
    assert sum(session.states.values()) == count + 1  # every status (and the connection's)
    assert counts["submitted"] == count
    assert len(client.received) == counts["drawn"]  # each drawn status reached the client
    assert counts["drawn"] + counts["dropped"] == counts["submitted"]
    rate = counts["drawn"] * RATE_HZ / count
    print(f"view: {counts}; {len(client.received)} tube updates received, {rate:.1f} per s")
    assert counts["drawn"] >= 2  # the view follows the session (the first and later ones)
    assert counts["drawn"] <= count * DRAW_HZ / RATE_HZ + 2  # never beyond its own cap


def _browser_updates(page_ws: str, url: str, ready, done, timeout_s: float = 300.0) -> int:
    """In Chromium, over DevTools: the page sent to ``url`` with its network watched; calls
    ``ready()`` once the page's meshcat websocket carries frames, then counts the tube's
    ``set_transform`` frames the browser receives (``Network.webSocketFrameReceived``, the
    payload decoded as meshcat's msgpack) until ``done(count)`` is true."""
    import asyncio
    import base64

    import umsgpack
    from tornado.ioloop import IOLoop
    from tornado.websocket import websocket_connect

    from benchmarks.bench_live_view import TUBE_PATH

    async def run() -> int:
        conn = await websocket_connect(page_ws, max_message_size=64 * 2**20)
        conn.write_message(json.dumps({"id": 1, "method": "Network.enable", "params": {}}))
        go = {"id": 2, "method": "Page.navigate", "params": {"url": url}}
        conn.write_message(json.dumps(go))
        count, started = 0, False
        try:
            while not (started and done(count)):
                try:
                    raw = await asyncio.wait_for(conn.read_message(), 0.2)
                except TimeoutError:
                    continue
                assert raw is not None, "the browser closed its DevTools connection"
                event = json.loads(raw)
                if event.get("method") != "Network.webSocketFrameReceived":
                    continue
                if not started:
                    started = True
                    ready()  # the page's websocket is live: the statuses may come
                response = event["params"]["response"]
                if response.get("opcode") != 2:
                    continue
                command = umsgpack.unpackb(base64.b64decode(response["payloadData"]))
                if command.get("path") == TUBE_PATH and command.get("type") == "set_transform":
                    count += 1
        finally:
            conn.close()
        return count

    return IOLoop.current().run_sync(run, timeout=timeout_s)


@pytest.mark.slow
@pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"),
    reason="Debian's chromium is not installed (make test-deps installs it as root)",
)
def test_the_browser_receives_every_drawn_update(world):
    """The same over a real browser: headless Chromium on the view's page receives, on its
    meshcat websocket, one tube update per status the view drew of a known number fed at
    60 Hz (counted from the browser's own network events, waited on, not sampled)."""
    from benchmarks.bench_live_view import RATE_HZ, feed
    from navigation.live.watchdog import Connection
    from workflow.cli.live import load_scene
    from workflow.live.session import Session
    from workflow.live.view import LiveView

    assert CHROMIUM is not None, "CI must have chromium (Makefile test-deps)"
    files = [world / n for n in ("plan.json", "registration.json", "tool.json", "pointer.json")]
    scene, _ = load_scene(*files)
    view = LiveView(scene, [])
    session = Session(scene)
    session.handle(Connection(0.0, True))
    session.observer = view.submit
    count = 240
    fed = threading.Event()

    def ready() -> None:
        threading.Thread(
            target=lambda: (feed(session, world, count), fed.set()), daemon=True
        ).start()

    def done(received: int) -> bool:
        c = view.counts
        return (
            fed.is_set() and c["drawn"] + c["dropped"] == c["submitted"] and received >= c["drawn"]
        )

    profile = tempfile.mkdtemp()
    browser = None
    try:
        browser, page = _page("about:blank", profile)
        received = _browser_updates(page, view.url, ready, done)
    finally:
        counts = view.close()
        if browser is not None:
            browser.terminate()
            browser.wait(30)
        shutil.rmtree(profile, ignore_errors=True)
    rate = counts["drawn"] * RATE_HZ / count
    print(f"browser: {received} tube updates received; {counts}, {rate:.1f} drawn per s")
    assert counts["submitted"] == count and counts["drawn"] + counts["dropped"] == count
    assert received == counts["drawn"] >= 2
