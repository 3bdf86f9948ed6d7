"""The workflow room's file formats (see :mod:`common.formats`)."""

from __future__ import annotations

from common.formats import Format

REVIEW_DATA = "review-data/1"
UNPLANNABLE = "unplannable/1"
ROBOT_COMMAND = "robot-command/1"

FORMATS = [
    Format(
        REVIEW_DATA,
        "json",
        "workflow.review:load_review_data",
        "workflow.demo:run_demo",
        "what the 3D review shows: phantom folder, planned and achieved screws, robot",
    ),
    Format(
        ROBOT_COMMAND,
        "json",
        "",
        "workflow.commands_navigation:cmd_guide",
        "the guide command's answer: legs, pose, limits, checks",
    ),
    Format(
        UNPLANNABLE,
        "json",
        "",
        "workflow.world:phantom_case",
        "the pedicles of a cached phantom without a safe screw, and why",
    ),
    Format(
        "screws.csv: arm,trial,level,side,...,status,reason",
        "csv",
        "",
        "workflow.evaluation:write_screws_csv",
        "one row per screw of a study or the demo, placed or not (status, reason)",
    ),
]
