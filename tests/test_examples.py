"""Issue 24: the examples' walk-through (``examples/README.md``) runs, command by command, on
the session's files as a user runs it, and its stated figures hold."""

from __future__ import annotations

import json
import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def walkthrough_commands(text: str) -> list[tuple[list[str], int]]:
    """The ``spine-nav`` commands of the page's sh blocks (continuation lines joined), each
    with the exit code a trailing ``# exit N`` states (0 without one)."""
    blocks = re.findall(r"```sh\n(.*?)```", text, flags=re.S)
    commands = []
    for block in blocks:
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.strip()
            if not line.startswith("spine-nav "):
                continue
            code = re.search(r"#\s*exit (\d+)\s*$", line)
            words = shlex.split(line, comments=True)
            commands.append((words[1:], int(code.group(1)) if code else 0))
    return commands


def test_the_walkthrough_parser_reads_continuations_and_exit_codes():
    text = "```sh\n# a comment\nspine-nav a --x 1 \\\n    --y 'two words'  # exit 3\nls\n```\n"
    assert walkthrough_commands(text) == [(["a", "--x", "1", "--y", "two words"], 3)]


@pytest.mark.slow
def test_the_examples_walkthrough_runs_and_its_figures_hold(tmp_path, monkeypatch, capsys):
    from workflow.cli import main

    work = tmp_path / "examples"
    shutil.copytree(EXAMPLES / "session", work / "session")
    before = {p: p.read_bytes() for p in (work / "session").rglob("*") if p.is_file()}
    commands = walkthrough_commands((EXAMPLES / "README.md").read_text())
    assert len(commands) >= 12
    used = {c[0][0] for c in commands}
    assert used >= {"check", "robot", "calibrate", "plan", "calibrate-tool", "register"}
    assert used >= {"guide", "navigate"}
    outputs = {}
    # The commands run in one process, each through the command line's own entry (the
    # process boundary adds only imports; tests/test_cli_robot.py runs spine-nav as a user does).
    monkeypatch.chdir(work)
    for args, expected in commands:
        code = main(args)
        p = capsys.readouterr()
        assert code == expected, (args, p.out[-2000:], p.err[-2000:])
        outputs.setdefault(args[0], []).append(p.out + p.err)
    # Nothing in the session changed; each output in place.
    after = {p: p.read_bytes() for p in (work / "session").rglob("*") if p.is_file()}
    assert after == before
    # The figures the page states.
    assert "rank 42/54" in outputs["calibrate"][0]
    held = re.search(
        r"held-out tool-tip error RMS ([\d.]+) -> ([\d.]+) mm", outputs["calibrate"][0]
    )
    assert held and float(held.group(1)) > 1.0 and float(held.group(2)) < 0.1
    unc = re.search(
        r"tool-point uncertainty over the workspace: mean ([\d.]+) mm.*; model inadequacy "
        r"dominates\)",
        outputs["calibrate"][0],
    )
    assert unc and 0.02 < float(unc.group(1)) < 0.2
    plan = json.loads((work / "plan.json").read_text())
    margins = [t["info"]["margins"] for t in plan["trajectories"]]
    assert len(margins) == 6 and {m["grade"] for m in margins} == {"A"}
    assert min(m["margin_mm"] for m in margins) >= 1.0 - 1e-6
    pivot, tube = outputs["calibrate-tool"]
    tip = json.loads((work / "pointer.json").read_text())["tip_mm"]
    assert abs(np.linalg.norm(tip) - 160.0) < 1.0
    assert float(re.search(r"RMS ([\d.]+) mm", pivot).group(1)) < 0.3
    assert float(re.search(r"([\d.]+) mm RMS off the axis", tube).group(1)) < 0.3
    reg = json.loads((work / "registration.json").read_text())
    assert reg["fre_mm"] < 0.4 and len(reg["check_points"]) == 1
    assert "check point(s) CP" in outputs["guide"][0]
    command = json.loads((work / "command.json").read_text())
    stated = re.search(r"robot fk --legs=([-\d.,]+)", (EXAMPLES / "README.md").read_text())
    assert stated and np.allclose(
        command["legs_mm"], np.array(stated.group(1).split(","), float), atol=0.001
    )
    fk = json.loads(outputs["robot"][1])
    assert fk["limits"]["ok"]
    correction = json.loads((work / "correction.json").read_text())
    assert correction["alignment_after_move"]["entry_error_mm"] < 0.2
    assert correction["tool_check"]["checked"] and correction["tool_check"]["passed"]
    assert np.abs(np.subtract(correction["correction_legs_mm"], command["legs_mm"])).max() < 0.2
    summary = json.loads((work / "live" / "summary.json").read_text())
    assert summary["frames"] == 240 and summary["statuses_by_state"]["OK"] > 0
    assert "refused" not in outputs["check"][-1]
