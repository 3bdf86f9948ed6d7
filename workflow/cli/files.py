"""``spine-nav check``: files checked against their formats before they are used.

Each file's format is recognised from the table of all formats (:func:`common.formats.identify`:
its ``"format"`` field, its keys, its CSV header or its name's ending) and read by that format's
reader, which checks every field: a lab checks what the tracker, the laser tracker, the CT
pipeline or a colleague wrote before a session, one line per file.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

from common.errors import InputError, SpineNavError
from common.files import read_csv
from common.formats import all_formats, identify
from workflow.cli.registry import add_command


def cmd_check(args: argparse.Namespace) -> int:
    if args.list:
        for f in all_formats():
            print(f"{f.label} ({f.kind}): {f.holds}")
        return 0
    if not args.files:
        print("spine-nav check: give files or folders to check, or --list", file=sys.stderr)
        return 2
    paths = _paths(args.files)
    results = Counter(_check_one(path, in_folder) for path, in_folder in paths)
    failed, skipped = results["failed"], results["skipped"]
    if skipped:
        files = "1 file" if skipped == 1 else f"{skipped} files"
        files += " in the folders " + ("is" if skipped == 1 else "are")
        print(f"({files} of no format the product reads: skipped)")
    if len(paths) == skipped:  # nothing was checked: not a pass
        print(
            f"spine-nav check: {', '.join(args.files)}: no file of a format the product reads",
            file=sys.stderr,
        )
        return 2
    if failed:
        checked = len(paths) - skipped
        if checked > 1:  # one file: its own line says it all
            print(f"spine-nav check: {failed} of {checked} files refused", file=sys.stderr)
        return 2
    return 0


def _check_one(path: Path, in_folder: bool) -> str:
    """Check one file, printing its line: ``"ok"``, ``"failed"``, or ``"skipped"`` (a file
    found in a folder that is of no format the product reads)."""
    try:
        fmt = identify(path)
    except InputError as exc:
        if in_folder and exc.field == "file":  # not one of ours: a picture, a report
            return "skipped"
        print(" ".join(str(exc).split()), file=sys.stderr)
        return "failed"
    try:
        read = fmt.resolve("reader")
        if read is None:  # written by the product only: its header must hold its columns
            read_csv(path, fmt.columns)
            print(f"{path}: {fmt.label}: ok (its columns: the product writes it, not reads it)")
            return "ok"
        read(path)
    except SpineNavError as exc:
        print(" ".join(str(exc).split()), file=sys.stderr)
        return "failed"
    print(f"{path}: {fmt.label}: ok")
    return "ok"


def _paths(arguments: list[str]) -> list[tuple[Path, bool]]:
    """Each file given, and each file under each folder given (sorted), with whether it was
    found in a folder (a folder's unknown files are skipped, a named one is refused)."""
    out = []
    for arg in arguments:
        path = Path(arg)
        if path.is_dir():
            out += [(p, True) for p in sorted(path.rglob("*")) if p.is_file()]
        else:
            out.append((path, False))
    return out


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``check``."""
    p = add_command(sub, "check")
    p.add_argument(
        "files", nargs="*", help="files of any format the product reads, or folders of them"
    )
    p.add_argument("--list", action="store_true", help="list the formats and exit")
    p.set_defaults(handler=cmd_check)
