"""The benchmarks' own tables in ``docs/results.md``, and their figures in ``docs/results.json``.

Every table a benchmark prints (:func:`benchmarks.common.print_table`) is also recorded here;
``python -m benchmarks [NAME ...]`` then writes each bench's tables into ``docs/results.md``
between ``<!-- bench: TITLE -->`` and ``<!-- /bench -->`` markers (a table not yet in the file
is appended under its last heading) and its returned figures, with the same tables, into
``docs/results.json``. ``tests/test_results.py`` reads both: a table in the page that is not
what the benchmark last printed fails the suite. Plain text in, plain text out: no library
keeps marked blocks of a Markdown file, and this is twenty lines.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_MD = ROOT / "docs" / "results.md"
RESULTS_JSON = ROOT / "docs" / "results.json"
_BLOCK = re.compile(r"<!-- bench: (?P<title>.+?) -->\n(?P<body>.*?)\n<!-- /bench -->", re.S)

# Tables printed since the last :func:`take_tables`: (title, markdown), in order.
_PRINTED: list[tuple[str, str]] = []


def record(title: str, markdown: str) -> None:
    """Keep a printed table for the results page (called by ``print_table``)."""
    _PRINTED.append((title, markdown))


def take_tables() -> dict[str, str]:
    """The tables printed since the last call, by title, and forget them."""
    tables = dict(_PRINTED)
    _PRINTED.clear()
    return tables


def blocks(text: str) -> dict[str, str]:
    """The marked tables of a results page: title -> markdown."""
    return {m["title"]: m["body"] for m in _BLOCK.finditer(text)}


def with_tables(text: str, tables: dict[str, str]) -> str:
    """``text`` with each table's block replaced, or appended at the end when new."""
    for title, markdown in tables.items():
        new = f"<!-- bench: {title} -->\n{markdown}\n<!-- /bench -->"
        pattern = re.compile(
            rf"<!-- bench: {re.escape(title)} -->\n.*?\n<!-- /bench -->", flags=re.S
        )
        if pattern.search(text):
            text = pattern.sub(lambda _m, new=new: new, text, count=1)
        else:
            text = text.rstrip("\n") + f"\n\n### {title}\n\n{new}\n"
    return text


def _plain(value):
    """A JSON-safe copy of a benchmark's figures (NaN and infinities as null)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, float | int) and not isinstance(value, bool):
        return None if not math.isfinite(value) else value
    return value if isinstance(value, str | bool) or value is None else str(value)


def save(name: str, figures: dict, tables: dict[str, str]) -> None:
    """Write bench ``name``'s tables into the page and its figures into the JSON beside it."""
    record_all = json.loads(RESULTS_JSON.read_text()) if RESULTS_JSON.exists() else {}
    record_all[name] = {
        "measured": time.strftime("%Y-%m-%d"),
        "command": f"python -m benchmarks {name}",
        "figures": _plain(figures or {}),
        "tables": tables,
    }
    RESULTS_JSON.write_text(json.dumps(record_all, indent=1, sort_keys=True) + "\n")
    RESULTS_MD.write_text(with_tables(RESULTS_MD.read_text(), tables))
