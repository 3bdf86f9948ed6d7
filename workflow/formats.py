"""The workflow room's file formats (see :mod:`common.formats`), side by side.

- ``screws.csv``: one row per screw of a study or of the demo, placed or not
  (:data:`CSV_COLUMNS`; the demo adds what the tracker saw before drilling).
- ``robot-command/1``: ``spine-nav guide``'s answer: the legs to command, the pose, the limit
  margins, the reference and tool checks, optionally the alignment after the move.
- ``review-data/1``: what the 3D review shows: the phantom folder, the levels, the planned and
  achieved screws, the robot (paths relative to the file).
- ``unplannable/1``: the pedicles of a cached phantom without a safe screw, and why.

Only light modules are imported here: the command line loads this table without the study.
"""

from __future__ import annotations

import csv
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import InputError
from common.files import atomic_write, numbers, read_json, required, write_json
from common.formats import Format

REVIEW_DATA = "review-data/1"
UNPLANNABLE = "unplannable/1"
ROBOT_COMMAND = "robot-command/1"
CSV_COLUMNS = (
    "arm",
    "trial",
    "level",
    "side",
    "entry_error_mm",
    "tip_error_mm",
    "angle_error_deg",
    "breach_mm",
    "grade",
    "margin_mm",
    "tilt_deg",
    "predicted_tre_mm",
    "status",
    "reason",
)
POSE_KEYS = ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")

FORMATS = [
    Format(
        REVIEW_DATA,
        "json",
        "workflow.formats:load_review_data",
        "workflow.formats:write_review_data",
        "what the 3D review shows: phantom folder, planned and achieved screws, robot",
    ),
    Format(
        ROBOT_COMMAND,
        "json",
        "workflow.formats:read_robot_command",
        "workflow.formats:write_robot_command",
        "the guide command's answer: legs, pose, limits, checks",
    ),
    Format(
        UNPLANNABLE,
        "json",
        "workflow.formats:read_unplannable",
        "workflow.formats:write_unplannable",
        "the pedicles of a cached phantom without a safe screw, and why",
    ),
    Format(
        "screws.csv: arm,trial,level,side,...,status,reason",
        "csv",
        "",
        "workflow.formats:write_screws_csv",
        "one row per screw of a study or the demo, placed or not (status, reason)",
        columns=CSV_COLUMNS,
    ),
]


def write_screws_csv(
    path: str | Path,
    results: list[Any],
    extras: list[dict] | None = None,
    extra_columns: tuple[str, ...] = (),
) -> Path:
    """``screws.csv``: one row per screw (``results``: dataclasses with the fields of
    :data:`CSV_COLUMNS`, then ``extra_columns`` from ``extras``, one dict per row), floats to 4
    decimals, atomically. The study's and the demo's file both."""
    extras = extras or [{} for _ in results]

    def write(f) -> None:
        w = csv.DictWriter(f, fieldnames=[*CSV_COLUMNS, *extra_columns], lineterminator="\n")
        w.writeheader()
        for r, extra in zip(results, extras, strict=True):
            row = {**asdict(r), **{k: extra.get(k, "") for k in extra_columns}}
            w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in row.items()})

    return atomic_write(path, write)


def robot_command_dict(
    trajectory: str,
    command: Any,
    standoff_mm: float,
    reference_check: dict,
    tool_check: dict,
    alignment: dict | None = None,
    correction_q_mm: np.ndarray | None = None,
) -> dict:
    """The ``robot-command/1`` object of a guidance command (``navigation.guidance``'s
    ``GuidanceCommand``: legs, the guide solution, ``T_tool_now_goal``), degrees at the file."""
    pose = command.solution.pose
    out = {
        "format": ROBOT_COMMAND,
        "trajectory": trajectory,
        "legs_mm": command.q_mm.tolist(),
        "pose": {
            "x_mm": pose[0],
            "y_mm": pose[1],
            "z_mm": pose[2],
            "alpha_deg": float(np.rad2deg(pose[3])),
            "beta_deg": float(np.rad2deg(pose[4])),
            "gamma_deg": float(np.rad2deg(pose[5])),
        },
        "roll_deg": float(np.rad2deg(command.solution.roll)),
        "min_margin": command.solution.min_margin,
        "limiting": command.solution.limiting,
        "standoff_mm": standoff_mm,
        "T_tool_now_goal": command.T_tool_now_goal.tolist(),
        "reference_check": reference_check,
        "tool_check": tool_check,
    }
    if alignment is not None:
        out["alignment_after_move"] = alignment
    if correction_q_mm is not None:
        out["correction_legs_mm"] = np.asarray(correction_q_mm).tolist()
    return out


def write_robot_command(path: str | Path, command: dict) -> Path:
    """Write a ``robot-command/1`` object (:func:`robot_command_dict`) atomically."""
    if command.get("format") != ROBOT_COMMAND:
        raise InputError(str(path), "format", repr(ROBOT_COMMAND), repr(command.get("format")))
    return write_json(path, command)


def read_robot_command(path: str | Path) -> dict:
    """A ``robot-command/1`` file, its legs and pose checked (what a controller reads).

    Raises
    ------
    InputError
        Unknown format; legs that are not 6 finite numbers; a pose field missing or not a
        number; no trajectory name.
    """
    source = str(path)
    data = read_json(path, (ROBOT_COMMAND,))
    if not isinstance(data.get("trajectory"), str):
        raise InputError(
            source, "trajectory", "the trajectory's name", repr(data.get("trajectory"))
        )
    data["legs_mm"] = numbers(data.get("legs_mm"), (6,), source, "legs_mm")
    pose = data.get("pose")
    if not isinstance(pose, dict):
        raise InputError(source, "pose", "an object with " + ", ".join(POSE_KEYS), repr(pose)[:40])
    for key in POSE_KEYS:
        numbers(pose.get(key), (), source, f"pose.{key}")
    if "correction_legs_mm" in data:
        data["correction_legs_mm"] = numbers(
            data["correction_legs_mm"], (6,), source, "correction_legs_mm"
        )
    return data


def write_review_data(
    path: str | Path,
    levels: list[str],
    screws: list[dict],
    phantom_folder: str = "phantom",
    robot: str = "as_built_display.json",
) -> Path:
    """Write a ``review-data/1`` file atomically; ``phantom_folder`` and ``robot`` relative to
    the file's folder (so the output can be moved or shared) or absolute."""
    return write_json(
        path,
        {
            "format": REVIEW_DATA,
            "phantom_folder": phantom_folder,
            "levels": levels,
            "robot": robot,
            "screws": screws,
        },
    )


def load_review_data(path: str | Path) -> dict:
    """A ``review-data/1`` file, its ``phantom_folder`` and ``robot`` resolved against the
    file's own folder when relative (so a moved or copied output still reviews)."""
    path = Path(path)
    data = read_json(path, (REVIEW_DATA,))
    for key in ("phantom_folder", "levels", "screws", "robot"):
        required(data, key, str(path))
    if not isinstance(data["screws"], list) or not all(isinstance(s, dict) for s in data["screws"]):
        raise InputError(str(path), "screws", "a list of screws", repr(data["screws"])[:40])
    for key in ("phantom_folder", "robot"):
        if not isinstance(data[key], str) or not data[key]:
            raise InputError(str(path), key, "a path (text)", repr(data[key])[:40])
        p = Path(data[key])
        data[key] = str(p if p.is_absolute() else path.resolve().parent / p)
    folder = Path(data["phantom_folder"])
    if not (folder / "truth.json").is_file():
        raise InputError(str(path), "phantom_folder", "a folder with truth.json", str(folder))
    return data


def write_unplannable(path: str | Path, screws: dict[str, str]) -> Path:
    """Write an ``unplannable/1`` file: pedicle name -> why no safe screw fits."""
    return write_json(path, {"format": UNPLANNABLE, "screws": screws})


def read_unplannable(path: str | Path) -> dict[str, str]:
    """The pedicles without a safe screw and why, from an ``unplannable/1`` file."""
    data = read_json(path, (UNPLANNABLE,))
    screws = data.get("screws")
    if not isinstance(screws, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in screws.items()
    ):
        raise InputError(str(path), "screws", "an object: pedicle -> reason", repr(screws)[:40])
    return screws
