"""Screws, the screw catalogue and planned trajectories.

A trajectory is an entry point and a target point in ``ct`` (mm) plus a screw. The catalogue
the planner chooses from is data, ``screw-catalogue/1`` JSON (``diameters_mm``,
``lengths_mm``): the shipped one (``navigation/data/screw-catalogue.json``) holds 3.5-8.5 mm
diameters in 0.5 mm steps and 20-60 mm lengths in 5 mm steps, like common thoracolumbar
pedicle-screw sets (porcine lumbar screws are 4.0-5.0 mm x 30 mm, human lumbar 6.0-7.5 mm x
40-55 mm); ``spine-nav plan --catalogue FILE`` replaces it. A screw in a plan file needs only a
plausible size (2-12 mm x 10-120 mm): a plan made with another catalogue still reads. The
files are read and written in :mod:`navigation.formats.plan` and
:mod:`navigation.formats.catalogue`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.errors import InputError
from common.files import numbers

DIAMETER_RANGE_MM = (2.0, 12.0)
# The regions a catalogue's ``min_length_mm`` may name (navigation.planning.levels's regions and the
# porcine entry): a misspelt one would be ignored, the planner's default used unsaid.
MIN_LENGTH_REGIONS = ("cervical", "thoracic", "lumbar", "sacral", "porcine")
LENGTH_RANGE_MM = (10.0, 120.0)


@dataclass(frozen=True)
class Screw:
    """A screw, mm."""

    diameter_mm: float
    length_mm: float

    def __post_init__(self) -> None:
        for key, (lo, hi) in (("diameter_mm", DIAMETER_RANGE_MM), ("length_mm", LENGTH_RANGE_MM)):
            value = getattr(self, key)
            if not (isinstance(value, int | float) and lo <= value <= hi):
                raise InputError("screw", key, f"a size from {lo:g} to {hi:g} mm", str(value))

    @property
    def name(self) -> str:
        return f"{self.diameter_mm:.1f} x {self.length_mm:.0f} mm"


@dataclass(frozen=True)
class Catalogue:
    """The screws the planner may choose: every diameter with every length (mm, ascending)."""

    diameters_mm: tuple[float, ...]
    lengths_mm: tuple[float, ...]
    name: str = ""
    # The shortest screw per region (``lumbar``, ``thoracic``, ``sacral``, ``porcine``), mm;
    # None: the planner's defaults (:data:`navigation.planning.sizing.DEFAULT_LEVEL_MIN_MM`).
    min_length_mm: dict | None = None

    def __post_init__(self) -> None:
        for key, (lo, hi) in (("diameters_mm", DIAMETER_RANGE_MM), ("lengths_mm", LENGTH_RANGE_MM)):
            values = getattr(self, key)
            ok = isinstance(values, list | tuple) and len(values) > 0
            ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
            if (
                not ok
                or not all(lo <= v <= hi for v in values)
                or sorted(set(values)) != list(values)
            ):
                raise InputError(
                    "screw catalogue",
                    key,
                    f"an ascending list of sizes from {lo:g} to {hi:g} mm",
                    repr(values)[:60],
                )
            object.__setattr__(self, key, tuple(float(v) for v in values))
        minima = self.min_length_mm
        if minima is not None:
            ok = isinstance(minima, dict) and all(
                isinstance(k, str)
                and isinstance(v, int | float)
                and not isinstance(v, bool)
                and LENGTH_RANGE_MM[0] <= v <= LENGTH_RANGE_MM[1]
                for k, v in minima.items()
            )
            if not ok:
                raise InputError(
                    "screw catalogue",
                    "min_length_mm",
                    'a map of region to a length in mm, e.g. {"lumbar": 35}',
                    repr(minima)[:60],
                )
            unknown = [k for k in minima if k not in MIN_LENGTH_REGIONS]
            if unknown:
                raise InputError(
                    "screw catalogue",
                    f"min_length_mm.{unknown[0]}",
                    f"a region: one of {', '.join(MIN_LENGTH_REGIONS)}",
                    repr(unknown[0]),
                )
            object.__setattr__(self, "min_length_mm", {k: float(v) for k, v in minima.items()})

    def largest_diameter(self, limit_mm: float) -> float | None:
        """The largest diameter not above ``limit_mm``, or None."""
        fitting = [d for d in self.diameters_mm if d <= limit_mm + 1e-9]
        return max(fitting) if fitting else None

    def longest_length(self, limit_mm: float) -> float | None:
        """The longest length not above ``limit_mm``, or None."""
        fitting = [n for n in self.lengths_mm if n <= limit_mm + 1e-9]
        return max(fitting) if fitting else None

    def nearest_length(self, length_mm: float) -> float:
        return min(self.lengths_mm, key=lambda n: abs(n - length_mm))


@dataclass(frozen=True)
class Trajectory:
    """A planned screw: entry and target in ``ct`` (mm) and the screw.

    Attributes
    ----------
    name : str
        E.g. ``"L3 left"``.
    entry_ct, target_ct : (3,) ndarray
        Entry on the posterior cortex and screw tip target, mm.
    screw : Screw
    info : dict
        What planning measured (isthmus width, margins, grade, warnings).
    """

    name: str
    entry_ct: np.ndarray
    target_ct: np.ndarray
    screw: Screw
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ("entry_ct", "target_ct"):
            object.__setattr__(self, key, numbers(getattr(self, key), (3,), "trajectory", key))
        if np.linalg.norm(self.target_ct - self.entry_ct) < 1.0:
            raise InputError(
                "trajectory",
                "target",
                "a target at least 1 mm from the entry",
                f"{np.linalg.norm(self.target_ct - self.entry_ct):.3g} mm",
            )

    @property
    def direction(self) -> np.ndarray:
        """Unit insertion direction, ct."""
        d = self.target_ct - self.entry_ct
        return d / np.linalg.norm(d)

    @property
    def tip_ct(self) -> np.ndarray:
        """Where the screw tip ends: the entry plus the screw length along the direction."""
        return self.entry_ct + self.screw.length_mm * self.direction
