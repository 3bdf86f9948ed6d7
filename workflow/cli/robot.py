"""``spine-nav robot ik|fk|default``.

Imports only the robot package: no navigation, calibration, meshes or plotting."""

from __future__ import annotations

import argparse
import json

import numpy as np

from common.errors import InputError
from robot.default import default_robot
from robot.errors import ForwardKinematicsError
from robot.fk import SEEDS, forward_kinematics
from robot.formats import STEWART_ROBOT, save_robot
from robot.kinematics import inverse_kinematics
from robot.limits import check_pose
from robot.model import StewartRobot
from robot.transforms import matrix_to_pose, pose_to_matrix
from workflow.cli.options import parse_numbers, robot_from_option
from workflow.cli.registry import add_command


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
    result = forward_kinematics(robot, q, seed=args.start)
    if not result.converged[0]:
        raise ForwardKinematicsError(
            f"no platform pose has these leg lengths (Newton residual "
            f"{result.residual_mm[0]:.3g} mm after {result.iterations[0]} iterations)"
        )
    print(json.dumps(pose_report(robot, result.T_home_platform[0], q, result.iterations[0])))
    return 0


def cmd_default(args: argparse.Namespace) -> int:
    from workflow.outputs import check_file_output

    check_file_output(args.out, "--out", STEWART_ROBOT)
    path = save_robot(default_robot(), args.out)
    print(f"wrote the default robot to {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``robot``."""
    robot = add_command(sub, "robot")
    rsub = robot.add_subparsers(dest="robot_command", required=True, metavar="ACTION")
    ik = rsub.add_parser(
        "ik",
        help="leg displacements for a pose relative to home",
        description="Leg displacements for a pose relative to home.",
    )
    ik.add_argument("--robot", help="stewart-robot/1 JSON (default: the shipped robot)")
    ik.add_argument("--pose", required=True, help="x_mm,y_mm,z_mm,alpha_deg,beta_deg,gamma_deg")
    ik.set_defaults(handler=cmd_ik)
    fk = rsub.add_parser(
        "fk",
        help="pose relative to home for leg displacements",
        description="Pose relative to home for leg displacements.",
    )
    fk.add_argument("--robot", help="stewart-robot/1 JSON (default: the shipped robot)")
    fk.add_argument("--legs", required=True, help="q1,...,q6 displacements in mm")
    fk.add_argument(
        "--start",
        "--seed",  # the old name; --seed is a random seed everywhere else
        dest="start",
        choices=SEEDS,
        default="learned",
        help="Newton's starting guess of the pose (--seed is its old name, not a random seed): "
        "learned, a small network trained on this robot's IK (default; trained once, cached), "
        "or home",
    )
    fk.set_defaults(handler=cmd_fk)
    default = rsub.add_parser(
        "default",
        help="write the shipped default robot as JSON",
        description="Write the shipped default robot as JSON.",
    )
    default.add_argument("--out", required=True, help="output stewart-robot/1 JSON")
    default.set_defaults(handler=cmd_default)
