"""Every file format in one table per room (``<room>/formats.py``): each names a reader and a
writer that exist, its name is typed nowhere else, and the README's table is this table."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from common.formats import ROOMS, all_formats, markdown_table

ROOT = Path(__file__).resolve().parents[1]
VERSIONED = re.compile(r"^[a-z][a-z-]+/\d+$")


@pytest.mark.parametrize("fmt", all_formats(), ids=lambda f: f.name.split(":")[0])
def test_reader_and_writer_exist(fmt):
    assert fmt.kind in ("json", "csv")
    assert fmt.reader or fmt.writer
    for which in ("reader", "writer"):
        if getattr(fmt, which):
            assert callable(fmt.resolve(which)), which


def test_format_names_are_unique_and_typed_only_in_the_tables():
    names = [f.name for f in all_formats()]
    assert len(set(names)) == len(names)
    versioned = {n for n in names if VERSIONED.match(n)}
    stray = []
    for room in ("common", *ROOMS):
        for path in (ROOT / room).rglob("*.py"):
            if path.name == "formats.py":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Constant) and node.value in versioned:
                    stray.append(f"{path.relative_to(ROOT)}: {node.value}")
    assert stray == []


def test_the_readme_lists_every_format():
    readme = (ROOT / "README.md").read_text().splitlines()
    table = markdown_table()
    start = readme.index(table[0])
    assert readme[start : start + len(table)] == table
