"""The simulated operating room as an optical tracker streams it: the reference array, the
pointer and the robot's marker array over time, through the tracker's error model
(:class:`phantoms.error_sources.TrackerErrorModel`: systematic field and jitter, per frame),
with the faults a session meets.

The world is a demo output folder (``spine-nav demo``): the phantom's truth (where the
reference array really sits on the bone), the plan, the registration's check points (bone-fixed:
where they really are is their ct position) and the robot (its design puts the tube in the
marker array's frame). The script, in session seconds:

- the pointer visits a check point and a planned entry in turn (the check points in turn,
  every entry in turn): 1 s moving (it arrives from above), 1 s held still on the point;
- the guide tube comes in from ~8 mm / 5 deg off the selected trajectory over 3 s, stops
  1.5 mm off (beyond the 1 mm tolerance: a correction is due), and at 4.5-5.5 s moves onto the
  trajectory to within 0.15 mm, where it stays (the correction carried out);
- faults on demand (:class:`Fault`): a tool hidden over an interval, the reference array
  bumped on the bone, random dropouts; the server's own faults (killed, garbage bytes) are the
  streaming command's.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import write_json
from navigation.formats import REGISTRATION
from navigation.formats.plan import load_plan
from navigation.formats.registration import read_registration_file
from navigation.live.guidance import goal_guide_ct
from phantoms.error_sources import ErrorSources, TrackerErrorModel
from phantoms.formats import read_truth
from phantoms.markers import REF_MARKERS_MM, ROBOT_MARKERS_MM
from phantoms.surgical_scene import T_FIXTURE_ROBOT_MARKER, tracker_over_patient
from phantoms.tool_sim import POINTER_MARKERS_MM, POINTER_TIP_MM
from robot.formats import load_robot
from robot.transforms import invert_transform, make_transform, pose_to_matrix

FAULT_KINDS = ("hide", "bump", "kill", "garbage")
TOOLS = ("Reference", "Stylus", "RobotMarker")
GEOMETRY = {
    "Reference": np.array(REF_MARKERS_MM),
    "Stylus": POINTER_MARKERS_MM,
    "RobotMarker": np.array(ROBOT_MARKERS_MM),
}
MOVE_S, DWELL_S = 1.0, 1.0
# The tube's script: (time s, pose relative to the goal: x, y, z mm, rz, ry, rx rad).
TUBE_KEYS = (
    (0.0, (6.0, -4.0, 5.0, 0.06, -0.05, 0.04)),
    (3.0, (1.4, 0.6, 0.0, 0.012, 0.0, 0.0)),
    (4.5, (1.4, 0.6, 0.0, 0.012, 0.0, 0.0)),
    (5.5, (0.12, -0.08, 0.0, 0.0008, 0.0, 0.0)),
)


@dataclass(frozen=True)
class Fault:
    """A fault on demand: ``hide:TOOL:START:END``, ``bump:MM:AT`` (the reference array moved
    on the bone by MM), ``kill:AT`` (the tracker server stops), ``garbage:AT`` (random bytes
    sent)."""

    kind: str
    start_s: float
    end_s: float = float("inf")
    tool: str = ""
    amount: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Fault:
        parts = text.split(":")
        try:
            if parts[0] == "hide" and len(parts) == 4 and parts[1] in TOOLS:
                start, end = float(parts[2]), float(parts[3])
                if 0 <= start < end:
                    return cls("hide", start, end, tool=parts[1])
            if parts[0] == "bump" and len(parts) == 3:
                mm, at = float(parts[1]), float(parts[2])
                if 0 < mm <= 50 and at >= 0:
                    return cls("bump", at, amount=mm)
            if parts[0] in ("kill", "garbage") and len(parts) == 2 and float(parts[1]) >= 0:
                return cls(parts[0], float(parts[1]))
        except ValueError:
            pass
        raise InputError(
            "--fault",
            "value",
            f"hide:{'|'.join(TOOLS)}:START:END, bump:MM:AT, kill:AT or garbage:AT (s, mm)",
            repr(text),
        )


@dataclass(frozen=True)
class World:
    """The room's truth (tracker frame and ct, mm)."""

    T_tracker_ct: np.ndarray
    T_ct_ref: np.ndarray
    stops_ct: tuple[np.ndarray, ...]
    T_ct_goal: np.ndarray
    T_robot_marker_guide: np.ndarray

    @classmethod
    def from_folder(cls, folder: str | Path, trajectory: str | None = None) -> World:
        """The world of a demo output folder (its files read by their readers)."""
        folder = Path(folder)
        for name in ("plan.json", "registration.json", "calibrated_robot.json"):
            if not (folder / name).is_file():
                raise InputError(str(folder), "--world", f"a demo output folder ({name})", "none")
        truth = read_truth(folder / "phantom" / "truth.json")
        plan = load_plan(folder / "plan.json")
        names = [t.name for t in plan]
        if trajectory is not None and trajectory not in names:
            raise InputError(str(folder / "plan.json"), "trajectory", f"one of {names}", trajectory)
        selected = plan[names.index(trajectory)] if trajectory else plan[0]
        read_registration_file(folder / "registration.json")  # checked by its reader
        points = json.loads((folder / "registration.json").read_text()).get("check_points", [])
        checks = [np.array(cp["ct_mm"], float) for cp in points if "ct_mm" in cp]
        entries = [t.entry_ct for t in plan]
        stops = []
        for k, entry in enumerate(entries):  # a check point, an entry, a check point, ...
            if checks:
                stops.append(checks[k % len(checks)])
            stops.append(entry)
        robot = load_robot(folder / "calibrated_robot.json")
        mount = robot.marker.T_fixture_marker() if robot.marker else T_FIXTURE_ROBOT_MARKER
        T_rm_guide = (
            invert_transform(mount)
            @ robot.params.T_fixture_platform()
            @ robot.guide.T_platform_guide()
        )
        T_tracker_ct = tracker_over_patient() @ pose_to_matrix(
            np.array([20, 0, -30, 0.1, 0.1, 0.1])
        )
        return cls(
            T_tracker_ct,
            np.array(truth["ref"]["T_ct_ref"], float),
            tuple(stops),
            goal_guide_ct(selected, 20.0),
            T_rm_guide,
        )


def _ease(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def tube_pose(world: World, t: float) -> np.ndarray:
    """``T_ct_guide`` of the real tube at time ``t`` (the script)."""
    for (t0, a), (t1, b) in itertools.pairwise(TUBE_KEYS):
        if t <= t1:
            u = _ease((t - t0) / (t1 - t0))
            return world.T_ct_goal @ pose_to_matrix((1 - u) * np.array(a) + u * np.array(b))
    return world.T_ct_goal @ pose_to_matrix(np.array(TUBE_KEYS[-1][1]))


def pointer_tip(world: World, t: float) -> np.ndarray:
    """Where the real pointer tip is at ``t`` (ct): moving to the next stop from above, then
    held on it."""
    period = MOVE_S + DWELL_S
    k = int(t // period)
    here = world.stops_ct[k % len(world.stops_ct)]
    before = world.stops_ct[(k - 1) % len(world.stops_ct)]
    u = (t - k * period) / MOVE_S
    if u >= 1.0:
        return here
    lift = np.array([0.0, 30.0, 0.0]) * np.sin(np.pi * u)  # posterior: up, out of the bone
    return (1 - _ease(u)) * before + _ease(u) * here + lift


class TrackerStream:
    """The tracked poses the tracker reports, frame by frame (seeded)."""

    def __init__(
        self,
        world: World,
        seed: int = 0,
        faults: tuple[Fault, ...] = (),
        dropout: float = 0.0,
    ) -> None:
        self.world = world
        self.rng = np.random.default_rng(seed)
        self.tracker = TrackerErrorModel.sample(self.rng, ErrorSources())
        self.faults = faults
        self.dropout = dropout
        d = self.rng.normal(size=3)
        self.bump_direction = d / np.linalg.norm(d)
        # The pointer held as a surgeon holds it: tip down into the patient (ct -y).
        self.R_ct_pointer = pose_to_matrix(np.array([0, 0, 0, 0.2, 0.1, 0.0]))[:3, :3]

    def truth(self, t: float) -> dict[str, np.ndarray]:
        """``T_tracker_tool`` of each tool at ``t``, the real ones (before the tracker)."""
        w = self.world
        T_ct_ref = w.T_ct_ref
        for f in self.faults:
            if f.kind == "bump" and t >= f.start_s:
                T_ct_ref = make_transform(np.eye(3), f.amount * self.bump_direction) @ T_ct_ref
        tip = pointer_tip(w, t)
        T_ct_pointer = make_transform(self.R_ct_pointer, tip - self.R_ct_pointer @ POINTER_TIP_MM)
        return {
            "Reference": w.T_tracker_ct @ T_ct_ref,
            "Stylus": w.T_tracker_ct @ T_ct_pointer,
            "RobotMarker": w.T_tracker_ct
            @ tube_pose(w, t)
            @ invert_transform(w.T_robot_marker_guide),
        }

    def frame(self, t: float) -> dict[str, np.ndarray]:
        """What the tracker reports at ``t``: each tool it sees, through its error model."""
        out = {}
        for tool, T in self.truth(t).items():
            hidden = any(
                f.kind == "hide" and f.tool == tool and f.start_s <= t < f.end_s
                for f in self.faults
            )
            if hidden or (self.dropout and self.rng.random() < self.dropout):
                continue
            out[tool] = self.tracker.pose(T, GEOMETRY[tool], self.rng, 1)
        return out


def write_world(phantom: str | Path, folder: str | Path, level: str = "L4") -> Path:
    """A world for :class:`World` on a written phantom (``spine-nav phantom``), laid out as a
    demo output folder: the plan of one level, the exact registration with a bone-fixed check
    point (the level's spinous process tip), the design tube, the pointer's true tip and the
    default robot. For tests and benchmarks that need a live session without the whole demo."""
    import shutil

    from navigation.formats.mesh import load_mesh
    from navigation.formats.plan import save_plan
    from navigation.formats.tool import write_pointer, write_tool
    from navigation.planning.autoplan import plan_vertebra_full
    from robot.default import default_robot
    from robot.formats import save_robot

    phantom, folder = Path(phantom), Path(folder)
    (folder / "phantom").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(phantom / "truth.json", folder / "phantom" / "truth.json")
    mesh = load_mesh(phantom / f"{level}_outer.stl")
    save_plan(plan_vertebra_full(mesh, level).trajectories, folder / "plan.json", str(phantom))
    truth = read_truth(phantom / "truth.json")
    T_ref_ct = invert_transform(np.array(truth["ref"]["T_ct_ref"]))
    vertices = np.asarray(mesh.vertices)
    cp_ct = vertices[np.argmax(vertices[:, 1])]
    cp_ref = T_ref_ct[:3, :3] @ cp_ct + T_ref_ct[:3, 3]
    registration = {
        "format": REGISTRATION,
        "T_moving_fixed": T_ref_ct.tolist(),
        "check_points": [{"name": "CP", "ct_mm": cp_ct.tolist(), "ref_mm": cp_ref.tolist()}],
    }
    write_json(folder / "registration.json", registration)
    robot = default_robot()
    save_robot(robot, folder / "calibrated_robot.json")
    T_rmg = (
        invert_transform(T_FIXTURE_ROBOT_MARKER)
        @ robot.params.T_fixture_platform()
        @ robot.guide.T_platform_guide()
    )
    write_tool(folder / "tool.json", T_rmg)
    write_pointer(folder / "pointer.json", {"tip_mm": POINTER_TIP_MM.tolist()})
    return folder
