"""Errors the product raises on purpose, each with a one-line message (shared by every room).

Every error a user can cause (a bad file, an unreachable trajectory, a pose outside a limit,
a failed safety check) is a :class:`SpineNavError`; the command line prints its message and
exits non-zero, so a traceback from deep inside numpy never reaches the user. The robot's own
errors (limits, FK) are in :mod:`robot.errors`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager


class SpineNavError(Exception):
    """Base class of every error the product raises deliberately."""


class InputError(SpineNavError, ValueError):
    """Bad input: names the source (file or argument), the field and what was expected.

    Parameters
    ----------
    source : str
        The file path or the command-line option the value came from.
    field : str
        The field (JSON key path, CSV column, argument) that is wrong.
    expected : str
        What the field should hold.
    got : str, optional
        A short rendering of what was found.
    """

    def __init__(self, source: str, field: str, expected: str, got: str | None = None) -> None:
        self.source = str(source)
        self.field = field
        self.expected = expected
        self.got = got
        message = f"{self.source}: {field}: expected {expected}"
        if got is not None:
            message += f", got {got}"
        super().__init__(message)

    def __reduce__(self):
        """Pickled by its fields (raised in a child process, re-raised in the parent:
        :class:`common.processes.Lanes`)."""
        return type(self), (self.source, self.field, self.expected, self.got)


class SafetyCheckError(SpineNavError):
    """A safety check refuses the motion (exit 3): the reference array moved since
    registration, or an input records a failed check."""


@contextmanager
def reported_as(
    source: str, names: Mapping[str, str] | None = None, prefix: str = ""
) -> Iterator[None]:
    """Report an in-memory object's own checks in the terms of the file it is read from.

    The model's dataclasses check their values once (``robot.model``, ``navigation.screws``)
    and raise an :class:`InputError` naming their own field; a reader builds them inside this
    block, which raises the error again naming the file (``source``) and the file's field
    (``prefix`` + ``names[field]``, or the field as it is). Errors that already name
    ``source`` pass through unchanged.
    """
    try:
        yield
    except InputError as exc:
        if exc.source == str(source):
            raise
        field = prefix + (names or {}).get(exc.field, exc.field)
        raise InputError(source, field, exc.expected, exc.got) from None
