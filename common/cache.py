"""Disk caches that survive their own corruption.

A cache entry (a learned FK seed, a set of calibration poses, a planned phantom) is the
product's own, rebuilt from its inputs at any time. It is written atomically (a temporary file
or folder, then a rename), so a killed writer leaves the previous entry or none; if an entry
is corrupt anyway (a full disk, a copied cache, an older version's layout), reading it fails,
a one-line note says so, and it is rebuilt: a broken cache never stops a command.
"""

from __future__ import annotations

import contextlib
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def note_corrupt(path: Path, exc: BaseException) -> None:
    """The one-line note of a corrupt cache entry being rebuilt (stderr)."""
    reason = " ".join(str(exc).split())[:80] or type(exc).__name__
    print(f"note: cache entry {path} is corrupt ({reason}): rebuilding it", file=sys.stderr)


def discard(path: Path) -> None:
    """Remove a corrupt cache entry (a file or a folder the cache wrote)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            path.unlink()


def load_or_build(
    path: Path,
    load: Callable[[Path], T],
    build: Callable[[], T],
    save: Callable[[Path, T], None],
) -> T:
    """The cached value at ``path``: loaded, or (missing or corrupt) built and saved.

    ``save`` must write atomically; an unwritable cache only costs rebuilding next time.
    """
    if path.exists():
        try:
            return load(path)
        except Exception as exc:
            note_corrupt(path, exc)
            discard(path)
    value = build()
    with contextlib.suppress(OSError):
        path.parent.mkdir(parents=True, exist_ok=True)
        save(path, value)
    return value
