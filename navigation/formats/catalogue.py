"""``screw-catalogue/1``: the screw sizes the planner chooses from (``diameters_mm``,
``lengths_mm``, ascending; ``name``; optional ``min_length_mm``: the shortest screw per
region, ``{"lumbar": 35, "thoracic": 25, "sacral": 35, "porcine": 20}``).
The shipped one is ``navigation/data/screw-catalogue.json``.
"""

from __future__ import annotations

from pathlib import Path

from common.errors import reported_as
from common.files import read_json
from navigation.formats import SCREW_CATALOGUE
from navigation.screws import Catalogue

DEFAULT_CATALOGUE = Path(__file__).resolve().parents[1] / "data" / "screw-catalogue.json"


def load_catalogue(path: str | Path | None = None) -> Catalogue:
    """Read a ``screw-catalogue/1`` file (the shipped catalogue without a path).

    Raises
    ------
    InputError
        Unknown format, or sizes that are not ascending, positive and plausible.
    """
    if path is None:
        path = DEFAULT_CATALOGUE
    data = read_json(path, (SCREW_CATALOGUE,))
    with reported_as(str(path)):
        return Catalogue(
            data.get("diameters_mm"),
            data.get("lengths_mm"),
            str(data.get("name", "")),
            data.get("min_length_mm"),
        )
