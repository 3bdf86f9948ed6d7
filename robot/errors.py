"""The robot's errors: limits refused, FK without a solution (one-line messages).

They are :class:`common.errors.SpineNavError` like every deliberate error of the product.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.errors import SpineNavError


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
