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
    # Every figure the page states, read from the page and checked against this run to the
    # digits written (a stale figure fails).
    check_stated_figures((EXAMPLES / "README.md").read_text(), outputs, work)


def _figure(page: str, pattern: str) -> list[str]:
    """The groups of ``pattern`` in the page's "What you should see" list (found, or fail)."""
    section = page[page.index("What you should see") : page.index("The simulator's commands")]
    found = re.search(pattern, re.sub(r"\s+", " ", section))
    assert found, f"the page no longer states {pattern!r}"
    return list(found.groups())


def _agrees(stated: str, measured: float) -> bool:
    """``measured`` rounds to ``stated`` at the digits written (half a unit of the last)."""
    digits = len(stated.split(".")[1]) if "." in stated else 0
    return abs(float(stated) - measured) <= 0.5 * 10.0**-digits + 1e-9


def _number(text: str, pattern: str) -> float:
    found = re.search(pattern, text)
    assert found, pattern
    return float(found.group(1))


def check_stated_figures(page: str, outputs: dict, work: Path) -> None:
    """Each figure of the page's list against the outputs and files of the run."""
    cal = outputs["calibrate"][0]
    poses, rank, params, before, after, unc = _figure(
        page,
        r"(\d+) poses, rank (\d+) of (\d+), held-out tool-tip error RMS ([\d.]+) -> ([\d.]+) mm;"
        r" a tool-point uncertainty of ([\d.]+) mm over the workspace, model inadequacy",
    )
    assert f"{poses} poses (0 excluded), rank {rank}/{params}" in cal
    assert _agrees(before, _number(cal, r"held-out tool-tip error RMS ([\d.]+) ->"))
    assert _agrees(after, _number(cal, r"held-out tool-tip error RMS [\d.]+ -> ([\d.]+) mm"))
    assert _agrees(unc, _number(cal, r"over the workspace: mean ([\d.]+) mm"))
    assert "model inadequacy dominates" in cal
    screws, first, last, margin = _figure(
        page, r"(\d+) screws on (L\d)-(L\d), all grade A with the ([\d.]+) mm margin"
    )
    plan = json.loads((work / "plan.json").read_text())
    margins = [t["info"]["margins"] for t in plan["trajectories"]]
    levels = sorted({t["name"].split()[0] for t in plan["trajectories"]})
    assert len(margins) == int(screws) and (levels[0], levels[-1]) == (first, last)
    assert {m["grade"] for m in margins} == {"A"}
    assert min(m["margin_mm"] for m in margins) >= float(margin) - 1e-6
    tip, pivot_rms, tube_rms, over = _figure(
        page,
        r"tip ([\d.]+) mm down the shaft, pivot RMS ([\d.]+) mm; \*\*tube\*\*: ([\d.]+) mm RMS"
        r" off its axis over (\d+) mm",
    )
    pivot, tube = outputs["calibrate-tool"]
    tip_mm = json.loads((work / "pointer.json").read_text())["tip_mm"]
    assert _agrees(tip, float(np.linalg.norm(tip_mm)))
    assert _agrees(pivot_rms, _number(pivot, r"RMS ([\d.]+) mm"))
    assert _agrees(tube_rms, _number(tube, r"([\d.]+) mm RMS off the axis"))
    assert f"over {over} mm" in tube
    fre, n_fid, fle, tre = _figure(
        page,
        r"FRE ([\d.]+) mm over (\d+) fiducials \(FLE ([\d.]+) mm\), predicted TRE at the"
        r" pedicles ([\d.]+) mm",
    )
    reg = json.loads((work / "registration.json").read_text())
    assert _agrees(fre, reg["fre_mm"]) and len(reg["check_points"]) == 1
    assert f"over {n_fid} fiducials (FLE {fle} mm)" in outputs["register"][0]
    tres = [
        float(x) for x in re.findall(r"predicted TRE at .*: ([\d.]+) mm", outputs["register"][0])
    ]
    assert tres and all(_agrees(tre, x) for x in tres)
    assert "check point(s) CP" in outputs["guide"][0]
    legs, entry, angle, per_leg = _figure(
        page,
        r"legs `([-\d.,]+)` mm; after the move the entry is ([\d.]+) mm and ([\d.]+) deg off, the"
        r" tube check passes and the correction is under ([\d.]+) mm per leg",
    )
    command = json.loads((work / "command.json").read_text())
    stated_legs = np.array(legs.split(","), float)
    assert np.allclose(command["legs_mm"], stated_legs, atol=0.0005)
    fk_legs = re.search(r"robot fk --legs=([-\d.,]+)", page)
    assert fk_legs and np.allclose(np.array(fk_legs.group(1).split(","), float), stated_legs)
    assert json.loads(outputs["robot"][1])["limits"]["ok"]
    correction = json.loads((work / "correction.json").read_text())
    after_move = correction["alignment_after_move"]
    assert _agrees(entry, after_move["entry_error_mm"])
    assert _agrees(
        angle, _number(outputs["guide"][2], r"entry error [\d.]+ mm, angle ([\d.]+) deg")
    )
    assert correction["tool_check"]["checked"] and correction["tool_check"]["passed"]
    moved = np.abs(np.subtract(correction["correction_legs_mm"], command["legs_mm"])).max()
    assert moved < float(per_leg)
    frames, corrections = _figure(
        page,
        r"\*\*Live\*\*: (\d+) frames; the tube comes onto the plan \(`OFF_PLAN` -> `OK`\), (\d+)",
    )
    summary = json.loads((work / "live" / "summary.json").read_text())
    assert summary["frames"] == int(frames)
    assert summary["statuses_by_state"]["OK"] > 0 and summary["statuses_by_state"]["OFF_PLAN"] > 0
    assert f"{corrections} robot corrections computed" in outputs["navigate"][0]
    assert "refused" not in outputs["check"][-1]
