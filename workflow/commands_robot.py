"""``spine-nav robot ik|fk|default`` and ``spine-nav demo`` (robot part)."""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from robot.default import default_robot
from robot.errors import ForwardKinematicsError, InputError
from robot.fk import forward_kinematics
from robot.io import load_robot, save_robot
from robot.kinematics import inverse_kinematics
from robot.limits import check_pose
from robot.model import StewartRobot
from robot.transforms import matrix_to_pose, pose_to_matrix


def parse_numbers(text: str, count: int, option: str) -> np.ndarray:
    """Parse ``"a,b,c"`` into ``count`` finite floats, or raise an InputError naming the option."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise InputError(option, "value", f"{count} comma-separated numbers", repr(text)) from None
    if values.shape != (count,):
        raise InputError(
            option, "value", f"{count} comma-separated numbers", f"{values.size} numbers"
        )
    if not np.all(np.isfinite(values)):
        raise InputError(option, "value", "finite numbers", repr(text))
    return values


def robot_from_option(path: str | None) -> StewartRobot:
    """The robot of ``--robot FILE``, or the shipped default robot."""
    return default_robot() if path is None else load_robot(path)


def pose_report(
    robot: StewartRobot, T_home_platform: np.ndarray, q: np.ndarray, iterations: int
) -> dict:
    """The JSON answer of ``robot ik`` and ``robot fk`` (issue contract)."""
    pose = matrix_to_pose(T_home_platform)
    found = check_pose(robot, T_home_platform)
    return {
        "pose": {
            "x_mm": float(pose[0]),
            "y_mm": float(pose[1]),
            "z_mm": float(pose[2]),
            "alpha_deg": float(np.rad2deg(pose[3])),
            "beta_deg": float(np.rad2deg(pose[4])),
            "gamma_deg": float(np.rad2deg(pose[5])),
        },
        "legs_mm": [float(v) for v in q],
        "iterations": int(iterations),
        "limits": {"ok": not found, "violations": [v.to_dict() for v in found]},
    }


def cmd_ik(args: argparse.Namespace) -> int:
    robot = robot_from_option(args.robot)
    pose = parse_numbers(args.pose, 6, "--pose")
    pose[3:] = np.deg2rad(pose[3:])
    T = pose_to_matrix(pose)
    q = inverse_kinematics(robot, T)
    print(json.dumps(pose_report(robot, T, q, 0)))
    return 0


def cmd_fk(args: argparse.Namespace) -> int:
    robot = robot_from_option(args.robot)
    q = parse_numbers(args.legs, 6, "--legs")
    if np.any(robot.leg_lengths_for(q) <= 0):
        raise InputError(
            "--legs",
            "value",
            "displacements that leave every leg a positive length",
            str(q.tolist()),
        )
    result = forward_kinematics(robot, q, seed=args.seed)
    if not result.converged[0]:
        raise ForwardKinematicsError(
            f"no platform pose has these leg lengths (Newton residual "
            f"{result.residual_mm[0]:.3g} mm after {result.iterations[0]} iterations)"
        )
    print(json.dumps(pose_report(robot, result.T_home_platform[0], q, result.iterations[0])))
    return 0


def cmd_default(args: argparse.Namespace) -> int:
    path = save_robot(default_robot(), args.out)
    print(f"wrote the default robot to {path}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from workflow.demo import run_demo

    return run_demo(args)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``robot`` and ``demo`` to the top-level subcommands."""
    robot = sub.add_parser("robot", help="robot kinematics: ik, fk, default")
    rsub = robot.add_subparsers(dest="robot_command", required=True, metavar="ACTION")
    ik = rsub.add_parser("ik", help="leg displacements for a pose relative to home")
    ik.add_argument("--robot", help="stewart-robot/1 JSON (default: the shipped robot)")
    ik.add_argument("--pose", required=True, help="x_mm,y_mm,z_mm,alpha_deg,beta_deg,gamma_deg")
    ik.set_defaults(handler=cmd_ik)
    fk = rsub.add_parser("fk", help="pose relative to home for leg displacements")
    fk.add_argument("--robot", help="stewart-robot/1 JSON (default: the shipped robot)")
    fk.add_argument("--legs", required=True, help="q1,...,q6 displacements in mm")
    fk.add_argument(
        "--seed",
        choices=("learned", "home"),
        default="learned",
        help="Newton seed (default: the learned guess)",
    )
    fk.set_defaults(handler=cmd_fk)
    default = rsub.add_parser("default", help="write the shipped default robot as JSON")
    default.add_argument("--out", required=True, help="output stewart-robot/1 JSON")
    default.set_defaults(handler=cmd_default)
    demo = sub.add_parser("demo", help="the whole workflow on the built-in phantom")
    demo.add_argument("--out", default="out", help="output folder (default: out/)")
    demo.add_argument("--seed", type=int, default=1, help="random seed")
    demo.set_defaults(handler=cmd_demo)


def progress(message: str) -> None:
    """One progress line on stderr, flushed."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)
