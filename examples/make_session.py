"""Write ``examples/session/``: the input files of one small navigation session, laid out as
the devices and people of a real one write them, from the simulated world (so every file is
consistent with the others and the answers are known).

The patient is the built-in pig-spine phantom, levels L2-L4 (``spine-nav phantom``); the robot
is the shipped design built with errors (``simulate-calibration --seed 3``'s as-built robot).
What each file stands for:

- ``laser_tracker/poses.csv``, ``measurements.csv``: the laser-tracker session of that robot
  (40 observability-optimal poses, 3 shots per ball, Windows line endings as the tracker's PC
  writes them).
- ``ct/labels.nii.gz``: the CT's segmentation, VerSe numbering (L2 = 21, L3 = 22, L4 = 23),
  0.8 mm voxels along L, P, S as DICOM converters often write them.
- ``ct/fiducials_ct.mrk.json``: the eight fiducials and a check point (``CP``, the L3 spinous
  process tip) as a 3D Slicer point list placed on the CT (LPS, 0.2 mm clicking error).
- ``tracker/fiducials_ref.csv``: the same points touched with the tracked pointer, in the
  reference array's frame (0.25 mm, CRLF).
- ``tracker/pivot.csv``: the pointer pivoted in a divot (NDI rows, no tool column).
- ``tracker/slide.csv``: the pointer slid down the robot's guide tube, the ``pointer`` and
  ``robot_marker`` rows of each frame (the tool names the tube calibration reads).
- ``tracker/now.json``: the reference and robot arrays now, the robot over L3 left on its
  holding arm, legs at zero.
- ``tracker/after.json``: the same after the robot moved to ``AFTER_LEGS`` (the legs the first
  ``guide`` commands on this session), for the tracked correction.
- ``tracker/cp_now.csv``, ``tracker/tube_check.csv``: the check point re-touched and the tube
  re-slid just before drilling.
- ``tracker/session.igs.mha``: 8 s of the live session as PLUS Server records it.

Run from the repository root: ``python examples/make_session.py`` (about ten seconds). The
files are committed; this script says how they were made, and remakes them. When the planner
changes, the robot is placed over the new plan's L3 left: remake the files, run the
walk-through's first ``guide``, and put its legs in ``AFTER_LEGS`` and ``README.md`` (the
test checks them), then remake once more.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SESSION = HERE / "session"
SEED = 3
TRAJECTORY = "L3 left"


def _crlf(path: Path) -> None:
    """Rewrite a text file with Windows line endings (as a Windows PC writes it)."""
    path.write_bytes(path.read_bytes().replace(b"\r\n", b"\n").replace(b"\n", b"\r\n"))


def _cli(*args: str) -> None:
    from workflow.cli import main

    code = main([str(a) for a in args])
    if code != 0:
        raise SystemExit(f"spine-nav {' '.join(map(str, args))} exited {code}")


def main() -> int:
    from navigation.formats.mesh import load_mesh
    from navigation.formats.ndi import write_ndi_poses
    from navigation.formats.plan import load_plan
    from navigation.formats.plus import TrackedFrame, write_sequence
    from navigation.formats.points import write_points
    from navigation.formats.slicer import save_point_markups
    from navigation.formats.tracked import write_tracked
    from navigation.live.guidance import goal_guide_ct
    from phantoms.as_built import ManufacturingErrors, UnmodeledErrors, make_as_built
    from phantoms.error_sources import ErrorSources, TrackerErrorModel
    from phantoms.formats import read_truth
    from phantoms.markers import REF_MARKERS_MM, ROBOT_MARKERS_MM
    from phantoms.surgical_scene import place_robot_over
    from phantoms.tool_sim import pivot_poses, tube_poses
    from phantoms.tracker_stream import TrackerStream, World
    from phantoms.volumes import write_label_map
    from robot.default import default_robot
    from robot.transforms import invert_transform, pose_to_matrix

    rng = np.random.default_rng(SEED)
    sources = ErrorSources()
    nominal = default_robot()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        out = tmp / "session"
        for sub in ("laser_tracker", "ct", "tracker"):
            (out / sub).mkdir(parents=True)

        # The laser-tracker session of the as-built robot.
        sim = tmp / "sim"
        _cli("simulate-calibration", "--out", sim, "--seed", SEED, "--poses", "optimal",
             "--count", 40, "--unmodeled", "typical")  # fmt: skip
        for name in ("poses.csv", "measurements.csv"):
            shutil.copyfile(sim / name, out / "laser_tracker" / name)
            _crlf(out / "laser_tracker" / name)
        errors = ManufacturingErrors()  # simulate-calibration's defaults
        as_built = make_as_built(nominal, SEED, errors, UnmodeledErrors.preset("typical"))

        # The patient: the phantom's CT segmentation and its fiducials.
        phantom = tmp / "phantom"
        _cli("phantom", "--out", phantom, "--levels", "L2-L4")
        levels = {"L2": 21, "L3": 22, "L4": 23}
        meshes = [(load_mesh(phantom / f"{lvl}_outer.stl"), v) for lvl, v in levels.items()]
        write_label_map(meshes, out / "ct" / "labels.nii.gz", voxel=0.8, style="lps")
        truth = read_truth(phantom / "truth.json")
        T_ct_ref = np.array(truth["ref"]["T_ct_ref"], float)
        T_ref_ct = invert_transform(T_ct_ref)
        points_ct = {f["name"]: np.array(f["center_mm"], float) for f in truth["fiducials"]}
        l3 = np.asarray(meshes[1][0].vertices)
        points_ct["CP"] = l3[np.argmax(l3[:, 1])]  # the L3 spinous process tip
        clicked = {n: p + rng.normal(0, 0.2 / np.sqrt(3), 3) for n, p in points_ct.items()}
        save_point_markups(clicked, out / "ct" / "fiducials_ct.mrk.json", "LPS")

        def touched(name: str) -> np.ndarray:
            p = T_ref_ct[:3, :3] @ points_ct[name] + T_ref_ct[:3, 3]
            return p + rng.normal(0, 0.25 / np.sqrt(3), 3)

        write_points(out / "tracker" / "fiducials_ref.csv", {n: touched(n) for n in points_ct})
        _crlf(out / "tracker" / "fiducials_ref.csv")

        # The plan the walk-through makes, and the robot placed over L3 left by its arm.
        plan = tmp / "plan.json"
        _cli("plan", "--seg", out / "ct" / "labels.nii.gz", "--levels", "all", "--auto",
             "--out", plan)  # fmt: skip
        traj = {t.name: t for t in load_plan(plan)}[TRAJECTORY]
        start = goal_guide_ct(traj, 20.0) @ pose_to_matrix(np.array([4, -3, -6, 0.04, 0.05, 0.2]))
        T_tracker_ref = pose_to_matrix(np.array([20, 40, 1500, 0.1, 0.2, 2.9]))
        scene = place_robot_over(nominal, as_built, start, T_tracker_ref, T_ref_ct)
        tracker = TrackerErrorModel.sample(rng, sources)

        def seen(legs: np.ndarray, path: Path) -> None:
            now = scene.tracked(legs, rng)
            ref = tracker.pose(now.T_tracker_ref, np.array(REF_MARKERS_MM), rng, sources.frames)
            robot_marker = np.array(ROBOT_MARKERS_MM)
            arm = tracker.pose(now.T_tracker_robot_marker, robot_marker, rng, sources.frames)
            write_tracked(path, ref, arm)

        seen(np.zeros(6), out / "tracker" / "now.json")
        seen(AFTER_LEGS, out / "tracker" / "after.json")

        # The tools: pivot in a divot beside the robot, then the slide down the tube.
        T_tracker_arm = scene.tracked(np.zeros(6), rng).T_tracker_robot_marker
        divot = T_tracker_arm[:3, 3] + np.array([40.0, -30.0, 20.0])
        write_ndi_poses(out / "tracker" / "pivot.csv", pivot_poses(tracker, rng, divot, sources))
        for name, legs in (("slide.csv", np.zeros(6)), ("tube_check.csv", AFTER_LEGS)):
            T_arm = scene.tracked(legs, rng).T_tracker_robot_marker
            pointers, arms = tube_poses(tracker, rng, T_arm, scene.T_robot_marker_guide, sources)
            poses = np.stack([pointers, arms], axis=1).reshape(-1, 4, 4)
            tools = ["pointer", "robot_marker"] * len(pointers)
            frames = [k // 2 + 1 for k in range(len(poses))]
            write_ndi_poses(out / "tracker" / name, poses, tools, frames)
        write_points(out / "tracker" / "cp_now.csv", {"CP": touched("CP")})

        # 8 s of the live session, as PLUS Server records it (30 frames a second).
        world = World(
            T_tracker_ref @ T_ref_ct,
            T_ct_ref,
            (points_ct["CP"], traj.entry_ct),
            goal_guide_ct(traj, 20.0),
            scene.T_robot_marker_guide,
        )
        stream = TrackerStream(world, SEED)
        frames = []
        for k in range(240):
            t = k / 30.0
            seen_now = stream.frame(t)
            frames.append(
                TrackedFrame(
                    round(100.0 + t, 6),
                    {f"{tool}ToTracker": (T, "OK") for tool, T in seen_now.items()},
                )
            )
        write_sequence(out / "tracker" / "session.igs.mha", frames)

        if SESSION.exists():  # this script's own output, remade whole; never anything else
            ours = {p.relative_to(out) for p in out.rglob("*")}
            there = {p.relative_to(SESSION) for p in SESSION.rglob("*")}
            if there - ours:
                raise SystemExit(
                    f"{SESSION} holds files this script did not write: {sorted(there - ours)[:3]}"
                )
            shutil.rmtree(SESSION)
        shutil.copytree(out, SESSION)
    print(f"wrote {SESSION}")
    return 0


# The legs (mm) the first ``guide`` of the walk-through commands on this session, as the
# robot's controller reports them after the move (remade by running the walk-through).
AFTER_LEGS = np.array([17.819, -0.290, -0.449, 8.545, 4.135, 17.819])

if __name__ == "__main__":
    sys.exit(main())
