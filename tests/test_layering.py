"""The rooms' layering (issue 13): common (errors, files, geometry) under everything, robot
next; calibration and navigation on robot
only; phantoms on robot and navigation (its simulators use the camera model); workflow on top;
nothing below workflow imports it. Every import counts, those inside functions too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "common": {"common"},
    "robot": {"robot", "common"},
    "calibration": {"calibration", "robot", "common"},
    "navigation": {"navigation", "robot", "common"},
    "phantoms": {"phantoms", "navigation", "robot", "common"},
    "workflow": {"workflow", "phantoms", "navigation", "calibration", "robot", "common"},
}


def imported_rooms(path: Path) -> set[str]:
    """First-party packages a module imports (absolute imports, at any depth)."""
    rooms = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        rooms |= {n.split(".")[0] for n in names if n.split(".")[0] in ALLOWED}
    return rooms


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_a_room_imports_only_the_rooms_below_it(room):
    wrong = {
        str(p.relative_to(ROOT)): sorted(imported_rooms(p) - ALLOWED[room])
        for p in sorted((ROOT / room).rglob("*.py"))
    }
    assert {k: v for k, v in wrong.items() if v} == {}


def test_the_check_sees_imports_inside_functions(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from workflow.cli import main\n    import phantoms.spine\n")
    assert imported_rooms(module) == {"workflow", "phantoms"}


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_the_readme_layout_names_every_module(room):
    """The README's layout row of a room names each of its modules (and subpackages), so the
    map a newcomer reads is the tree."""
    import fnmatch
    import re

    readme = (ROOT / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith(f"| `{room}/` |"))
    named = set(re.findall(r"`([^`]+)`", row))
    modules = {p.stem for p in (ROOT / room).glob("*.py") if p.stem != "__init__"} | {
        f"{p.name}/" for p in (ROOT / room).iterdir() if (p / "__init__.py").is_file()
    }
    for sub in (p for p in (ROOT / room).iterdir() if (p / "__init__.py").is_file()):
        modules |= {p.stem for p in sub.glob("*.py") if p.stem not in ("__init__", "__main__")}
    missing = {m for m in modules if not any(fnmatch.fnmatch(m, n) for n in named)}
    assert missing == set()
