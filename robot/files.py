"""File helpers shared by every package: atomic writes and versioned JSON reading.

Nothing half-written: every output goes to a temporary file in the target folder and is
renamed into place only when complete (``os.replace`` is atomic on one file system).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from robot.errors import InputError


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
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | Path, text: str) -> Path:
    """Write a text file atomically."""
    return atomic_write(path, lambda f: f.write(text))


def write_json(path: str | Path, data: Any) -> Path:
    """Write JSON (indented, trailing newline) atomically."""
    return write_text(path, json.dumps(data, indent=2) + "\n")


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
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(str(path), "file", "a readable file", exc.strerror) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(
            str(path), "JSON", "valid JSON", f"{exc.msg} at line {exc.lineno}"
        ) from None
    if not isinstance(data, dict):
        raise InputError(str(path), "top level", "a JSON object", type(data).__name__)
    fmt = data.get("format")
    if fmt not in formats:
        raise InputError(str(path), "format", " or ".join(repr(f) for f in formats), repr(fmt))
    return data
