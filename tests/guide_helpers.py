"""A guidance scenario shared by the guide tests: an L4 plan and the robot placed over it."""

from __future__ import annotations

import numpy as np

from navigation.formats.plan import load_plan
from navigation.live.guidance import goal_guide_ct
from phantoms.as_built import make_as_built
from phantoms.surgical_scene import place_robot_over
from robot.transforms import pose_to_matrix
from workflow.cli import main

T_TRACKER_REF = pose_to_matrix(np.array([20, 40, 1500, 0.1, 0.2, 2.9]))


# plan.json's bytes by (mesh, its mtime): ``plan --auto`` is deterministic, and the guide tests
# (a dozen, each in its own folder) test guidance, not planning; planning it once per process
# saves about 6 s of CPU each. The tests of ``plan`` itself run it every time.
_PLAN_BYTES: dict[tuple[str, int], bytes] = {}


def planned_scene(phantom_out, robot, folder, T_ref_ct):
    """``spine-nav plan`` on the phantom's L4 into ``folder/plan.json`` (run once per process
    and mesh, the same file copied afterwards); the as-built robot (seed 9) placed a few mm and
    degrees off the first trajectory. Returns the scene."""
    plan = folder / "plan.json"
    mesh = phantom_out / "L4_outer.stl"
    key = (str(mesh.resolve()), mesh.stat().st_mtime_ns)
    if key in _PLAN_BYTES:
        plan.write_bytes(_PLAN_BYTES[key])
    else:
        assert main(["plan", "--mesh", str(mesh), "--auto", "--out", str(plan)]) == 0
        _PLAN_BYTES[key] = plan.read_bytes()
    traj = load_plan(plan)[0]
    start = goal_guide_ct(traj, 20.0) @ pose_to_matrix(np.array([4, -3, -6, 0.04, 0.05, 0.2]))
    return place_robot_over(robot, make_as_built(robot, 9), start, T_TRACKER_REF, T_ref_ct)


def guide_inputs(scene, robot, folder, rng) -> list[str]:
    """The tracked poses now, the tube calibration and the robot written into ``folder``;
    the ``spine-nav guide`` arguments using them with ``folder/reg.json`` (to be written)."""
    from navigation.formats.tool import write_tool
    from navigation.formats.tracked import write_tracked
    from robot.formats import save_robot

    now = scene.tracked(np.zeros(6), rng)
    write_tracked(folder / "now.json", now.T_tracker_ref, now.T_tracker_robot_marker)
    write_tool(folder / "tool.json", scene.T_robot_marker_guide)
    save_robot(robot, folder / "robot.json")
    files = {"robot": "robot.json", "plan": "plan.json", "registration": "reg.json"}
    files |= {"tracking": "now.json", "tool": "tool.json"}
    args = ["guide"]
    for option, name in files.items():
        args += [f"--{option}", str(folder / name)]
    return [*args, "--legs", "0,0,0,0,0,0", "--allow-uncalibrated"]  # the nominal robot: bench
