"""Every ``spine-nav`` command: its name, the module that defines it, its one-line help.

The top-level parser is built from this table alone, so ``spine-nav --help`` and any command
import only what that command needs (lazy sub-command loading): the module of the chosen
command adds its options (``register(sub)``) and holds its handler.
"""

from __future__ import annotations

import argparse

# Module: its commands and their help, in the order ``--help`` lists them.
_BY_MODULE: dict[str, dict[str, str]] = {
    "workflow.cli.robot": {"robot": "robot kinematics: ik, fk, default"},
    "workflow.demo.command": {"demo": "the whole workflow on the built-in phantom"},
    "workflow.cli.calibration": {
        "simulate-calibration": "poses and laser-tracker shots of a simulated as-built robot",
        "calibrate": "identify a calibrated robot from measurements",
    },
    "workflow.cli.phantom": {"phantom": "write the synthetic pig-spine phantom"},
    "workflow.cli.plan": {
        "plan": "plan pedicle screws on a vertebra mesh, a label map's vertebra or a whole spine",
    },
    "workflow.cli.guidance": {
        "register": "paired-point registration with predicted TRE",
        "guide": "the robot command for a planned trajectory",
    },
    "workflow.cli.study": {"evaluate": "the phantom accuracy study (three arms)"},
    "workflow.cli.tools": {
        "calibrate-tool": "pivot-calibrate a pointer, or calibrate the tube",
    },
    "workflow.cli.files": {"check": "check files against their formats, one line each"},
    "workflow.cli.live": {
        "navigate": "a live navigation session over OpenIGTLink (or a recorded one replayed)",
    },
    "workflow.cli.tracker": {
        "tracker-sim": "stream the simulated world as an OpenIGTLink tracker server",
    },
    "workflow.cli.carm": {
        "carm": "a C-arm shot (DRR) of a CT, the plan's screws as metal",
        "carm-phantom": "write the C-arm calibration phantom's beads (carm-phantom/1)",
        "carm-calibrate": "calibrate a tracked C-arm from shots of its bead phantom",
    },
    "workflow.cli.postop": {
        "postop": "placed screws measured on post-operative C-arm shots, against the plan",
    },
    "workflow.cli.review": {
        "review": "meshcat 3D review (static HTML or live viewer)",
    },
}
COMMANDS: tuple[tuple[str, str, str], ...] = tuple(
    (name, module, text) for module, cmds in _BY_MODULE.items() for name, text in cmds.items()
)
HELP = {name: text for name, _, text in COMMANDS}
MODULE = {name: module for name, module, _ in COMMANDS}


def add_command(sub: argparse._SubParsersAction, name: str, **kwargs) -> argparse.ArgumentParser:
    """The sub-parser of command ``name``, with its help from :data:`COMMANDS`."""
    kwargs.setdefault("description", HELP[name][0].upper() + HELP[name][1:] + ".")
    return sub.add_parser(name, help=HELP[name], **kwargs)
