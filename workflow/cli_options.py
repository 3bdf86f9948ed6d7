"""Option checks the command groups share."""

from __future__ import annotations

from robot.errors import InputError


def both_or_neither(first: object, second: object, options: str, expected: str) -> bool:
    """True when both options of a pair are given, False when neither is; an InputError
    (``options``: expected ``expected``, got one missing) when only one is."""
    if bool(first) != bool(second):
        raise InputError(options, "options", expected, "one missing")
    return bool(first)
