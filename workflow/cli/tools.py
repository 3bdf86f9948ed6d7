"""``spine-nav calibrate-tool``: pivot calibration of a pointer, and the guide tube's tip and
axis in the robot marker frame (``navigation.registration.tool_calibration``)."""

from __future__ import annotations

import argparse

import numpy as np

from common.errors import InputError
from navigation.formats import TOOL_CALIBRATION
from navigation.formats.ndi import read_ndi_poses
from navigation.formats.tool import read_pointer_file, read_tool, write_pointer, write_tool
from navigation.interlocks import check_recorded
from navigation.registration.tool_calibration import pivot_calibration, tube_calibration
from workflow.cli.options import only_with
from workflow.cli.registry import add_command
from workflow.outputs import check_file_output

POINTER_TOOL = "pointer"
ROBOT_TOOL = "robot_marker"


def tube_poses(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Pointer and robot-marker poses of the frames that saw both."""
    frames, tools, poses = read_ndi_poses(path)
    if not any(tools):
        raise InputError(path, "header", f"a tool column ({POINTER_TOOL}, {ROBOT_TOOL})", "none")
    by_frame: dict[str, dict[str, np.ndarray]] = {}
    for f, t, T in zip(frames, tools, poses, strict=True):
        if t not in (POINTER_TOOL, ROBOT_TOOL):
            raise InputError(path, "tool", f"{POINTER_TOOL} or {ROBOT_TOOL}", repr(t))
        by_frame.setdefault(f, {})[t] = T
    both = [v for v in by_frame.values() if len(v) == 2]
    return (
        np.array([v[POINTER_TOOL] for v in both]).reshape(-1, 4, 4),
        np.array([v[ROBOT_TOOL] for v in both]).reshape(-1, 4, 4),
    )


def cmd_calibrate_tool(args: argparse.Namespace) -> int:
    if bool(args.pivot) == bool(args.tube):
        raise InputError("--pivot/--tube", "options", "one of --pivot or --tube", "both or neither")
    inputs = {
        "--pivot": args.pivot,
        "--tube": args.tube,
        "--pointer": args.pointer,
        "--design": args.design,
    }
    check_file_output(args.out, "--out", TOOL_CALIBRATION, inputs)
    only_with(args.pointer, "--pointer", "--tube", bool(args.tube))
    only_with(args.design, "--design", "--tube", bool(args.tube))
    if args.pivot:
        _pivot(args.pivot, args.out)
    else:
        _tube(args)
    print(f"wrote {args.out}")
    return 0


def _pivot(path, out) -> None:
    """The pointer's tip from a pivot recording, written and printed."""
    _, _, poses = read_ndi_poses(path)
    cal = pivot_calibration(poses, path)
    write_pointer(
        out,
        {
            "tip_mm": cal.tip_mm.tolist(),
            "pivot_mm": cal.pivot_mm.tolist(),
            "rms_mm": cal.rms_mm,
            "frames": cal.frames,
            "rotation_spread_deg": list(cal.spread_deg),
            "source": str(path),
            "checks": [{"name": "pivot residual and rotation", "passed": True}],
        },
    )
    print(
        f"pivot calibration over {cal.frames} poses: tip {np.round(cal.tip_mm, 3).tolist()} mm "
        f"(marker), pivot {np.round(cal.pivot_mm, 3).tolist()} mm (tracker), RMS "
        f"{cal.rms_mm:.3f} mm, rotation spread {cal.spread_deg[0]:.0f} / "
        f"{cal.spread_deg[1]:.0f} deg"
    )


def _tube(args: argparse.Namespace) -> None:
    """The guide tube's axis and tip in the robot marker from the pointer slid down it."""
    if not args.pointer:
        raise InputError("--tube", "options", "--pointer with the pointer's calibration", "none")
    tip, pointer_checks = read_pointer_file(args.pointer)
    check_recorded(pointer_checks)  # a pointer whose own calibration failed measures nothing
    T_pointer, T_robot = tube_poses(args.tube)
    x_ref = read_tool(args.design)[:3, 0] if args.design else None
    cal = tube_calibration(tip, T_pointer, T_robot, args.tube, x_ref)
    write_tool(
        args.out,
        cal.T_robot_marker_guide,
        {
            "rms_mm": cal.rms_mm,
            "span_mm": cal.span_mm,
            "frames": cal.frames,
            "source": str(args.tube),
            "pointer": str(args.pointer),
            "checks": [{"name": "tube axis fit", "passed": True}],
        },
        roll="design" if args.design else "arbitrary",
    )
    T = cal.T_robot_marker_guide
    print(
        f"guide tube over {cal.frames} frames: tip {np.round(T[:3, 3], 3).tolist()} mm, axis "
        f"{np.round(T[:3, 2], 4).tolist()} (robot marker), {cal.rms_mm:.3f} mm RMS off the "
        f"axis over {cal.span_mm:.0f} mm"
    )
    if not args.design:
        print(
            "note: a round tube shows no roll about its axis; guide takes it from the "
            "robot's marker_array (or refuses without one); --design sets it from CAD"
        )


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``calibrate-tool``."""
    p = add_command(sub, "calibrate-tool")
    p.add_argument("--pivot", help="tracked poses of the pivoting pointer (NDI CSV)")
    p.add_argument(
        "--tube", help="tracked poses (NDI CSV, tool column) of the pointer slid down the tube"
    )
    p.add_argument("--pointer", help="the pointer's tool-calibration/1 (with --tube)")
    p.add_argument(
        "--design", help="design (CAD) tool-calibration/1 of the tube: sets the roll about it"
    )
    p.add_argument("--out", required=True, help="tool-calibration/1 JSON")
    p.set_defaults(handler=cmd_calibrate_tool)
