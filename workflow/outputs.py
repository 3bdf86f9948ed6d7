"""Outputs that never destroy, replace or mix anything a command did not write.

**File outputs** (:func:`check_file_output`), checked before any work: the path must not be an
existing folder, a special file (a FIFO, a device, a socket), one of the command's inputs, or
another output of the same command; an existing file is replaced only when it is empty or a
previous output of the same kind (a JSON file of the same ``"format"``, a Slicer markups file,
a meshcat page): a user's notes at that path are refused, not overwritten. The write itself is
atomic (:func:`common.files.atomic_write`).

**Folder outputs** (:func:`output_folder`): the command writes into a temporary sibling; at the
end a marker (``.spine-nav-output.json``, ``spine-nav-output/1``: the command and every file it
wrote) goes in, and the folder is swapped into place in one step (Linux ``renameat2`` with
``RENAME_EXCHANGE``, or two renames). A run that fails or is killed leaves the previous
complete output, or nothing. An existing folder is used only when it is empty, or replaced
(``--overwrite``) only when its marker says the same command wrote it and it holds nothing but
what the marker lists. Never the current folder or one that holds it, the home folder, the root,
or a folder that holds one of the inputs. Temporary siblings of runs that were killed are
recognised by their own marker (incomplete, of a dead process) and removed.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path

from common.errors import InputError, SpineNavError
from common.files import current_umask, parse_json, read_text
from navigation.formats import CARM_SHOT
from workflow.formats import read_output_marker, write_output_marker

MARKER_NAME = ".spine-nav-output.json"
TEMP_TAG = ".spine-nav-"
# An existing file larger than this is no previous output of the product's small JSON files.
MAX_RECOGNISED_BYTES = 256 * 2**20
# Kinds of file outputs that are not versioned JSON: how a previous one is recognised.
HTML_PAGE = "meshcat page"
SLICER_MARKUPS = "Slicer markups"
C_ARM_IMAGE = "C-arm shot image"  # a PNG whose carm-shot/1 JSON stands beside it
PLUS_SEQUENCE = "PLUS tracked sequence"
JSON_LINES = "JSON lines"

AT_FDCWD = -100
RENAME_EXCHANGE = 2  # linux/fs.h


def check_file_output(
    path: str | Path,
    option: str,
    kind: str,
    inputs: Mapping[str, str | Path | None] | None = None,
    others: Mapping[str, str | Path | None] | None = None,
    replace: bool = True,
) -> Path:
    """Refuse an output file that would destroy what the command did not write.

    Parameters
    ----------
    path : str or Path
        The output file.
    option : str
        Its option (``--out``), named in the error.
    kind : str
        What the command writes there: a JSON ``"format"`` (``"screw-plan/1"``),
        :data:`SLICER_MARKUPS` or :data:`HTML_PAGE`; an existing file is replaced only when it
        is empty or of this kind.
    inputs : mapping of option to path
        The command's input files (None: not given).
    others : mapping of option to path
        The command's other outputs (two outputs at one path are refused).
    replace : bool
        Whether a previous output of this kind may be replaced (False for what cannot be
        made again, a live session's recording, unless the user says ``--overwrite``).

    Raises
    ------
    InputError
        A folder, a special file, an input, another output, or a file of another kind.
    """
    path, inputs, others = Path(path), inputs or {}, others or {}
    if path.is_dir():
        raise InputError(str(path), option, "a file to write", "an existing folder")
    for other_option, other in others.items():
        if other is not None and _same_path(path, Path(other)):
            raise InputError(
                str(path), option, f"a file other than {other_option}'s", "the same path"
            )
    for input_option, given in inputs.items():  # a folder input (a DICOM series) stays as it is
        if given is not None and Path(given).is_dir() and _inside(path, Path(given)):
            raise InputError(
                str(path), option, f"a file outside the {input_option} folder", "inside it"
            )
    if not (path.exists() or path.is_symlink()):
        check_writable(path.parent, str(path), option)
        return path
    mode = path.stat().st_mode if path.exists() else 0
    if not stat.S_ISREG(mode):
        what = "a broken link" if not path.exists() else _special(mode)
        raise InputError(str(path), option, "a regular file to write (or a new one)", what)
    for input_option, given in inputs.items():
        if given is not None and Path(given).exists() and os.path.samefile(path, given):
            raise InputError(
                str(path), option, "a new file, not an input", f"the {input_option} file"
            )
    if path.stat().st_size > 0 and not _is_kind(path, kind):
        raise InputError(
            str(path),
            option,
            f"a new file, or a previous {kind} output to replace",
            "a file of something else: move it or choose another name",
        )
    if not replace and path.stat().st_size > 0:
        raise InputError(
            str(path), option, "a new file (or --overwrite to replace it)", "an earlier one"
        )
    check_writable(path.parent, str(path), option)
    return path


def check_writable(folder: Path, shown: str, option: str) -> None:
    """Refuse an output whose folder (or, not made yet, its nearest existing parent) cannot be
    written, before any work (``/proc/x``, a read-only mount): a file of our own is made there
    and removed at once (``tempfile``), the one test that a mount, a permission and an ACL all
    answer (``os.access`` says yes to root everywhere); the folder's times are put back, so a
    refusal leaves it exactly as it was."""
    existing = Path(folder).absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    before = existing.stat()
    try:
        fd, probe = tempfile.mkstemp(prefix=".spine-nav-probe-", dir=existing)
    except OSError as exc:
        raise InputError(shown, option, "a place that can be written", exc.strerror) from None
    os.close(fd)
    os.unlink(probe)
    with contextlib.suppress(OSError):  # a folder whose times we may not set keeps the new ones
        os.utime(existing, ns=(before.st_atime_ns, before.st_mtime_ns))


def check_outside(path: str | Path, option: str, folder: str | Path, folder_option: str) -> None:
    """Refuse an output file at or inside another output's folder (``--record`` inside
    ``--out``: the folder is replaced whole, and would hold a file its command did not
    write)."""
    path, folder = Path(path), Path(folder)
    if _same_path(path, folder) or _inside(path, folder):
        raise InputError(
            str(path), option, f"a file outside the {folder_option} folder", "inside it"
        )


def _inside(path: Path, folder: Path) -> bool:
    return path.resolve().parent.is_relative_to(folder.resolve())


def _same_path(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def _special(mode: int) -> str:
    for test, name in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "a special file"


def _is_kind(path: Path, kind: str) -> bool:
    """Whether the existing file ``path`` is a previous output of this kind."""
    if kind == C_ARM_IMAGE:  # ours when it is a PNG and its JSON says it is a shot
        with path.open("rb") as f:
            png = f.read(8) == b"\x89PNG\r\n\x1a\n"
        meta = path.with_suffix(".json")
        return png and meta.is_file() and _is_kind(meta, CARM_SHOT)
    if kind == PLUS_SEQUENCE:  # ours only with our mark, in the header's first lines
        from navigation.formats.plus import RECORDER_MARK

        with path.open("rb") as f:
            head = f.read(4096)
        mark = f"\n{RECORDER_MARK[0]} = {RECORDER_MARK[1]}\n".encode()
        return head.startswith(b"ObjectType") and mark in head
    if path.stat().st_size > MAX_RECOGNISED_BYTES:
        return False
    try:
        text = read_text(path)
    except InputError:  # binary (a PLUS file with images) is not one of ours
        return False
    if kind == HTML_PAGE:
        head = text.lstrip()[:200].lower()
        return head.startswith(("<!doctype html", "<html")) and "meshcat" in text
    if kind == JSON_LINES:
        lines = [line for line in text.splitlines() if line.strip()]
        try:
            return all(isinstance(parse_json(line, path), dict) for line in lines)
        except InputError:
            return False
    try:
        data = parse_json(text, path)
    except InputError:
        return False
    if not isinstance(data, dict):
        return False
    if kind == SLICER_MARKUPS:
        return "markups-schema" in str(data.get("@schema", ""))
    return data.get("format") == kind


def check_output_folder(
    out: str | Path,
    command: str,
    inputs: Mapping[str, str | Path | None] | None = None,
    overwrite: bool = False,
    option: str = "--out",
) -> Path:
    """The output folder, resolved, once it is safe to write (see the module docstring).

    Raises
    ------
    InputError
        The folder would replace, delete or mix something the command did not write.
    """
    folder, inputs = Path(out).expanduser().resolve(), inputs or {}
    cwd = Path.cwd().resolve()
    if folder == Path(folder.anchor) or folder == Path.home().resolve():
        raise InputError(str(out), option, "a folder of its own", "the root or home folder")
    if folder == cwd or folder in cwd.parents:
        raise InputError(
            str(out), option, "a folder of its own", "the current folder or one that holds it"
        )
    for input_option, given in inputs.items():
        if given is None:
            continue
        source = Path(given).expanduser().resolve()
        if source == folder or folder in source.parents:
            raise InputError(
                str(out), option, "a folder that holds no input", f"it holds {input_option}"
            )
    if folder.exists() and not folder.is_dir():
        raise InputError(str(out), option, "a folder", "an existing file")
    if folder.is_dir() and any(folder.iterdir()):
        _check_replaceable(folder, str(out), command, overwrite, option)
    check_writable(folder.parent, str(out), option)
    return folder


def _check_replaceable(folder: Path, shown: str, command: str, overwrite: bool, option: str):
    marker = folder / MARKER_NAME
    try:
        data = read_output_marker(marker) if marker.is_file() else None
    except InputError:
        data = None
    if data is None or not data["complete"]:
        raise InputError(
            shown,
            option,
            "a new or empty folder",
            f"a folder of files spine-nav {command} did not write (no marker)",
        )
    if data["command"] != command:
        raise InputError(
            shown,
            option,
            f"a new or empty folder, or a previous output of spine-nav {command}",
            f"the output of spine-nav {data['command']}",
        )
    if not overwrite:
        raise InputError(
            shown,
            option,
            "a folder that does not exist yet (or --overwrite)",
            f"a previous output of spine-nav {command}",
        )
    listed = set(data["files"]) | {MARKER_NAME}
    for path in sorted(folder.rglob("*")):
        name = path.relative_to(folder).as_posix()
        if (path.is_file() or path.is_symlink()) and name not in listed:
            raise InputError(
                shown,
                option,
                f"only files spine-nav {command} wrote, to replace",
                f"{name}, which it did not write: move it first",
            )


@contextlib.contextmanager
def output_folder(
    out: str | Path,
    command: str,
    inputs: Mapping[str, str | Path | None] | None = None,
    overwrite: bool = False,
    option: str = "--out",
) -> Iterator[Path]:
    """Build an output folder in a temporary sibling and swap it into place when complete.

    Yields the temporary folder to write into; see the module docstring for what is refused.
    The caller records final paths (``out``), never the temporary one, in what it writes.
    """
    folder = check_output_folder(out, command, inputs, overwrite, option)
    created = _make_parents(folder.parent)
    try:
        _remove_stale_temporaries(folder)
        try:
            work = Path(tempfile.mkdtemp(prefix=f".{folder.name}{TEMP_TAG}", dir=folder.parent))
        except OSError as exc:  # a read-only or virtual file system (/proc): refused at once
            raise InputError(
                str(folder), option, "a folder that can be written", exc.strerror
            ) from None
        work.chmod(0o777 & ~current_umask())  # mkdtemp makes 0700: give the folder the usual mode
    except BaseException:
        _remove_empty(created)
        raise
    try:
        write_output_marker(work / MARKER_NAME, command, [], complete=False)
        yield work
        files = [
            p.relative_to(work).as_posix()
            for p in work.rglob("*")
            if (p.is_file() or p.is_symlink()) and p.name != MARKER_NAME
        ]
        write_output_marker(work / MARKER_NAME, command, files, complete=True)
        # Checked again at the end: the folder may have changed during a long run.
        check_output_folder(out, command, inputs, overwrite, option)
        _swap_into_place(work, folder)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        _remove_empty(created)
        raise


def _make_parents(parent: Path) -> list[Path]:
    """Create the missing parent folders; the ones created, deepest first."""
    missing = []
    p = parent
    while not p.exists():
        missing.append(p)
        p = p.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(
            str(parent), "output", "a folder that can be created", exc.strerror
        ) from None
    return missing


def _remove_empty(folders: list[Path]) -> None:
    for f in folders:
        with contextlib.suppress(OSError):
            f.rmdir()


def _swap_into_place(work: Path, folder: Path) -> None:
    """Put ``work`` at ``folder`` in one step; the previous folder (if any) is removed."""
    if not folder.exists():
        try:
            work.rename(folder)
        except OSError as exc:
            raise SpineNavError(f"{folder}: could not put the output in place: {exc}") from None
        return
    if not _exchange(work, folder):
        old = Path(tempfile.mkdtemp(prefix=f".{folder.name}{TEMP_TAG}old-", dir=folder.parent))
        old.rmdir()
        folder.rename(old)
        work.rename(folder)
        work = old
    shutil.rmtree(work, ignore_errors=True)  # now the previous output (or an empty folder)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``, through ctypes: the
    standard library has no binding); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    result = renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE)
    if result == 0:
        return True
    if ctypes.get_errno() in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise SpineNavError(
        f"{b}: could not put the output in place: {os.strerror(ctypes.get_errno())}"
    )


def _remove_stale_temporaries(folder: Path) -> None:
    """Remove temporary siblings of ``folder`` left by killed runs: ours by their marker
    (incomplete), their process gone."""
    for sibling in folder.parent.glob(f".{folder.name}{TEMP_TAG}*"):
        marker = sibling / MARKER_NAME
        try:
            data = read_output_marker(marker)
        except InputError:
            continue  # not ours to remove
        if not data["complete"] and not _alive(data["pid"]):
            shutil.rmtree(sibling, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
