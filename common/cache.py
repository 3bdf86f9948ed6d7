"""Disk caches that survive their own corruption.

A cache entry (a learned FK seed, a set of calibration poses, a planned phantom) is the
product's own, rebuilt from its inputs at any time. It is written atomically (a temporary file
or folder, then a rename), so a killed writer leaves the previous entry or none; if an entry
is corrupt anyway (a full disk, a copied cache, an older version's layout), reading it fails,
a one-line note says so, and it is rebuilt: a broken cache never stops a command. Processes
that need the same missing entry at once (a study's workers, two test workers) build it once:
the first holds a lock on it while it builds, the others wait and read what it wrote.
"""

from __future__ import annotations

import contextlib
import fcntl
import shutil
import sys
from collections.abc import Callable, Iterator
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


@contextlib.contextmanager
def building(path: Path) -> Iterator[None]:
    """Held while the entry ``path`` is built: an exclusive lock on ``.<name>.lock`` beside it
    (released when this process ends, also when killed). Where no lock file can be made (an
    unwritable cache), nothing is held: the entry is built, as without a cache."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = open(path.parent / f".{path.name}.lock", "a")  # noqa: SIM115 (held until exit)
    except OSError:
        yield
        return
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _loaded(path: Path, load: Callable[[Path], T]) -> tuple[bool, T | None]:
    """(True, the entry) when ``path`` reads; a corrupt entry is noted and discarded."""
    if path.exists():
        try:
            return True, load(path)
        except Exception as exc:
            note_corrupt(path, exc)
            discard(path)
    return False, None


def load_or_build(
    path: Path,
    load: Callable[[Path], T],
    build: Callable[[], T],
    save: Callable[[Path, T], None],
) -> T:
    """The cached value at ``path``: loaded, or (missing or corrupt) built and saved.

    ``save`` must write atomically; an unwritable cache only costs rebuilding next time.
    Another process building the same entry is waited for, and its entry read.
    """
    found, value = _loaded(path, load)
    if found:
        return value
    with building(path):
        found, value = _loaded(path, load)  # built by another process meanwhile
        if found:
            return value
        value = build()
        with contextlib.suppress(OSError):
            path.parent.mkdir(parents=True, exist_ok=True)
            save(path, value)
    return value


FIRST_PARTY = ("common", "robot", "calibration", "navigation", "phantoms", "workflow")


def _module_file(name: str) -> Path | None:
    """The source file of a first-party module (``navigation.planning.sizing``), without importing
    it."""
    root = Path(__file__).resolve().parents[1]
    base = root.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def code_modules(roots: tuple[str, ...]) -> dict[str, Path]:
    """The first-party modules ``roots`` reach: themselves and every first-party module they
    import, transitively (imports inside functions too), each with its source file."""
    import ast

    seen: dict[str, Path] = {}
    todo = list(roots)
    while todo:
        name = todo.pop()
        path = _module_file(name)
        if name in seen or path is None:
            continue
        seen[name] = path
        for node in ast.walk(ast.parse(path.read_bytes(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            todo += [n for n in names if n.split(".")[0] in FIRST_PARTY]
    return seen


def code_fingerprint(roots: tuple[str, ...], data_files: tuple[Path, ...] = ()) -> str:
    """A hash (24 hex) of the code that computes a cached result: the source of
    :func:`code_modules` of ``roots``, and the bytes of ``data_files`` (a catalogue, say). A
    cache keyed by it is rebuilt whenever that code or data changes, with no version number to
    remember to bump."""
    import hashlib

    digest = hashlib.sha256()
    for name, path in sorted(code_modules(roots).items()):
        digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    for path in data_files:
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()[:24]
