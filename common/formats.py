"""What a file format is, for the per-room format tables (``<room>/formats.py``).

Each room lists its formats beside each other in one module: the name and version (the JSON
``"format"`` field, or the CSV's header), the reader and the writer (dotted paths, resolved
only when asked, so a table never imports the heavy code it points at), and what the file
holds. :func:`all_formats` gathers every room's table; the README's format table is checked
against it by a test.
"""

from __future__ import annotations

import csv
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from fnmatch import fnmatch
from pathlib import Path

from common.errors import InputError
from common.files import csv_header, look_alike, parse_json, read_text

ROOMS = ("robot", "calibration", "navigation", "phantoms", "workflow")


@dataclass(frozen=True)
class Format:
    """One file format.

    Attributes
    ----------
    name : str
        ``"<name>/<version>"`` for JSON files (the ``"format"`` field readers check), or the
        CSV's file name and header for CSV files, or what the file is.
    kind : str
        ``"json"``, ``"csv"``, ``"mesh"`` or ``"nifti"``.
    reader, writer : str
        ``"module:function"`` (empty: the product does not read, or write, it).
    holds : str
        What the file holds, one line.
    columns : tuple of str
        How a file is recognised without a ``"format"`` field: the CSV header's required
        columns (readers check these same columns), or a JSON object's required keys.
    suffixes : tuple of str
        How a binary file is recognised: its name's endings (lower case).
    names : tuple of str
        The names the product gives such files (``fnmatch`` patterns, lower case): a file so
        named whose content fits no format (a corrupt or truncated one) is handed to this
        format's reader, which says what is wrong, rather than passed over as unknown.
    """

    name: str
    kind: str
    reader: str
    writer: str
    holds: str
    columns: tuple[str, ...] = ()
    suffixes: tuple[str, ...] = ()
    names: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        """The name without the CSV's header: ``"poses.csv"``, ``"stewart-robot/1"``."""
        return self.name.split(": ")[0]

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


def identify(path: str | Path) -> Format:
    """The format of a file: by its name's ending (meshes, volumes), its ``"format"`` field
    (versioned JSON), its keys (other JSON) or its CSV header (the format whose required
    columns it holds, the most specific first); a file whose content fits none (binary, a
    mangled header) but that bears a name the product gives one format's files
    (``measurements.csv``) is that format's, for its reader to refuse.

    Raises
    ------
    InputError
        Unreadable file, malformed JSON, an unknown ``"format"``, or no format fits.
    """
    path = Path(path)
    formats = all_formats()
    try:
        return _identify(path, formats)
    except InputError as exc:
        if exc.field != "file":
            raise
        named = [f for f in formats if any(fnmatch(path.name.lower(), n) for n in f.names)]
        if not named:
            raise
        return named[0]


def _identify(path: Path, formats: list[Format]) -> Format:
    for f in formats:
        if any(path.name.lower().endswith(s) for s in f.suffixes):
            return f
    text = read_text(path)
    if text.lstrip().startswith(("{", "[")):
        data = parse_json(text, path)
        if isinstance(data, dict) and "format" in data:
            known = [f for f in formats if f.kind == "json" and f.name == data["format"]]
            if known:
                return known[0]
            names = ", ".join(f.name for f in formats if f.kind == "json" and "/" in f.name)
            raise InputError(str(path), "format", f"one of {names}", repr(data["format"])[:40])
        keys = set(data) if isinstance(data, dict) else set()
        fits = [f for f in formats if f.kind == "json" and f.columns and set(f.columns) <= keys]
    else:
        first = next((line for line in text.splitlines() if line.strip()), "")
        try:  # the header line only: the rest is the reader's to check
            header = csv_header(next(csv.reader([first])), path) if first else []
        except csv.Error:
            header = []
        fits = [
            f for f in formats if f.kind == "csv" and f.columns and set(f.columns) <= set(header)
        ]
        if not fits:  # the format whose columns it nearly has: its reader says what is wrong
            fits = [f for f in formats if f.kind == "csv" and _resembles(f.columns, header)]
    if not fits:
        raise InputError(str(path), "file", "a file of a known format (spine-nav check --list)")
    return max(fits, key=lambda f: len(f.columns))


def _resembles(columns: tuple[str, ...], header: list[str]) -> bool:
    """Most of ``columns`` are in ``header``, as they are or looking alike (other case, unit)."""
    near = sum(c in header or look_alike(c, header) is not None for c in columns)
    return bool(columns) and near >= 0.75 * len(columns)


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
