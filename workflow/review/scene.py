"""The meshcat 3D review: vertebrae, planned and achieved screws, pedicles, markers, robot.

Scenes are built from a ``review-data/1`` file (written by the demo): the phantom folder, the
planned trajectories, each achieved screw with its grade, and the robot's commanded legs and
base placement per screw. ``--html`` writes meshcat's self-contained static HTML (no server
needed to open it); ``--serve`` keeps the live viewer running on 127.0.0.1 until Ctrl-C.
"""

from __future__ import annotations

import contextlib
import io
import signal
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from common.errors import InputError
from common.files import write_text
from common.geometry import perpendicular_basis
from phantoms.formats import read_marker_geometry, read_truth
from robot.transforms import make_transform, transform_points
from workflow.review.views import VIEWS, cut_open, draw_label, fit_distance_m, screw_view, set_view

GRADE_COLORS = {"A": 0x2CA02C, "B": 0xE6C229, "C": 0xF08A24, "D": 0xD62728, "E": 0x7F0000}
BONE = 0xE8DCC0
DISPLAY_TRIANGLES = 12000


def _decimated(path: Path) -> tuple[np.ndarray, np.ndarray]:
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) > DISPLAY_TRIANGLES:
        mesh = mesh.simplify_quadric_decimation(DISPLAY_TRIANGLES)
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.triangles, dtype=np.uint32)


def _cylinder_pose(start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, float]:
    """meshcat cylinders run along their local y axis, centred: the transform and the height."""
    axis = end - start
    height = float(np.linalg.norm(axis))
    y = axis / height
    u, v = perpendicular_basis(y)  # (u, v, y) right-handed, so (v, y, u) is too
    return make_transform(np.column_stack([v, y, u]), 0.5 * (start + end)), height


def draw_cylinder(vis, path: str, start, end, radius: float, color: int, opacity: float = 1.0):
    import meshcat.geometry as g

    T, h = _cylinder_pose(np.asarray(start, float), np.asarray(end, float))
    vis[path].set_object(
        g.Cylinder(h, radius),
        g.MeshLambertMaterial(color=color, opacity=opacity, transparent=opacity < 1.0),
    )
    vis[path].set_transform(T)


def draw_robot(
    vis, path: str, robot, legs: np.ndarray, T_ct_base: np.ndarray, opacity: float = 1.0
) -> None:
    """Base plate, six legs, platform and guide tube at commanded legs, in ct (``opacity`` < 1:
    seen through, as context that must not hide the spine)."""
    import meshcat.geometry as g

    from robot.fk import forward_kinematics
    from robot.kinematics import home_pose

    fk = forward_kinematics(robot, np.asarray(legs, float), seed="home")
    T_base_platform = home_pose(robot.params) @ fk.T_home_platform[0]
    T_ct_platform = T_ct_base @ T_base_platform
    b = transform_points(T_ct_base, robot.params.base_joints)
    p = transform_points(T_ct_platform, robot.params.platform_joints)
    normal = T_ct_base[:3, 2]
    see = {"opacity": opacity}
    draw_cylinder(vis, f"{path}/base", b.mean(0) - 4 * normal, b.mean(0), 112.0, 0x555555, **see)
    for i in range(6):
        draw_cylinder(vis, f"{path}/leg{i + 1}", b[i], p[i], 4.0, 0x1F77B4, **see)
        vis[f"{path}/joint_b{i + 1}"].set_object(
            g.Sphere(6.0),
            g.MeshLambertMaterial(color=0x333333, opacity=opacity, transparent=opacity < 1.0),
        )
        vis[f"{path}/joint_b{i + 1}"].set_transform(make_transform(np.eye(3), b[i]))
    pn = T_ct_platform[:3, 2]
    draw_cylinder(
        vis, f"{path}/platform", p.mean(0) - 3 * pn, p.mean(0) + 3 * pn, 68.0, 0x888888, **see
    )
    T_ct_guide = T_ct_platform @ robot.guide.T_platform_guide()
    tip, axis = T_ct_guide[:3, 3], T_ct_guide[:3, 2]
    draw_cylinder(
        vis,
        f"{path}/guide_tube",
        tip - 80.0 * axis,
        tip,
        0.5 * robot.guide.diameter_mm + 2.0,
        0x9467BD,
        opacity,
    )


OVERVIEW_LOOK_CT = np.array([-0.45, -0.85, -0.3])  # from posterior, left and a little cranial
ROBOT_OVERVIEW_OPACITY = 0.12


def _level_axes(truth: dict, level: str) -> np.ndarray:
    """Rows: the level's left, posterior and superior axes in ct."""
    lvl = next(x for x in truth["levels"] if x["level"] == level)
    return np.array(lvl["T_ct_level"], float)[:3, :3].T


def _label_lines(s: dict, view: str) -> list[str]:
    margin = s.get("margin_mm")
    tip = s.get("tip_error_mm")
    return [
        f"{s['name']}: grade {s['grade']}"
        + (f", margin {margin:.2f} mm" if margin is not None else ""),
        f"{s['diameter_mm']:.1f} x {s['length_mm']:.0f} mm"
        + (f", tip {tip:.2f} mm from the plan" if tip is not None else ""),
        "down the screw axis, bone cut across it"
        if view == "axis"
        else "axial section through the screw, from above",
    ]


def build_scene(
    vis,
    data: dict,
    screw: str | None = None,
    show_bone: bool = True,
    view: str | None = None,
    show_robot: bool = True,
) -> None:
    """Fill a meshcat visualizer.

    Without ``screw``: the whole spine (``view`` "overview"), the camera framing the
    vertebrae from posterior-left, the robot at the first screw as context (``show_robot``).
    With ``screw``: that screw's vertebra cut open through the screw, ``view`` "axis" (looking
    down the screw, the default) or "side" (the axial section from above), the grade and
    margin in the view. ``show_bone=False`` leaves the vertebrae out (for comparison).
    """
    folder = Path(data["phantom_folder"])
    truth = read_truth(folder / "truth.json")
    screws, levels, view = _selected(data, screw, view)
    vis.delete()
    cut = _frame_view(vis, truth, screws, levels, view)
    vis = vis["review"]
    _draw_bones(vis, folder, truth, levels, cut, show_bone)
    _draw_screws(vis, screws)
    if cut is not None:
        return
    _draw_markers(vis, folder, truth)
    shown = screws[0] if screws else None
    if show_robot and shown is not None and "legs_mm" in shown:
        from robot.formats import load_robot

        robot = load_robot(data["robot"])
        # In the overview the robot is context seen through: wherever the holding arm put it,
        # it stands between the posterior camera and the spine.
        draw_robot(
            vis,
            "robot",
            robot,
            np.array(shown["legs_mm"]),
            np.array(shown["T_ct_base"]),
            ROBOT_OVERVIEW_OPACITY if screw is None else 1.0,
        )


def _selected(data: dict, screw: str | None, view: str | None) -> tuple[list, list, str]:
    """The screws and levels a view shows, and the view (checked against ``screw``)."""
    screws = data["screws"]
    view = view or ("axis" if screw else "overview")
    if view not in VIEWS:
        raise InputError("--view", "view", f"one of {', '.join(VIEWS)}", repr(view))
    if (view == "overview") != (screw is None):
        raise InputError("--view", "view", "axis or side with --screw, overview without", view)
    if screw is not None:
        names = [s["name"] for s in screws]
        if screw not in names:
            raise InputError("--screw", "screw", f"one of {names}", repr(screw))
        screws = [s for s in screws if s["name"] == screw]
    levels = sorted({s["name"].split()[0] for s in screws}) if screw else data["levels"]
    return screws, levels, view


def _frame_view(vis, truth: dict, screws: list, levels: list, view: str):
    """The camera and the label: the overview framing the levels' centres, or one screw's
    view; returns the cut plane (origin, normal) of a screw's view, None for the overview."""
    if view == "overview":
        lvls = [x for x in truth["levels"] if x["level"] in levels]
        centres = np.array([np.array(x["T_ct_level"])[:3, 3] for x in lvls])
        extent = max(float(np.ptp(centres, axis=0).max()) / 1.33, 0.0) + 70.0
        distance = fit_distance_m(extent)
        set_view(vis, centres.mean(axis=0), OVERVIEW_LOOK_CT, [0.0, 1.0, 0.0], distance)
        grades = [s["grade"] for s in screws]
        draw_label(
            vis,
            "label",
            [
                f"{len(screws)} screws: grade A {grades.count('A')} of {len(grades)}",
                "green A, yellow B, orange C, red D-E; black: the plan",
            ],
            distance,
        )
        return None
    s = screws[0]
    entry, axis = np.array(s["entry_mm"]), np.array(s["axis"])
    look, up, centre, origin, normal = screw_view(
        view, entry, axis, s["length_mm"], _level_axes(truth, levels[0])
    )
    distance = fit_distance_m(45.0 if view == "axis" else 70.0)
    set_view(vis, centre, look, up, distance)
    draw_label(vis, "label", _label_lines(s, view), distance)
    return origin, normal


def _draw_bones(vis, folder: Path, truth: dict, levels: list, cut, show_bone: bool) -> None:
    """Each level's surface (cut open along ``cut`` with its outline, or see-through), and in
    the overview its pedicles' isthmus spheres."""
    import meshcat.geometry as g

    for level in levels:
        if show_bone:
            v, f = _decimated(_surface(folder, level))
            if cut is not None:
                v, f, outline = cut_open(v, f, *cut)
                vis[f"spine/{level}_cut"].set_object(
                    g.LineSegments(g.PointsGeometry(outline.T), g.LineBasicMaterial(color=0x000000))
                )
            vis[f"spine/{level}"].set_object(
                g.TriangularMeshGeometry(v, f),
                g.MeshLambertMaterial(
                    color=BONE, opacity=1.0 if cut is not None else 0.6, transparent=cut is None
                ),
            )
        if cut is not None:
            continue
        lvl = next(x for x in truth["levels"] if x["level"] == level)
        for ped in lvl["pedicles"]:
            c = np.array(ped["isthmus_center_mm"])
            vis[f"pedicles/{level}_{ped['side']}"].set_object(
                g.Sphere(0.5 * ped["isthmus_width_mm"]),
                g.MeshLambertMaterial(color=0x4A90D9, opacity=0.35, transparent=True),
            )
            vis[f"pedicles/{level}_{ped['side']}"].set_transform(make_transform(np.eye(3), c))


def _draw_screws(vis, screws: list) -> None:
    """Each screw as placed (coloured by grade) and its planned line (black)."""
    import meshcat.geometry as g

    for s in screws:
        key = s["name"].replace(" ", "_")
        planned = np.array([s["planned_entry_mm"], s["planned_tip_mm"]], dtype=np.float32)
        vis[f"planned/{key}"].set_object(
            g.Line(g.PointsGeometry(planned.T), g.LineBasicMaterial(color=0x000000, linewidth=3))
        )
        entry = np.array(s["entry_mm"])
        tip = entry + s["length_mm"] * np.array(s["axis"])
        draw_cylinder(
            vis,
            f"screws/{key}",
            entry,
            tip,
            0.5 * s["diameter_mm"],
            GRADE_COLORS.get(s["grade"], 0x999999),
        )


def _draw_markers(vis, folder: Path, truth: dict) -> None:
    """The fiducials and the reference array's spheres, where the phantom's truth puts them."""
    import meshcat.geometry as g

    for fid in truth["fiducials"]:
        vis[f"markers/fiducials/{fid['name']}"].set_object(
            g.Sphere(2.0), g.MeshLambertMaterial(color=0xDDDDDD)
        )
        vis[f"markers/fiducials/{fid['name']}"].set_transform(
            make_transform(np.eye(3), fid["center_mm"])
        )
    ref_mm, diameter_mm = read_marker_geometry(folder / "ref_geometry.json")
    T_ct_ref = np.array(truth["ref"]["T_ct_ref"])
    for k, m in enumerate(transform_points(T_ct_ref, ref_mm)):
        vis[f"markers/ref/{k}"].set_object(
            g.Sphere(0.5 * diameter_mm), g.MeshLambertMaterial(color=0xCCCCCC)
        )
        vis[f"markers/ref/{k}"].set_transform(make_transform(np.eye(3), m))


def copy_for_review(phantom: Path, folder: Path, levels: list[str]) -> None:
    """What a review needs of a phantom, into ``folder``: its truth, the reference array and
    each level's surface decimated for display (binary PLY, small)."""
    import shutil

    folder.mkdir(parents=True, exist_ok=True)
    for name in ("truth.json", "ref_geometry.json"):
        shutil.copyfile(phantom / name, folder / name)
    for level in levels:
        v, f = _decimated(_surface(phantom, level))
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(v.astype(float)),
            o3d.utility.Vector3iVector(f.astype(np.int32)),
        )
        tmp = folder / f".{level}_outer.ply.tmp.ply"
        o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False)
        tmp.replace(folder / f"{level}_outer.ply")


def _surface(folder: Path, level: str) -> Path:
    ply = folder / f"{level}_outer.ply"
    return ply if ply.exists() else folder / f"{level}_outer.stl"


@contextlib.contextmanager
def _visualizer(server):
    """A meshcat client of our loopback server that closes its sockets.

    meshcat 0.3.2's window connects twice to an external server and drops the first socket
    unclosed; this window closes it.
    """
    import meshcat
    from meshcat.visualizer import ViewerWindow

    class Window(ViewerWindow):
        def connect_zmq(self):
            old = getattr(self, "zmq_socket", None)
            if old is not None:
                old.close(linger=0)
            super().connect_zmq()

    with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints its URL
        window = Window(zmq_url=server.zmq_url, start_server=False, server_args=[])
    try:
        yield meshcat.Visualizer(window=window)
    finally:
        window.zmq_socket.close(linger=0)


def write_html(
    data: dict,
    path: str | Path,
    screw: str | None = None,
    show_bone: bool = True,
    view: str | None = None,
    show_robot: bool = True,
) -> Path:
    """Build the scene on a loopback server and write meshcat's static HTML."""
    return write_html_views(data, [(path, screw, view)], show_bone, show_robot)[0]


def write_html_views(
    data: dict,
    views: list[tuple[str | Path, str | None, str | None]],
    show_bone: bool = True,
    show_robot: bool = True,
) -> list[Path]:
    """Several static HTML files ``(path, screw, view)`` from one loopback server (starting
    the server costs about a second)."""
    from workflow.meshcat_server import start_server

    written = []
    with start_server() as server, _visualizer(server) as vis:
        for path, screw, view in views:
            build_scene(vis, data, screw, show_bone, view, show_robot)
            written.append(write_text(path, vis.static_html()))
    return written


def serve(
    data: dict,
    screw: str | None = None,
    seconds: float | None = None,
    view: str | None = None,
    show_robot: bool = True,
) -> None:
    """Run the live viewer on 127.0.0.1 until Ctrl-C (or ``seconds``), then stop the server."""
    from workflow.meshcat_server import start_server

    with start_server() as server, _visualizer(server) as vis:
        build_scene(vis, data, screw, view=view, show_robot=show_robot)
        stop = {"now": False}
        # Ctrl-C and SIGTERM stop it whatever this process inherited (a SIGINT ignored by the
        # parent, as under nohup or some launchers, would otherwise never end the loop).
        previous = {
            s: signal.signal(s, lambda *_: stop.update(now=True))
            for s in (signal.SIGTERM, signal.SIGINT)
        }
        start = time.monotonic()
        try:
            # Announced inside the try: a Ctrl-C right after the line still stops cleanly.
            print(
                f"meshcat review at {server.web_url} (127.0.0.1 only); Ctrl-C to stop", flush=True
            )
            while not stop["now"] and (seconds is None or time.monotonic() - start < seconds):
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
