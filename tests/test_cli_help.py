"""``spine-nav --help`` as a newcomer reads it: every command and sub-command has a one-line
description, every option a help text (the whole argparse tree walked, every module loaded)."""

from __future__ import annotations

import argparse

from workflow.cli import build_parser, main


def _undocumented(parser: argparse.ArgumentParser, path: list[str]) -> list[str]:
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                where = " ".join([*path, name])
                if not sub.description or "\n" in sub.description.strip():
                    missing.append(f"{where}: no one-line description")
                if not helps.get(name):
                    missing.append(f"{where}: no help in its parent's list")
                missing += _undocumented(sub, [*path, name])
        elif not isinstance(action, argparse._HelpAction) and not action.help:
            missing.append(f"{' '.join(path)} {'/'.join(action.option_strings) or action.dest}")
    return missing


def test_every_command_has_a_description_and_every_option_a_help_text():
    parser = build_parser(None)  # every command's module registered
    assert _undocumented(parser, ["spine-nav"]) == []
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert len(commands.choices) >= 15 and "robot" in commands.choices


def test_a_commands_help_opens_with_its_description(capsys):
    assert main(["calibrate", "--help"]) == 0
    text = capsys.readouterr().out
    assert "Identify a calibrated robot from measurements." in text
    assert "Levenberg-Marquardt" in text  # --method's help
