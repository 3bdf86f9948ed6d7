"""``screw-catalogue/1``: the screw sizes the planner chooses from (``diameters_mm``,
``lengths_mm``, ascending; ``name``, ``source``, ``notes``: text; optional ``min_length_mm``:
the shortest screw per region, ``{"lumbar": 35, "thoracic": 25, "sacral": 35, "porcine": 20}``).
The shipped one is ``navigation/data/screw-catalogue.json``.
"""

from __future__ import annotations

from pathlib import Path

from common.errors import InputError, reported_as
from common.files import read_json
from navigation.formats import SCREW_CATALOGUE
from navigation.screws import Catalogue

DEFAULT_CATALOGUE = Path(__file__).resolve().parents[1] / "data" / "screw-catalogue.json"
# A catalogue's fields; any other is refused (a misspelt ``min_length_mm`` would be ignored and
# the planner's default minima used without a word).
FIELDS = ("format", "name", "source", "notes", "diameters_mm", "lengths_mm", "min_length_mm")


def load_catalogue(path: str | Path | None = None) -> Catalogue:
    """Read a ``screw-catalogue/1`` file (the shipped catalogue without a path).

    Raises
    ------
    InputError
        Unknown format, an unknown field (a misspelt ``min_length_mm`` or region), or sizes
        that are not ascending, positive and plausible.
    """
    if path is None:
        path = DEFAULT_CATALOGUE
    data = read_json(path, (SCREW_CATALOGUE,))
    unknown = [k for k in data if k not in FIELDS]
    if unknown:
        raise InputError(str(path), unknown[0], f"one of the fields {', '.join(FIELDS)}", "unknown")
    with reported_as(str(path)):
        return Catalogue(
            data.get("diameters_mm"),
            data.get("lengths_mm"),
            str(data.get("name", "")),
            data.get("min_length_mm"),
        )
