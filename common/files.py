"""File helpers shared by every package: atomic writes, text, JSON and CSV reading, and the
checks of single fields (numbers, required keys, look-alike names).

Nothing half-written: every output goes to a temporary file in the target folder and is
renamed into place only when complete (``os.replace`` is atomic on one file system).
"""

from __future__ import annotations

import csv
import json
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import InputError

# No field of any file the product reads is this large (mm, deg, pixels): beyond it the value
# is a corrupt or foreign file's, and would overflow the arithmetic downstream.
MAX_MAGNITUDE = 1e9
# No file of the product nests deeper than a few levels; a deeper one is hostile or foreign.
MAX_JSON_DEPTH = 64


def atomic_write(path: str | Path, write: Callable[[Any], None], binary: bool = False) -> Path:
    """Write a file through ``write(fileobj)`` into a temporary file, then rename it.

    Raises
    ------
    InputError
        If the folder does not exist or is not writable.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(str(path), "output", "an existing folder", f"no folder {folder}")
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise InputError(str(path), "output", "a writable folder", exc.strerror) from None
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": ""})) as f:
            write(f)
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def current_umask() -> int:
    """The process's file-creation mask (read by setting and restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | Path, text: str) -> Path:
    """Write a text file atomically."""
    return atomic_write(path, lambda f: f.write(text))


def write_json(path: str | Path, data: Any) -> Path:
    """Write JSON (indented, trailing newline) atomically.

    Raises
    ------
    InputError
        A NaN or an infinity in ``data``: not JSON, and no reader would take it (nothing is
        written).
    """
    try:
        text = json.dumps(data, indent=2, allow_nan=False)
    except ValueError:
        raise InputError(
            str(path), "output", "finite numbers (JSON has no NaN)", "a NaN or an infinity"
        ) from None
    return write_text(path, text + "\n")


def regular_file(path: str | Path, expected: str = "a readable file") -> Path:
    """``path`` if it is a regular file; else an InputError naming what it is (missing, a
    folder, a FIFO or a device: reading one would block or never end)."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.exists():
        what = "no such file"
    elif path.is_dir():
        what = "a folder"
    else:
        what = "a special file (FIFO, device or socket)"
    raise InputError(str(path), "file", expected, what)


def read_text(path: str | Path) -> str:
    """A text file's contents (UTF-8, a leading byte-order mark dropped: Excel's "CSV UTF-8"
    and Windows editors write one), or an InputError: missing, not a regular file,
    unreadable, or binary."""
    regular_file(path)
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(str(path), "file", "a readable file", exc.strerror) from None
    except UnicodeDecodeError:
        raise InputError(str(path), "file", "a text file (JSON or CSV)", "binary") from None


def parse_json(text: str, path: str | Path) -> Any:
    """Parsed JSON, or an InputError naming ``path`` and what is wrong: a syntax error (with
    its line), nesting deeper than :data:`MAX_JSON_DEPTH`, an integer too long to convert, or
    ``NaN``/``Infinity`` (not JSON: Python's own extension, which no product writes)."""

    def constant(name: str) -> Any:
        key, line = _locate(text, name)
        raise InputError(
            str(path), key or "JSON", "a number (JSON has no NaN or Infinity)", f"{name}{line}"
        )

    def finite(text: str) -> float:
        value = float(text)
        if not np.isfinite(value):  # 1e999: beyond a float
            raise InputError(str(path), "JSON", "numbers a float holds", text[:20])
        return value

    if not text.strip():  # an empty file (a failed save, a `touch`): say so, not "line 1"
        raise InputError(str(path), "file", "a JSON file", "an empty file")
    if _nesting_depth(text) > MAX_JSON_DEPTH:
        raise InputError(str(path), "JSON", f"at most {MAX_JSON_DEPTH} levels of nesting", "deeper")
    try:
        return json.loads(text, parse_constant=constant, parse_float=finite)
    except json.JSONDecodeError as exc:
        raise InputError(
            str(path), "JSON", "valid JSON", f"{exc.msg} at line {exc.lineno}"
        ) from None
    except InputError:
        raise
    except ValueError:  # an integer of more digits than Python converts (4300)
        raise InputError(
            str(path), "JSON", "numbers of a sensible size", "an integer of thousands of digits"
        ) from None


def _locate(text: str, token: str) -> tuple[str | None, str]:
    """The key before the first ``token`` outside strings, and `` at line N``."""
    blanked = _STRING.sub(lambda m: '"' + " " * (len(m.group()) - 2) + '"', text)
    at = re.search(rf"(?<![\w.]){re.escape(token)}(?!\w)", blanked)
    if at is None:
        return None, ""
    keys = list(_KEY.finditer(text, 0, at.start()))
    return (
        keys[-1].group(1) if keys else None
    ), f" at line {text.count(chr(10), 0, at.start()) + 1}"


def _nesting_depth(text: str) -> int:
    """How deep brackets nest in a JSON text (outside strings): checked before parsing, so a
    hostile file cannot exhaust the parser's recursion."""
    brackets = _STRING.sub("", text)
    steps = np.frombuffer(brackets.encode("ascii", "replace"), dtype=np.uint8)
    steps = np.isin(steps, _OPEN).astype(np.int64) - np.isin(steps, _CLOSE)
    return int(np.cumsum(steps).max(initial=0))


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_KEY = re.compile(r'"((?:[^"\\]|\\.)*)"\s*:')
_OPEN = np.frombuffer(b"[{", dtype=np.uint8)
_CLOSE = np.frombuffer(b"]}", dtype=np.uint8)


def read_json(path: str | Path, formats: tuple[str, ...]) -> dict[str, Any]:
    """Read a JSON object and check its ``"format"`` field.

    Parameters
    ----------
    path : str or Path
    formats : tuple of str
        Accepted values of ``"format"``, e.g. ``("stewart-robot/1",)``.

    Raises
    ------
    InputError
        Missing or unreadable file, malformed JSON, not an object, unknown format.
    """
    path = Path(path)
    text = read_text(path)
    if not text.strip():
        raise InputError(str(path), "file", f"a {' or '.join(formats)} JSON file", "an empty file")
    data = parse_json(text, path)
    if not isinstance(data, dict):
        raise InputError(str(path), "top level", "a JSON object", type(data).__name__)
    fmt = data.get("format")
    if fmt not in formats:
        raise InputError(str(path), "format", " or ".join(repr(f) for f in formats), repr(fmt))
    return data


def read_csv(path: str | Path, columns: tuple[str, ...]) -> tuple[list[str], list[list[str]]]:
    """Header and data rows of a CSV file (blank rows skipped) holding ``columns``.

    Raises
    ------
    InputError
        Unreadable or binary file, empty file, a required column missing.
    """
    path = regular_file(path, "a readable CSV file")
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = [row for row in csv.reader(f) if row and any(c.strip() for c in row)]
    except OSError as exc:
        raise InputError(str(path), "file", "a readable CSV file", exc.strerror) from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(str(path), "file", "a text CSV file", str(exc)) from None
    if not rows:
        raise InputError(str(path), "header", f"columns {','.join(columns)}", "an empty file")
    header = csv_header(rows[0], path)
    missing = [c for c in columns if c not in header]
    if missing:
        near = look_alike(missing[0], header) or ""
        raise InputError(
            str(path),
            "header",
            f"columns {','.join(columns)}",
            f"no column {missing[0]!r} in {','.join(header)}{near and f'; there is {near}'}",
        )
    return header, rows[1:]


def required(data: Any, key: str, source: str, prefix: str = "") -> Any:
    """``data[key]``, or an InputError naming ``prefix + key`` and a key that looks like it."""
    if isinstance(data, dict) and key in data:
        return data[key]
    hint = look_alike(key, list(map(str, data))) if isinstance(data, dict) else None
    raise InputError(source, prefix + key, "a value (the key is missing)", hint and f"only {hint}")


def look_alike(name: str, names: list[str]) -> str | None:
    """A name in ``names`` that looks like ``name``, and how: in other letters' case, without
    its unit, or in another unit (``x_m`` for ``x_mm``); None when none does."""
    stem, _, unit = name.rpartition("_")
    for other in names:
        if other.lower() == name.lower():
            return f"{other!r} (names are lower case)"
        if unit in ("mm", "deg") and other.lower() == stem.lower():
            return f"{other!r} (the name must give the unit, {unit})"
        if unit in ("mm", "deg") and other.lower().startswith(stem.lower() + "_"):
            return f"{other!r} (another unit? the file must give {unit})"
    return None


def csv_header(cells: list[str], path: str | Path) -> list[str]:
    """A CSV header's column names, stripped; an InputError if the columns are not separated
    by commas (a spreadsheet's regional export uses ';' and decimal commas, or tabs)."""
    if len(cells) == 1:
        for sep, name in ((";", "semicolons"), ("\t", "tabs")):
            if sep in cells[0]:
                raise InputError(
                    str(path),
                    "header",
                    "columns separated by commas, decimal points (save as plain CSV)",
                    f"columns separated by {name}",
                )
    return [c.strip() for c in cells]


def parse_number(text: str, path: str | Path, line: int, column: str) -> float:
    """A finite float from a CSV cell, or an InputError naming ``path:line`` and the column."""
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{path}:{line}", column, "a number", repr(text)) from None
    if not np.isfinite(value) or abs(value) > MAX_MAGNITUDE:
        raise InputError(f"{path}:{line}", column, "a finite number", repr(text))
    return value


def numbers(value: Any, shape: tuple[int, ...], source: str, field: str) -> np.ndarray:
    """A finite float array of the given shape, or an InputError naming the source and field
    (the one check of numeric fields, for files and for the model's own dataclasses)."""
    expected = "a number" if shape == () else f"an array of shape {list(shape)} of numbers"
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        text = repr(value)
        raise InputError(
            source, field, expected, text if len(text) <= 40 else text[:37] + "..."
        ) from None
    if array.shape != shape:
        raise InputError(source, field, expected, f"shape {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise InputError(source, field, expected + " (finite)", "NaN or inf")
    if np.any(np.abs(array) > MAX_MAGNITUDE):
        raise InputError(
            source, field, expected + f" (within +/-{MAX_MAGNITUDE:.0e})", "a value beyond it"
        )
    return array
