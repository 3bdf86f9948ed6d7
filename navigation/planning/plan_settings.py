"""What the planner aims for (:class:`PlanSettings`): the margin, the length rule's fraction,
the catalogue; shared by :mod:`navigation.planning.autoplan` and its first step
(:mod:`navigation.planning.pedicle_fan`)."""

from __future__ import annotations

from dataclasses import dataclass

from navigation.formats.catalogue import load_catalogue
from navigation.screws import Catalogue
from navigation.tolerances import TOL


@dataclass(frozen=True)
class PlanSettings:
    """What the planner aims for.

    Attributes
    ----------
    margin_mm : float
        Required distance from the screw surface to the cortex past the full-entry station.
    length_fraction : float
        Screw length as a fraction of the path from the entry to the anterior cortex.
    catalogue : Catalogue or None
        Screws to choose from (None: the shipped catalogue).
    """

    margin_mm: float = TOL.margin_mm
    length_fraction: float = 0.8
    catalogue: Catalogue | None = None

    def screws(self) -> Catalogue:
        return self.catalogue or load_catalogue()
