"""Every file format in one table per room (``<room>/formats.py``, or the package
``<room>/formats/``): each names a reader and a writer that exist and live there, its name is
typed nowhere else, and the README's table is this table."""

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


@pytest.mark.parametrize("room", ROOMS)
def test_readers_and_writers_live_in_their_rooms_formats(room):
    import importlib

    for fmt in importlib.import_module(f"{room}.formats").FORMATS:
        for path in (fmt.reader, fmt.writer):
            module = path.partition(":")[0]
            assert not path or module == f"{room}.formats" or module.startswith(f"{room}.formats.")


def test_format_names_are_unique_and_typed_only_in_the_tables():
    names = [f.name for f in all_formats()]
    assert len(set(names)) == len(names)
    versioned = {n for n in names if VERSIONED.match(n)}
    stray = []
    for room in ("common", *ROOMS):
        for path in (ROOT / room).rglob("*.py"):
            if path.name == "formats.py" or path.parent.name == "formats":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Constant) and node.value in versioned:
                    stray.append(f"{path.relative_to(ROOT)}: {node.value}")
    assert stray == []


def test_the_readme_lists_every_format():
    readme = (ROOT / "README.md").read_text().splitlines()
    table = markdown_table()
    start = readme.index(table[0])
    assert readme[start : start + len(table)] == table, "README: paste `python -m common.formats`"


JSON_READERS = [
    f for f in all_formats() if f.kind == "json" and f.reader and VERSIONED.match(f.name)
]
CSV_READERS = [f for f in all_formats() if f.kind == "csv" and f.reader]


@pytest.mark.parametrize("fmt", JSON_READERS, ids=lambda f: f.name)
def test_every_json_reader_refuses_another_format_and_an_empty_body(tmp_path, fmt):
    from common.errors import InputError

    read = fmt.resolve("reader")
    other = tmp_path / "other.json"
    other.write_text('{"format": "something-else/1"}')
    with pytest.raises(InputError) as err:
        read(other)
    assert str(other) in str(err.value) and "format" in str(err.value)
    empty = tmp_path / "empty.json"
    empty.write_text(f'{{"format": "{fmt.name}"}}')
    with pytest.raises(InputError) as err:  # a one-line error naming the file, no traceback
        read(empty)
    assert str(empty) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("fmt", CSV_READERS, ids=lambda f: f.name.split(":")[0])
def test_every_csv_reader_refuses_another_header_and_an_empty_file(tmp_path, fmt):
    from common.errors import InputError

    read = fmt.resolve("reader")
    for text in ("", "a,b,c\n1,2,3\n"):
        path = tmp_path / "bad.csv"
        path.write_text(text)
        with pytest.raises(InputError) as err:
            read(path)
        assert str(path) in str(err.value) and "header" in str(err.value)


def test_the_screw_rows_fields_are_the_csv_contracts_columns():
    from dataclasses import fields

    from workflow.evaluation import ScrewResult
    from workflow.formats import CSV_COLUMNS

    assert tuple(f.name for f in fields(ScrewResult)) == CSV_COLUMNS
