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


def imported_names(path: Path) -> list[str]:
    """Every absolute module name a module imports (at any depth, inside functions too)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


def imported_rooms(path: Path) -> set[str]:
    """First-party packages a module imports (absolute imports, at any depth)."""
    return {n.split(".")[0] for n in imported_names(path) if n.split(".")[0] in ALLOWED}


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
def test_the_layout_names_every_module(room):
    """The layout's row of a room (``docs/layout.md``) names each of its modules (and
    subpackages), so the map a newcomer reads is the tree."""
    import fnmatch
    import re

    readme = (ROOT / "docs" / "layout.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith(f"| `{room}/` |"))
    named = set(re.findall(r"`([^`]+)`", row))
    modules = {p.stem for p in (ROOT / room).glob("*.py") if p.stem != "__init__"} | {
        f"{p.name}/" for p in (ROOT / room).iterdir() if (p / "__init__.py").is_file()
    }
    for sub in (p for p in (ROOT / room).iterdir() if (p / "__init__.py").is_file()):
        modules |= {p.stem for p in sub.glob("*.py") if p.stem not in ("__init__", "__main__")}
    missing = {m for m in modules if not any(fnmatch.fnmatch(m, n) for n in named)}
    assert missing == set()


def imported_modules(path: Path, package: str) -> set[str]:
    """The modules of ``package`` a module imports (``package.x``), at any depth."""
    return {".".join(n.split(".")[:2]) for n in imported_names(path) if n.startswith(package + ".")}


# The sub-rooms of the two big rooms and what each may import of its room ("" is the room's
# own top level). navigation: the domain rooms stand side by side on the top level
# (tolerances, interlocks, screws, patient) and never import each other; they may read files
# through formats (a label map, the catalogue, the format names), and formats builds their
# values from files, so formats may import them: the module graph stays acyclic (below).
# workflow: the command layer (cli) stands on the study, live navigation and the review; the
# demo runs the commands as a user does, so it stands on cli.
SUB_ROOMS = {
    "navigation": {
        "": {""},
        "planning": {"planning", "formats", ""},
        "registration": {"registration", "formats", ""},
        "imaging": {"imaging", "formats", ""},
        "live": {"live", "formats", ""},
        "formats": {"formats", "planning", "registration", "imaging", "live", ""},
    },
    "workflow": {
        "": {""},
        "review": {"review", ""},
        "live": {"live", "review", ""},
        "study": {"study", ""},
        "cli": {"cli", "study", "live", "review", ""},
        "demo": {"demo", "cli", "study", "live", "review", ""},
    },
}


def sub_room(package: str, module: str) -> str:
    """The sub-room of ``package`` a dotted module name is in ("" for its top level)."""
    parts = module.split(".")
    if len(parts) > 2 and (ROOT / package / parts[1] / "__init__.py").is_file():
        return parts[1]
    return "" if not (ROOT / package / parts[1]).is_dir() else parts[1]


@pytest.mark.parametrize("package", sorted(SUB_ROOMS))
def test_a_sub_room_imports_only_what_its_row_allows(package):
    rooms = SUB_ROOMS[package]
    found = {p.name for p in (ROOT / package).iterdir() if (p / "__init__.py").is_file()}
    assert found - {"data"} == set(rooms) - {""}, "every sub-room has a row, every row a room"
    wrong = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT / package).parts
        here = rel[0] if len(rel) > 1 else ""
        reached = {
            sub_room(package, n) for n in imported_names(path) if n.startswith(package + ".")
        }
        if reached - rooms[here]:
            wrong[str(path.relative_to(ROOT))] = sorted(reached - rooms[here])
    assert wrong == {}


def test_the_sub_room_check_sees_a_wrong_import(tmp_path, monkeypatch):
    """The rule bites: a planning module that imports imaging is caught."""
    module = tmp_path / "navigation" / "planning" / "x.py"
    module.parent.mkdir(parents=True)
    module.write_text("def f():\n    from navigation.imaging.carm import CArm\n")
    names = [n for n in imported_names(module) if n.startswith("navigation.")]
    reached = {sub_room("navigation", n) for n in names}
    assert reached - SUB_ROOMS["navigation"]["planning"] == {"imaging"}


@pytest.mark.parametrize("package", ["navigation", "workflow"])
def test_a_big_rooms_modules_import_each_other_without_a_cycle(package):
    """Across the sub-rooms: every module of the room (dotted, sub-rooms included) is a node."""
    import graphlib

    def dotted(path: Path) -> str:
        rel = path.relative_to(ROOT).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        return ".".join(parts)

    nodes = {dotted(p): p for p in sorted((ROOT / package).rglob("*.py"))}
    graph = {
        name: {n for n in imported_names(path) if n in nodes} - {name}
        for name, path in nodes.items()
    }
    try:
        list(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        pytest.fail(f"import cycle in {package}: {' -> '.join(exc.args[1])}")


@pytest.mark.parametrize("room", ["robot", "calibration", "navigation", "common"])
def test_a_rooms_modules_import_each_other_without_a_cycle(room):
    """Issue 24: within a room the imports (those inside functions too) form a DAG, so each
    concept has a place below what uses it (robot: home <- kinematics <- limits <- workspace
    <- learned_seed <- fk)."""
    import graphlib

    graph = {
        f"{room}.{p.stem}": imported_modules(p, room) - {f"{room}.{p.stem}"}
        for p in sorted((ROOT / room).glob("*.py"))
        if p.stem != "__init__"
    }
    try:
        order = list(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        pytest.fail(f"import cycle in {room}: {' -> '.join(exc.args[1])}")
    if room == "robot":
        place = {m: k for k, m in enumerate(order)}
        chain = ["home", "kinematics", "limits", "workspace", "learned_seed", "fk"]
        assert [place[f"robot.{m}"] for m in chain] == sorted(place[f"robot.{m}"] for m in chain)
