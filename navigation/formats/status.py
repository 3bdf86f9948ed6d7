"""``navigation-status/1``: a live session's log, one JSON object a line (``status.jsonl``: one
status per tracker frame and watchdog tick; ``events.jsonl``: state changes, tool changes,
reference checks, corrections, transport counts), as :func:`navigation.live.watchdog.step` makes
them.

Status fields (docs/design.md section 5b): ``format``, ``time_s``, ``frame``, ``state``,
``trajectory``, ``entry_offset_mm``, ``angle_deg``, ``depth_mm``, ``pointer_to_entry_mm``,
``tools`` (per tool ``age_s`` and ``state``); unknown numbers are ``null``, never NaN. A line is
written whole (``status_line``): a session killed mid-line leaves every earlier line readable.
"""

from __future__ import annotations

import json
from pathlib import Path

from common.errors import InputError
from common.files import parse_json, read_text
from navigation.formats import NAVIGATION_STATUS
from navigation.live.watchdog import STATES, TOOLS

STATUS_KEYS = (
    "time_s",
    "frame",
    "state",
    "trajectory",
    "entry_offset_mm",
    "angle_deg",
    "depth_mm",
    "pointer_to_entry_mm",
    "tools",
)


def status_line(record: dict) -> str:
    """One log line: compact JSON, no NaN (a number the session does not know is null)."""
    try:
        return json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n"
    except ValueError:
        raise InputError("status", "numbers", "finite numbers or null", "NaN") from None


def read_status_log(path: str | Path) -> list[dict]:
    """The records of a ``status.jsonl`` or ``events.jsonl`` file, each checked.

    Raises
    ------
    InputError
        A line that is not a JSON object; a status without its fields, with an unknown state,
        a number that is not a number or null, or tools other than the session's.
    """
    source = str(path)
    out = []
    for number, line in enumerate(read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{source}:{number}"
        record = parse_json(line, where)
        if not isinstance(record, dict):
            raise InputError(where, "line", "a JSON object", type(record).__name__)
        if record.get("format") == NAVIGATION_STATUS:
            _check_status(record, where)
        elif not isinstance(record.get("event"), str):
            raise InputError(where, "format", f"{NAVIGATION_STATUS!r} or an event", "neither")
        out.append(record)
    if not out:
        raise InputError(source, "lines", "at least one status or event", "none")
    return out


def _check_status(record: dict, where: str) -> None:
    for key in STATUS_KEYS:
        if key not in record:
            raise InputError(where, key, "a value (the key is missing)")
    if record["state"] not in STATES:
        raise InputError(where, "state", f"one of {', '.join(STATES)}", repr(record["state"]))
    for key in ("time_s", "entry_offset_mm", "angle_deg", "depth_mm", "pointer_to_entry_mm"):
        value = record[key]
        if value is not None and (not isinstance(value, int | float) or isinstance(value, bool)):
            raise InputError(where, key, "a number or null", repr(value)[:40])
    tools = record["tools"]
    if not isinstance(tools, dict) or set(tools) != set(TOOLS):
        raise InputError(where, "tools", f"an object of {', '.join(TOOLS)}", repr(tools)[:40])
    for tool, value in tools.items():
        if not isinstance(value, dict) or value.get("state") not in ("OK", "STALE", "MISSING"):
            raise InputError(where, f"tools.{tool}.state", "OK, STALE or MISSING", repr(value)[:40])
