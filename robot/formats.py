"""The robot room's file formats (see :mod:`common.formats`)."""

from __future__ import annotations

from common.formats import Format

STEWART_ROBOT = "stewart-robot/1"

FORMATS = [
    Format(
        STEWART_ROBOT,
        "json",
        "robot.io:load_robot",
        "robot.io:save_robot",
        "a robot: joints, leg lengths, stroke, fixture, limits, guide tube; a calibration block",
    ),
]
