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

import numpy as np
import pytest
from live_helpers import ROOT, SimulatedTracker, navigate_args, world_folder

CHROMIUM = shutil.which("chromium")

# Sampled in the page every 20 ms for 3 s: the moving nodes' matrices and visibility, the
# tube's colour, the label's texture; the static nodes once.
SAMPLE_JS = """
new Promise(resolve => {
  const find = p => viewer.scene_tree.find(["meshcat", "review", ...p]);
  const out = {samples: [], spine: 0, plan: 0, label: false};
  const start = performance.now();
  const tick = () => {
    const tube = find(["live", "tube"]).object, pointer = find(["live", "pointer"]).object;
    out.samples.push({
      t: performance.now() - start,
      tube: Array.from(tube.matrix.elements), tube_visible: tube.visible,
      color: tube.material ? tube.material.color.getHex() : null,
      pointer: Array.from(pointer.matrix.elements), pointer_visible: pointer.visible,
    });
    if (performance.now() - start < 3000) { setTimeout(tick, 20); return; }
    const spine = find(["spine"]);
    out.spine = Object.keys(spine.children).filter(k => spine.children[k].object.geometry).length;
    out.plan = Object.keys(find(["plan"]).children).length;
    const label = viewer.scene_tree.find(["meshcat", "label"]).object;
    out.label = !!(label && label.material && label.material.map);
    resolve(JSON.stringify(out));
  };
  tick();
})
"""


@pytest.fixture(scope="module")
def world(phantom_dir, tmp_path_factory):
    return world_folder(phantom_dir[0], tmp_path_factory.mktemp("view-world"))


def _evaluate(ws_url: str, expression: str, timeout_s: float = 60.0) -> dict:
    """Evaluate ``expression`` (a promise) in the page over the DevTools protocol (tornado's
    websocket client: tornado comes with meshcat)."""
    from tornado.ioloop import IOLoop
    from tornado.websocket import websocket_connect

    async def run():
        conn = await websocket_connect(ws_url)
        conn.write_message(
            json.dumps(
                {
                    "id": 1,
                    "method": "Runtime.evaluate",
                    "params": {"expression": expression, "awaitPromise": True},
                }
            )
        )
        while True:
            reply = json.loads(await conn.read_message())
            if reply.get("id") == 1:
                conn.close()
                return reply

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
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    port = None
    for line in browser.stderr:  # "DevTools listening on ws://127.0.0.1:PORT/..."
        if "DevTools listening on" in line:
            port = int(line.split("127.0.0.1:")[1].split("/")[0])
            break
    assert port is not None, "chromium did not start its DevTools"
    threading.Thread(target=browser.stderr.read, daemon=True).start()  # keep the pipe drained
    for _ in range(600):  # the page appears once loaded: wait on its target, not a time
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list").read())
        pages = [t for t in targets if t["type"] == "page" and t["url"].startswith(url)]
        if pages:
            return browser, pages[0]["webSocketDebuggerUrl"]
        time.sleep(0.05)
    raise AssertionError("chromium opened no page")


@pytest.mark.slow
@pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"),
    reason="Debian's chromium is not installed (make test-deps installs it as root)",
)
def test_navigate_view_shows_the_session_moving_in_chromium(world, tmp_path):
    from workflow.live_view import STATE_COLORS

    assert CHROMIUM is not None, "CI must have chromium (Makefile test-deps)"
    out = tmp_path / "log"
    with SimulatedTracker(world, 30.0) as sim:
        args = navigate_args(
            world,
            "--tracker", f"127.0.0.1:{sim.port}",
            "--serve", "127.0.0.1:0",
            "--seconds", "14",
            "--out", str(out),
            "--view",
        )  # fmt: skip
        nav = subprocess.Popen(
            [sys.executable, "-m", "workflow.cli", *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        url = None
        for line in nav.stdout:
            if "live view at" in line:
                url = line.split("live view at ")[1].split()[0]
                break
        assert url is not None and url.startswith("http://127.0.0.1:"), nav.stderr.read()
        profile = tempfile.mkdtemp()
        browser, page = _page(url, profile)
        try:
            # The page connects its websocket once loaded: wait until the scene is there.
            ready = "new Promise(r => { const f = () => viewer.scene_tree.find(['meshcat', "
            ready += (
                "'review', 'live', 'tube']).object.material ? r(1) : setTimeout(f, 20); f(); })"
            )
            _evaluate(page, ready)
            reply = _evaluate(page, SAMPLE_JS)
        finally:
            browser.terminate()
            browser.wait(30)
            shutil.rmtree(profile, ignore_errors=True)
        rest, err = nav.communicate(timeout=120)
    assert nav.returncode == 0, err
    seen = json.loads(reply["result"]["result"]["value"])
    samples = seen["samples"]
    planned = json.loads((world / "plan.json").read_text())["trajectories"]
    assert seen["spine"] >= 1 and seen["plan"] == len(planned)
    assert seen["label"]
    tubes = {tuple(np.round(s["tube"], 4)) for s in samples if s["tube_visible"]}
    pointers = {tuple(np.round(s["pointer"], 4)) for s in samples if s["pointer_visible"]}
    assert len(tubes) >= 3 and len(pointers) >= 1  # the tube moves as the tracker sees it
    # The tube's colour is the state's, one of the session's states in that time.
    states = {json.loads(x)["state"] for x in (out / "status.jsonl").read_text().splitlines()}
    colors = {s["color"] for s in samples}
    assert colors <= {STATE_COLORS[s] for s in states}
    summary = json.loads((out / "summary.json").read_text())
    view = summary["view"]
    assert view["drawn"] >= 10  # a status not yet drawn at the end is neither
    assert (
        view["drawn"] + view["dropped"] <= view["submitted"] <= view["drawn"] + view["dropped"] + 1
    )
    assert "statuses drawn" in rest
    # What the page received, for the record (not asserted: a rate on a shared machine):
    changes = sum(a["tube"] != b["tube"] for a, b in itertools.pairwise(samples))
    print(f"view: {changes / 3.0:.1f} tube updates/s in the page; {view}")
