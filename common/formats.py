"""What a file format is, for the per-room format tables (``<room>/formats.py``).

Each room lists its formats beside each other in one module: the name and version (the JSON
``"format"`` field, or the CSV's header), the reader and the writer (dotted paths, resolved
only when asked, so a table never imports the heavy code it points at), and what the file
holds. :func:`all_formats` gathers every room's table; the README's format table is checked
against it by a test.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

ROOMS = ("robot", "calibration", "navigation", "phantoms", "workflow")


@dataclass(frozen=True)
class Format:
    """One file format.

    Attributes
    ----------
    name : str
        ``"<name>/<version>"`` for JSON files (the ``"format"`` field readers check), or the
        CSV's file name and header for CSV files.
    kind : str
        ``"json"`` or ``"csv"``.
    reader, writer : str
        ``"module:function"`` (empty: the product does not read, or write, it).
    holds : str
        What the file holds, one line.
    """

    name: str
    kind: str
    reader: str
    writer: str
    holds: str

    def resolve(self, which: str) -> Callable | None:
        """The reader or the writer (``which``: "reader" or "writer") as a function."""
        path = getattr(self, which)
        if not path:
            return None
        module, _, function = path.partition(":")
        return getattr(importlib.import_module(module), function)


def all_formats() -> list[Format]:
    """Every room's formats, rooms in layer order."""
    out: list[Format] = []
    for room in ROOMS:
        out += importlib.import_module(f"{room}.formats").FORMATS
    return out


def markdown_table() -> list[str]:
    """The README's table of formats."""
    rows = ["| format | kind | read by | written by | holds |", "|---|---|---|---|---|"]
    for f in all_formats():
        rows.append(
            f"| `{f.name}` | {f.kind} | {f'`{f.reader}`' if f.reader else '-'} | "
            f"{f'`{f.writer}`' if f.writer else '-'} | {f.holds} |"
        )
    return rows


if __name__ == "__main__":  # python -m common.formats: the table for the README
    print("\n".join(markdown_table()))
