"""Two output folders of the same command compared file by file, for a change that must not
change behaviour (the rooms' split): bytes equal once what differs between any two runs is
replaced (the folder's own path, the phantom cache's key, ISO dates); the rest listed.

    python -m benchmarks.compare_outputs BEFORE AFTER
"""

from __future__ import annotations

import re
import sys
from pathlib import Path


def normalised(text: str, root: Path) -> str:
    """``text`` with the folder's path, the cache key and ISO dates replaced."""
    text = text.replace(str(root), "OUT")
    text = re.sub(r"(phantom-[\w.-]+-)[0-9a-f]{16,}", r"\1KEY", text)
    return re.sub(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?\+00:00", "DATE", text)


def compare(before: Path, after: Path) -> tuple[list[str], list[str]]:
    """The files of ``before`` equal in ``after`` (normalised), and those that differ."""
    same, differ = [], []
    for path in sorted(p for p in before.rglob("*") if p.is_file()):
        rel = str(path.relative_to(before))
        other = after / rel
        if not other.is_file():
            differ.append(f"{rel} (missing)")
            continue
        a, b = path.read_bytes(), other.read_bytes()
        try:
            equal = a == b or normalised(a.decode(), before) == normalised(b.decode(), after)
        except UnicodeDecodeError:
            equal = False
        (same if equal else differ).append(rel)
    return same, differ


if __name__ == "__main__":
    same, differ = compare(Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve())
    print(f"{len(same)} files equal (paths, cache key, dates replaced); {len(differ)} differ:")
    print("\n".join(differ))
