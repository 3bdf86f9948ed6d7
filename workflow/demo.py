"""``spine-nav demo``: the workflow on the built-in robot and phantom, saying what it did."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from robot.default import default_robot
from robot.errors import UnreachableError
from robot.files import write_json
from robot.fk import forward_kinematics
from robot.guide import solve_guide_pose
from robot.io import save_robot
from robot.kinematics import home_pose, inverse_kinematics
from robot.learned_seed import seed_network, workspace_samples
from robot.transforms import pose_error
from workflow.commands_robot import progress


def robot_section(out: Path, seed: int) -> dict:
    """Kinematics round trip and guide-tube solves on the default robot."""
    robot = default_robot()
    save_robot(robot, out / "robot.json")
    progress("robot: preparing the learned FK seed (trained once per robot, then cached)")
    t0 = time.perf_counter()
    seed_network(robot)
    seed_seconds = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    pose, q = workspace_samples(robot, 5000, rng)
    from robot.transforms import pose_to_matrix

    T = pose_to_matrix(pose)
    t0 = time.perf_counter()
    q_ik = inverse_kinematics(robot, T)
    ik_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    fk = forward_kinematics(robot, q_ik, seed="learned")
    fk_seconds = time.perf_counter() - t0
    dt, dr = pose_error(fk.T_home_platform, T)
    progress(f"robot: IK+FK round trip on {len(q)} workspace poses")
    tip = home_pose(robot.params)[:3, 3] + robot.guide.tip_platform
    trajectories = {
        "straight down": (tip + [0.0, 0.0, 25.0], [0.0, 0.0, 1.0]),
        "10 deg medial": (
            tip + [8.0, 0.0, 25.0],
            [np.sin(np.deg2rad(10)), 0.0, np.cos(np.deg2rad(10))],
        ),
        "15 deg caudal": (
            tip + [0.0, -5.0, 25.0],
            [0.0, -np.sin(np.deg2rad(15)), np.cos(np.deg2rad(15))],
        ),
        "35 deg (beyond the 20 deg limit)": (
            tip + [0.0, 0.0, 25.0],
            [np.sin(np.deg2rad(35)), 0.0, np.cos(np.deg2rad(35))],
        ),
    }
    guides = []
    for name, (entry, direction) in trajectories.items():
        try:
            s = solve_guide_pose(robot, entry, np.array(direction), standoff_mm=20.0)
            guides.append(
                {
                    "trajectory": name,
                    "reachable": True,
                    "roll_deg": float(np.rad2deg(s.roll)),
                    "legs_mm": s.q_mm.round(3).tolist(),
                    "min_margin": round(s.min_margin, 3),
                    "limiting": s.limiting,
                }
            )
        except UnreachableError as exc:
            guides.append({"trajectory": name, "reachable": False, "reason": str(exc)})
    return {
        "robot": robot.name,
        "poses": len(q),
        "ik_poses_per_s": float(len(q) / ik_seconds),
        "fk_poses_per_s": float(len(q) / fk_seconds),
        "fk_converged": int(fk.converged.sum()),
        "fk_median_iterations": float(np.median(fk.iterations)),
        "round_trip_max_mm": float(dt.max()),
        "round_trip_max_rad": float(dr.max()),
        "learned_seed_seconds": seed_seconds,
        "guide": guides,
    }


def calibration_section(out: Path, seed: int) -> dict:
    """Simulate the laser-tracker calibration of an as-built robot and calibrate it (LM)."""
    from calibration.data import read_measurements, read_poses, write_measurements, write_poses
    from calibration.pipeline import calibrate, sha256_files
    from calibration.poses import optimal_poses
    from calibration.report import calibration_block, write_report
    from phantoms.as_built import make_as_built
    from phantoms.calibration_bench import run_bench
    from phantoms.laser_tracker import random_placement
    from robot.io import robot_to_dict

    nominal = default_robot()
    folder = out / "calibration"
    folder.mkdir(exist_ok=True)
    progress("calibration: choosing 60 observability-optimal poses")
    poses = optimal_poses(nominal, 60, seed=seed)
    as_built = make_as_built(nominal, seed)
    rng = np.random.default_rng(seed)
    bench = run_bench(nominal, as_built, random_placement(rng), poses, rng)
    p = write_poses(folder / "poses.csv", bench.pose_id, bench.pose)
    m = write_measurements(folder / "measurements.csv", bench.rows)
    write_json(folder / "truth.json", robot_to_dict(as_built.truth))
    progress("calibration: identifying (LM, 5-fold validation, extended model tried)")
    outcome = calibrate(nominal, read_poses(p), read_measurements(m), method="lm", seed=seed)
    block = calibration_block(
        outcome, sha256_files(p, m), {"poses": str(p), "measurements": str(m)}
    )
    data = robot_to_dict(outcome.robot)
    data["calibration"] = block
    write_json(out / "calibrated_robot.json", data)
    write_report(outcome, folder, block)
    return {
        "poses": len(block["poses_used"]),
        "rank": block["rank"],
        "model": block["model"],
        "tip_before_mm": block["heldout_tip_error_mm"]["before"]["rms"],
        "tip_after_mm": block["heldout_tip_error_mm"]["after"]["rms"],
        "deg_before": block["heldout_orientation_error_deg"]["before"]["rms"],
        "deg_after": block["heldout_orientation_error_deg"]["after"]["rms"],
        "noise_floor_mm": block["noise_floor"]["tip_mm"],
        "seconds": block["seconds"],
    }


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo; writes ``--out`` and prints a summary."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "robot": robot_section(out, args.seed),
        "calibration": calibration_section(out, args.seed),
    }
    write_json(out / "demo.json", summary)
    r = summary["robot"]
    print(f"robot: {r['robot']}")
    print(
        f"  IK+FK round trip on {r['poses']} workspace poses: {r['fk_converged']} converged, "
        f"max error {r['round_trip_max_mm']:.2e} mm / {r['round_trip_max_rad']:.2e} rad, "
        f"median {r['fk_median_iterations']:.0f} Newton iterations from the learned seed"
    )
    print(f"  IK {r['ik_poses_per_s']:.3g} poses/s, batched FK {r['fk_poses_per_s']:.3g} poses/s")
    print("  guide-tube solves (standoff 20 mm):")
    for g in r["guide"]:
        if g["reachable"]:
            print(
                f"    {g['trajectory']:<34} roll {g['roll_deg']:7.2f} deg, "
                f"min margin {g['min_margin']:.3f} ({g['limiting']})"
            )
        else:
            print(f"    {g['trajectory']:<34} refused: {g['reason']}")
    c = summary["calibration"]
    print(
        f"calibration: {c['poses']} laser-tracker poses of a simulated as-built robot, rank "
        f"{c['rank']}/48, model {c['model']}, identified in {c['seconds']:.2f} s"
    )
    print(
        f"  held-out tool-tip error RMS {c['tip_before_mm']:.3f} -> {c['tip_after_mm']:.4f} mm "
        f"(noise floor {c['noise_floor_mm']:.4f} mm), orientation {c['deg_before']:.3f} -> "
        f"{c['deg_after']:.4f} deg"
    )
    print(
        f"wrote {out / 'robot.json'}, {out / 'calibrated_robot.json'}, "
        f"{out / 'calibration' / 'report.md'} and {out / 'demo.json'}"
    )
    return 0


__all__ = ["run_demo"]
