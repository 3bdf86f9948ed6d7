"""Errors the product raises on purpose, each with a one-line message.

Every error a user can cause (a bad file, an unreachable trajectory, a pose outside a limit)
is a :class:`SpineNavError`; the command line prints its message and exits non-zero, so a
traceback from deep inside numpy never reaches the user.
"""

from __future__ import annotations

from dataclasses import dataclass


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


class ForwardKinematicsError(SpineNavError):
    """Forward kinematics did not converge (or converged to another assembly mode)."""


@dataclass(frozen=True)
class Violation:
    """One violated limit, in report units (mm or deg, as the name's suffix says).

    Attributes
    ----------
    name : str
        Limit name, e.g. ``"leg3_stroke_mm"`` or ``"beta_deg"``.
    value : float
        The value the pose gives.
    bound : float
        The bound it crosses (the nearer end for two-sided limits).
    """

    name: str
    value: float
    bound: float

    @property
    def excess(self) -> float:
        """How far beyond the bound the value lies (positive), in the name's unit."""
        return abs(self.value - self.bound)

    def describe(self) -> str:
        """One phrase: ``leg3_stroke_mm = 34.20 beyond 30.00 by 4.20``."""
        return f"{self.name} = {self.value:.3f} beyond {self.bound:.3f} by {self.excess:.3f}"

    def to_dict(self) -> dict[str, float | str]:
        """JSON-ready form: ``{"name", "value", "bound"}``."""
        return {"name": self.name, "value": float(self.value), "bound": float(self.bound)}


class LimitError(SpineNavError):
    """A pose (or a trajectory) would violate one or more limits; nothing is commanded.

    Parameters
    ----------
    message : str
        The one-line reason.
    violations : list of Violation
        Every violated limit.
    """

    def __init__(self, message: str, violations: list[Violation]) -> None:
        super().__init__(message)
        self.violations = list(violations)


class UnreachableError(LimitError):
    """No roll about the tube axis puts the guide tube on the trajectory within every limit."""


class SafetyCheckError(SpineNavError):
    """A safety check refuses the motion (exit 3): the reference array moved since
    registration, or an input records a failed check."""
