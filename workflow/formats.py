"""The workflow room's file formats (see :mod:`common.formats`), side by side.

- ``screws.csv``: one row per screw of a study or of the demo, placed or not
  (:data:`CSV_COLUMNS`; the demo adds what the tracker saw before drilling).
- ``robot-command/1``: ``spine-nav guide``'s answer: the legs to command, the pose, the limit
  margins, the reference and tool checks, optionally the alignment after the move.
- ``review-data/1``: what the 3D review shows: the phantom folder, the levels, the planned and
  achieved screws, the robot (paths relative to the file).
- ``unplannable/1``: the pedicles of a cached phantom without a safe screw, and why.
- ``spine-nav-output/1``: the marker a command leaves in each output folder it wrote (the
  command, the files it wrote): what lets ``--overwrite`` replace only its own output
  (:mod:`workflow.outputs`).

Only light modules are imported here: the command line loads this table without the study.
"""

from __future__ import annotations

import csv
import os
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
OUTPUT_MARKER = "spine-nav-output/1"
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
        names=("review_data.json",),
    ),
    Format(
        ROBOT_COMMAND,
        "json",
        "workflow.formats:read_robot_command",
        "workflow.formats:write_robot_command",
        "the guide command's answer: legs, pose, limits, checks",
        names=("command.json",),
    ),
    Format(
        UNPLANNABLE,
        "json",
        "workflow.formats:read_unplannable",
        "workflow.formats:write_unplannable",
        "the pedicles of a cached phantom without a safe screw, and why",
        names=("unplannable.json",),
    ),
    Format(
        OUTPUT_MARKER,
        "json",
        "workflow.formats:read_output_marker",
        "workflow.formats:write_output_marker",
        "the marker in an output folder: the command that wrote it and its files",
        names=(".spine-nav-output.json",),
    ),
    Format(
        "screws.csv: arm,trial,level,side,...,status,reason",
        "csv",
        "",
        "workflow.formats:write_screws_csv",
        "one row per screw of a study or the demo, placed or not (status, reason)",
        columns=CSV_COLUMNS,
        names=("screws.csv",),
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
    """The ``robot-command/1`` object of a guidance command (``navigation.live.guidance``'s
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


SCREW_POINTS = ("planned_entry_mm", "planned_tip_mm", "entry_mm", "axis")
SCREW_SIZES = ("length_mm", "diameter_mm")
SCREW_FIGURES = ("margin_mm", "breach_mm", "tip_error_mm")
GRADES = ("A", "B", "C", "D", "E")


def load_review_data(path: str | Path) -> dict:
    """A ``review-data/1`` file, its ``phantom_folder`` and ``robot`` resolved against the
    file's own folder when relative (so a moved or copied output still reviews), every field
    the review draws checked: the levels are the phantom's (each with its surface), each
    screw of one of them, with its points, unit axis, size and grade.

    Raises
    ------
    InputError
        A missing or malformed field, a level the phantom does not have, a screw of a level
        not listed.
    """
    from phantoms.formats import read_truth

    path = Path(path)
    source = str(path)
    data = read_json(path, (REVIEW_DATA,))
    for key in ("phantom_folder", "levels", "screws", "robot"):
        required(data, key, source)
    for key in ("phantom_folder", "robot"):
        if not isinstance(data[key], str) or not data[key]:
            raise InputError(source, key, "a path (text)", repr(data[key])[:40])
        p = Path(data[key])
        data[key] = str(p if p.is_absolute() else path.resolve().parent / p)
    folder = Path(data["phantom_folder"])
    if not (folder / "truth.json").is_file():
        raise InputError(source, "phantom_folder", "a folder with truth.json", str(folder))
    truth = read_truth(folder / "truth.json")
    known = [lvl["level"] for lvl in truth["levels"]]
    levels = data["levels"]
    if not isinstance(levels, list) or not levels or not all(isinstance(v, str) for v in levels):
        raise InputError(source, "levels", "a non-empty list of level names", repr(levels)[:40])
    for level in levels:
        if level not in known:
            raise InputError(source, "levels", f"levels of the phantom ({', '.join(known)})", level)
        if not any((folder / f"{level}_outer.{ext}").is_file() for ext in ("ply", "stl")):
            raise InputError(
                source, "phantom_folder", f"a surface of {level} ({level}_outer.ply/.stl)", "none"
            )
    screws = data["screws"]
    if not isinstance(screws, list) or not all(isinstance(s, dict) for s in screws):
        raise InputError(source, "screws", "a list of screws", repr(screws)[:40])
    for k, screw in enumerate(screws):
        _check_review_screw(screw, levels, source, f"screws[{k}].")
    if any("legs_mm" in s for s in screws) and not Path(data["robot"]).is_file():
        raise InputError(
            source, "robot", "the robot file the screws' legs belong to", data["robot"]
        )
    return data


def _check_review_screw(screw: dict, levels: list[str], source: str, prefix: str) -> None:
    """One screw of a ``review-data/1`` file (see :func:`load_review_data`)."""
    name = screw.get("name")
    if not isinstance(name, str) or len(name.split()) != 2:
        raise InputError(source, prefix + "name", "'<level> <side>', e.g. 'L3 left'", repr(name))
    if name.split()[0] not in levels:
        raise InputError(source, prefix + "name", f"a screw of a listed level {levels}", name)
    for key in SCREW_POINTS:
        numbers(required(screw, key, source, prefix), (3,), source, prefix + key)
    if abs(np.linalg.norm(screw["axis"]) - 1.0) > 1e-6:
        raise InputError(source, prefix + "axis", "a unit vector", str(screw["axis"])[:40])
    for key in SCREW_SIZES:
        value = numbers(required(screw, key, source, prefix), (), source, prefix + key)
        if not value > 0:
            raise InputError(source, prefix + key, "a size > 0 mm", str(value))
    if screw.get("grade") not in GRADES:
        raise InputError(source, prefix + "grade", "a grade A-E", repr(screw.get("grade")))
    for key in SCREW_FIGURES:
        if screw.get(key) is not None:
            numbers(screw[key], (), source, prefix + key)
    if ("legs_mm" in screw) != ("T_ct_base" in screw):
        raise InputError(source, prefix + "legs_mm", "legs_mm and T_ct_base together", "one")
    if "legs_mm" in screw:
        numbers(screw["legs_mm"], (6,), source, prefix + "legs_mm")
        numbers(screw["T_ct_base"], (4, 4), source, prefix + "T_ct_base")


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


def write_output_marker(path: str | Path, command: str, files: list[str], complete: bool) -> Path:
    """Write the ``spine-nav-output/1`` marker of an output folder: the command, the files it
    wrote (relative to the folder, sorted) and whether the output is complete."""
    return write_json(
        path,
        {
            "format": OUTPUT_MARKER,
            "command": command,
            "complete": complete,
            "pid": os.getpid(),
            "files": sorted(files),
        },
    )


def read_output_marker(path: str | Path) -> dict:
    """A ``spine-nav-output/1`` marker: ``{"command", "complete", "pid", "files"}``.

    Raises
    ------
    InputError
        Unknown format, or a field of the wrong type.
    """
    source = str(path)
    data = read_json(path, (OUTPUT_MARKER,))
    if not isinstance(data.get("command"), str) or not data["command"]:
        raise InputError(source, "command", "the command that wrote the folder", None)
    if not isinstance(data.get("complete"), bool):
        raise InputError(source, "complete", "true or false", repr(data.get("complete"))[:40])
    if not isinstance(data.get("pid"), int) or isinstance(data.get("pid"), bool):
        raise InputError(source, "pid", "a process id", repr(data.get("pid"))[:40])
    files = data.get("files")
    if not isinstance(files, list) or not all(isinstance(f, str) and f for f in files):
        raise InputError(source, "files", "a list of file names", repr(files)[:40])
    return data
