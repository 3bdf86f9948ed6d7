"""``navigate --view``: the live session in the browser (meshcat on 127.0.0.1).

The scene: the vertebrae (the plan's meshes, decimated for display), the plan (each
trajectory from entry to target, the guided one thicker), the pointer and the guide tube
where the tracker sees them, the session's state as the tube's colour and as text (state,
reason, the tube's offset and angle). It is the review's scene code (:mod:`workflow.review.scene`,
:mod:`workflow.review.views`) on the review's loopback server (:mod:`workflow.meshcat_server`).

The loop never waits for the view: :meth:`LiveView.submit` puts the latest status in a
one-slot mailbox (O(1), under a lock held for an assignment) and a thread of its own draws
it, at most :data:`DRAW_HZ` times a second. A status replaced in the mailbox before the thread
took it is counted as dropped (``summary.json``'s ``view``); the view is as current as the
latest status, whatever the tracker's rate. What the view cannot do (the server does not
start, a socket fails) is reported once and ends the view, never the session.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import read_json
from common.geometry import perpendicular_basis
from navigation.formats import SCREW_PLAN
from robot.transforms import invert_transform, make_transform

DRAW_HZ = 30.0  # transforms; the text panel at most TEXT_HZ (a PNG drawn each time)
TEXT_HZ = 5.0
TUBE_MM = 80.0  # the tube drawn back from its tip, as the review draws it
POINTER_MM = 120.0
STATE_COLORS = {
    "OK": 0x2CA02C,
    "OFF_PLAN": 0xF08A24,
    "STALE": 0x9E9E9E,
    "NO_REFERENCE": 0xD62728,
    "NO_TRACKER": 0xD62728,
    "REFERENCE_MOVED": 0x7F0000,
}
LOOK_CT = np.array([0.0, -1.0, 0.0])  # from posterior (LPS +y), cranial up
UP_CT = np.array([0.0, 0.0, 1.0])
MESH_SUFFIXES = (".stl", ".ply", ".obj")


@dataclass(frozen=True)
class ViewFrame:
    """What one status shows (ct frame, mm): the pointer's tip pose and the tube's (None
    when not seen), the state and the text lines."""

    state: str
    lines: tuple[str, ...]
    T_ct_tip: np.ndarray | None
    T_ct_guide: np.ndarray | None
    tip_stylus: np.ndarray | None


def view_frame(status: dict, outputs: dict, T_ct_ref: np.ndarray, tip_stylus) -> ViewFrame:
    """A status and the step's transforms (``StylusTipToReference``, ``GuideToReference``,
    ref frame) as the view draws them, in ct (``T_ct_ref``: the registration's inverse)."""
    poses = {
        key: None if outputs.get(name) is None else T_ct_ref @ outputs[name]
        for key, name in (("tip", "StylusTipToReference"), ("guide", "GuideToReference"))
    }
    numbers = []
    if status.get("entry_offset_mm") is not None:
        numbers.append(f"tube: entry {status['entry_offset_mm']:.1f} mm")
        numbers.append(f"angle {status['angle_deg']:.1f} deg")
    if status.get("pointer_to_entry_mm") is not None:
        numbers.append(f"pointer to entry {status['pointer_to_entry_mm']:.1f} mm")
    lines = [
        f"{status['state']}  {status.get('trajectory', '')}",
        str(status.get("reason") or "")[:70],
        ", ".join(numbers),
    ]
    return ViewFrame(status["state"], tuple(lines), poses["tip"], poses["guide"], tip_stylus)


def plan_meshes(plan: str | Path) -> list[Path]:
    """The vertebra meshes the plan names (its ``mesh`` field): that file, or a phantom's or
    a folder's ``*_outer`` surfaces of the planned levels (the first word of a trajectory's
    name; all of them when none matches, every mesh when it has no ``*_outer``); [] when it
    names none that exist."""
    data = read_json(plan, (SCREW_PLAN,))
    source = str(data.get("mesh") or "")
    if not source:
        return []
    path = Path(source)
    if path.is_file() and path.suffix.lower() in MESH_SUFFIXES:
        return [path]
    if not path.is_dir():
        return []
    found = {}
    for p in sorted(path.iterdir()):
        if p.suffix.lower() in MESH_SUFFIXES:
            found.setdefault(p.name.rsplit(".", 1)[0], p)  # a level's .ply before its .stl
    outer = [p for name, p in sorted(found.items()) if name.endswith("_outer")]
    levels = {str(t.get("name", "")).split(" ")[0] for t in data.get("trajectories", [])}
    planned = [p for p in outer if p.name.split("_")[0] in levels]
    return planned or outer or list(found.values())


class LiveView:
    """The browser view of one session (see the module docstring)."""

    def __init__(self, scene, meshes: list[Path], timeout_s: float = 180.0) -> None:
        from workflow.meshcat_server import start_server

        self.scene = scene
        self._T_ct_ref = (scene.T_ref_ct, invert_transform(scene.T_ref_ct))  # per registration
        self.counts = {"drawn": 0, "dropped": 0, "submitted": 0}
        self.error: str | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._pending: ViewFrame | None = None
        self.server = start_server()
        self.url = self.server.web_url
        self._thread = threading.Thread(
            target=self._run, args=(meshes,), name="live-view", daemon=True
        )
        self._thread.start()
        if not self._ready.wait(timeout_s) or self.error is not None:
            self.close()
            raise InputError("--view", "view", "a meshcat scene", self.error or "timed out")

    def submit(self, status: dict, outputs: dict, scene=None) -> None:
        """The loop's side: the latest status, never waited on (``scene``: the session's now,
        a re-registration followed; default the view's)."""
        scene = self.scene if scene is None else scene
        if self._T_ct_ref[0] is not scene.T_ref_ct:
            self._T_ct_ref = (scene.T_ref_ct, invert_transform(scene.T_ref_ct))
        frame = view_frame(status, outputs, self._T_ct_ref[1], scene.tip_stylus)
        with self._lock:
            if self._pending is not None:
                self.counts["dropped"] += 1
            self._pending = frame
            self.counts["submitted"] += 1
        self._wake.set()

    def close(self) -> dict:
        """Stop the thread and the server (once); the counts (``drawn``, ``dropped``)."""
        if not self._stop.is_set():
            self._stop.set()
            self._wake.set()
            self._thread.join(10)
            self.server.stop()
        return dict(self.counts)

    def _run(self, meshes: list[Path]) -> None:
        from workflow.review.scene import _visualizer

        try:
            with _visualizer(self.server) as vis:
                painter = _Painter(vis, self.scene, meshes)
                self._ready.set()
                self._loop(painter)
        except Exception as exc:  # the view ends; the session goes on, told once
            self.error = f"{type(exc).__name__}: {' '.join(str(exc).split())[:120]}"
            print(f"navigate: live view stopped: {self.error}", file=sys.stderr, flush=True)
            self._ready.set()

    def _loop(self, painter: _Painter) -> None:
        period = 1.0 / DRAW_HZ
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                frame, self._pending = self._pending, None
            if frame is None:
                continue
            start = time.monotonic()
            painter.draw(frame)
            with self._lock:
                self.counts["drawn"] += 1
            # Statuses arriving meanwhile replace each other in the mailbox (counted).
            self._stop.wait(max(0.0, period - (time.monotonic() - start)))


class _Painter:
    """The meshcat scene: built once, then moved (used from the view's thread only)."""

    def __init__(self, vis, scene, meshes: list[Path]) -> None:
        from workflow.review.views import fit_distance_m, set_view

        self.vis = vis
        entries = np.array([t.entry_ct for t in scene.trajectories])
        vis.delete()
        self.distance = fit_distance_m(160.0)
        set_view(vis, entries.mean(axis=0), LOOK_CT, UP_CT, self.distance)
        self.root = vis["review"]
        self._static(scene, meshes)
        self.state = None
        self.text_at = -np.inf
        self.lines: tuple[str, ...] = ()

    def _static(self, scene, meshes: list[Path]) -> None:
        import meshcat.geometry as g

        from workflow.review.scene import BONE, _decimated, draw_cylinder

        for path in meshes:
            v, f = _decimated(path)
            self.root[f"spine/{path.stem}"].set_object(
                g.TriangularMeshGeometry(v, f),
                g.MeshLambertMaterial(color=BONE, opacity=0.6, transparent=True),
            )
        for k, t in enumerate(scene.trajectories):
            guided = k == scene.selected
            draw_cylinder(
                self.root,
                f"plan/{t.name.replace(' ', '_')}",
                t.entry_ct,
                t.target_ct,
                0.5 * t.screw.diameter_mm if guided else 1.0,
                0x1F3A93 if guided else 0x000000,
                1.0 if guided else 0.5,
            )
        # The moving parts, built once along +y (meshcat's cylinder axis) and then moved.
        self.root["live/pointer"].set_object(
            g.Cylinder(POINTER_MM, 1.5), g.MeshLambertMaterial(color=0x555555)
        )
        self.root["live/pointer_tip"].set_object(
            g.Sphere(2.5), g.MeshLambertMaterial(color=0xFFD700)
        )
        self._tube("NO_TRACKER")
        self.visible: dict[str, bool] = {}
        for path in ("live/pointer", "live/pointer_tip", "live/tube"):
            self._show(path, None)  # hidden until the tracker sees them

    def _tube(self, state: str) -> None:
        import meshcat.geometry as g

        self.root["live/tube"].set_object(
            g.Cylinder(TUBE_MM, 4.0),
            g.MeshLambertMaterial(color=STATE_COLORS.get(state, 0x999999)),
        )

    def draw(self, frame: ViewFrame) -> None:
        from workflow.review.views import draw_label

        if frame.state != self.state:
            self._tube(frame.state)  # the colour is the material's: set anew on a change
            self.state = frame.state
        self._place("live/tube", frame.T_ct_guide, TUBE_MM)
        self._place("live/pointer", frame.T_ct_tip, POINTER_MM, frame.tip_stylus)
        tip = None if frame.T_ct_tip is None else make_transform(np.eye(3), frame.T_ct_tip[:3, 3])
        self._show("live/pointer_tip", tip)
        now = time.monotonic()
        if frame.lines != self.lines and now - self.text_at >= 1.0 / TEXT_HZ:
            draw_label(self.vis, "label", [line for line in frame.lines if line], self.distance)
            self.lines, self.text_at = frame.lines, now

    def _place(self, path: str, T_ct: np.ndarray | None, length: float, tip=None) -> None:
        """A cylinder of ``length`` ending at the pose's origin, back along its axis: the
        tube's z, or the pointer's shaft (from the tip toward its marker)."""
        if T_ct is None:
            self._show(path, None)
            return
        end = T_ct[:3, 3]
        if tip is not None and np.linalg.norm(tip) > 0:
            back = -(T_ct[:3, :3] @ np.asarray(tip, float))
        else:
            back = -T_ct[:3, 2]
        y = back / np.linalg.norm(back)
        u, v = perpendicular_basis(y)
        self._show(path, make_transform(np.column_stack([v, y, u]), end + 0.5 * length * y))

    def _show(self, path: str, T: np.ndarray | None) -> None:
        node = self.root[path]
        if T is not None:
            node.set_transform(T)
        if self.visible.get(path) != (T is not None):  # sent on a change only
            node.set_property("visible", T is not None)
            self.visible[path] = T is not None
