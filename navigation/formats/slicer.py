"""3D Slicer markups (``.mrk.json``, schema v1.0.3): one Line markup per screw.

Export writes entry and target control points in LPS (the ct frame) or RAS (x and y negated),
stating the ``coordinateSystem``; import reads both. Files are validated against the schema
shipped in ``navigation/data`` (a copy of Slicer's ``markups-v1.0.3-schema.json``).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import jsonschema
import numpy as np

from common.errors import InputError
from common.files import numbers, parse_json, read_text, write_json
from navigation.formats.catalogue import load_catalogue
from navigation.screws import Screw, Trajectory

SCHEMA_URL = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)
LPS_TO_RAS = np.array([-1.0, -1.0, 1.0])


@lru_cache(maxsize=1)
def schema() -> dict:
    """Slicer's markups schema v1.0.3."""
    return json.loads(
        (Path(__file__).parents[1] / "data" / "slicer-markups-schema-v1.0.3.json").read_text()
    )


def to_markups(trajectories: list[Trajectory], coordinate_system: str = "LPS") -> dict:
    """The markups JSON object for a plan."""
    if coordinate_system not in ("LPS", "RAS"):
        raise InputError("slicer export", "coordinateSystem", "LPS or RAS", coordinate_system)
    flip = LPS_TO_RAS if coordinate_system == "RAS" else np.ones(3)
    markups = []
    for t in trajectories:
        markups.append(
            {
                "type": "Line",
                "name": t.name,
                "coordinateSystem": coordinate_system,
                "coordinateUnits": "mm",
                "locked": False,
                "fixedNumberOfControlPoints": True,
                "labelFormat": "%N-%d",
                "controlPoints": [
                    {
                        "id": "1",
                        "label": "entry",
                        "description": f"screw {t.screw.name}",
                        "position": (t.entry_ct * flip).tolist(),
                        "positionStatus": "defined",
                    },
                    {
                        "id": "2",
                        "label": "target",
                        "description": f"screw {t.screw.name}",
                        "position": (t.target_ct * flip).tolist(),
                        "positionStatus": "defined",
                    },
                ],
                "measurements": [
                    {
                        "name": "length",
                        "enabled": True,
                        "value": float(np.linalg.norm(t.target_ct - t.entry_ct)),
                        "units": "mm",
                    }
                ],
            }
        )
    doc = {"@schema": SCHEMA_URL, "markups": markups}
    jsonschema.validate(doc, schema())
    return doc


def save_markups(
    trajectories: list[Trajectory], path: str | Path, coordinate_system: str = "LPS"
) -> Path:
    """Write a ``.mrk.json`` file atomically."""
    return write_json(path, to_markups(trajectories, coordinate_system))


def load_markups(path: str | Path, default_diameter_mm: float = 5.0) -> list[Trajectory]:
    """Read Line markups as trajectories in LPS (ct), converting from RAS where stated.

    The screw is parsed from the control point description (``screw 5.0 x 30 mm``) when the
    file came from spine-nav; otherwise the catalogue screw nearest the line's length.

    Raises
    ------
    InputError
        Unreadable JSON, a schema violation, a Line without two control points, an unknown
        coordinate system.
    """
    path = Path(path)
    doc = parse_json(read_text(path), path)
    try:
        jsonschema.validate(doc, schema())
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "top level"
        raise InputError(
            str(path), where, "a Slicer markups v1.0.3 document", exc.message[:80]
        ) from None
    out = []
    for k, m in enumerate(doc["markups"]):
        if m.get("type") != "Line":
            continue
        system = m.get("coordinateSystem", "LPS")
        if system not in ("LPS", "RAS"):
            raise InputError(str(path), f"markups[{k}].coordinateSystem", "LPS or RAS", system)
        points = m.get("controlPoints", [])
        if len(points) != 2:
            raise InputError(
                str(path),
                f"markups[{k}].controlPoints",
                "2 points (entry, target)",
                str(len(points)),
            )
        flip = LPS_TO_RAS if system == "RAS" else np.ones(3)
        entry, target = (
            numbers(
                points[i].get("position"),
                (3,),
                str(path),
                f"markups[{k}].controlPoints[{i}].position",
            )
            * flip
            for i in (0, 1)
        )
        screw = _screw_from(
            points[0].get("description", ""), np.linalg.norm(target - entry), default_diameter_mm
        )
        out.append(
            Trajectory(
                m.get("name", f"line {k + 1}"),
                entry,
                target,
                screw,
                {"planned_by": "slicer", "coordinateSystem": system},
            )
        )
    if not out:
        raise InputError(str(path), "markups", "at least one Line markup", "none")
    return out


def _screw_from(description: str, length: float, default_diameter: float) -> Screw:
    parts = description.replace("screw", "").replace("mm", "").split("x")
    try:
        return Screw(float(parts[0]), float(parts[1]))
    except (ValueError, IndexError, InputError):
        catalogue = load_catalogue()
        diameter = catalogue.largest_diameter(default_diameter) or catalogue.diameters_mm[0]
        return Screw(diameter, catalogue.nearest_length(length))
