"""3D Slicer markups (``.mrk.json``, schema v1.0.3): one Line markup per screw, and point
lists (``Fiducial``) as Slicer saves the fiducials placed on a CT, in ``.mrk.json`` or in
Slicer's older point-list CSV (``.fcsv``).

Export writes entry and target control points in LPS (the ct frame) or RAS (x and y negated),
stating the ``coordinateSystem``; import reads both. Files are validated against the schema
shipped in ``navigation/data`` (a copy of Slicer's ``markups-v1.0.3-schema.json``).
"""

from __future__ import annotations

import csv
import json
from functools import lru_cache
from pathlib import Path

import jsonschema
import numpy as np

from common.errors import InputError
from common.files import numbers, parse_json, parse_number, read_text, write_json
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


def _document(path: Path) -> dict:
    """A markups file's JSON, validated against Slicer's schema."""
    doc = parse_json(read_text(path), path)
    try:
        jsonschema.validate(doc, schema())
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "top level"
        raise InputError(
            str(path), where, "a Slicer markups v1.0.3 document", exc.message[:80]
        ) from None
    return doc


def _to_lps(path: Path, k: int, markup: dict) -> np.ndarray:
    """The factor (3,) that takes this markup's positions to LPS (ct)."""
    system = markup.get("coordinateSystem", "LPS")
    if system not in ("LPS", "RAS"):
        raise InputError(str(path), f"markups[{k}].coordinateSystem", "LPS or RAS", system)
    if markup.get("coordinateUnits", "mm") != "mm":
        raise InputError(
            str(path), f"markups[{k}].coordinateUnits", "mm", markup.get("coordinateUnits")
        )
    return LPS_TO_RAS if system == "RAS" else np.ones(3)


def save_point_markups(
    points: dict[str, np.ndarray], path: str | Path, coordinate_system: str = "LPS"
) -> Path:
    """Write named points (LPS, mm) as a Slicer point list (``.mrk.json``) atomically."""
    if coordinate_system not in ("LPS", "RAS"):
        raise InputError("slicer export", "coordinateSystem", "LPS or RAS", coordinate_system)
    flip = LPS_TO_RAS if coordinate_system == "RAS" else np.ones(3)
    control = [
        {
            "id": str(k + 1),
            "label": name,
            "description": "",
            "associatedNodeID": "",
            "position": (np.asarray(p, float) * flip).tolist(),
            "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True,
            "locked": False,
            "visibility": True,
            "positionStatus": "defined",
        }
        for k, (name, p) in enumerate(points.items())
    ]
    markup = {
        "type": "Fiducial",
        "coordinateSystem": coordinate_system,
        "coordinateUnits": "mm",
        "locked": False,
        "fixedNumberOfControlPoints": False,
        "labelFormat": "%N-%d",
        "lastUsedControlPointNumber": len(control),
        "controlPoints": control,
        "measurements": [],
    }
    doc = {"@schema": SCHEMA_URL, "markups": [markup]}
    jsonschema.validate(doc, schema())
    return write_json(path, doc)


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
    doc = _document(path)
    out = []
    for k, m in enumerate(doc["markups"]):
        if m.get("type") != "Line":
            continue
        flip = _to_lps(path, k, m)
        points = m.get("controlPoints", [])
        if len(points) != 2:
            raise InputError(
                str(path),
                f"markups[{k}].controlPoints",
                "2 points (entry, target)",
                str(len(points)),
            )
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
                {"planned_by": "slicer", "coordinateSystem": m.get("coordinateSystem", "LPS")},
            )
        )
    if not out:
        raise InputError(str(path), "markups", "at least one Line markup", "none")
    return out


def load_point_markups(path: str | Path) -> dict[str, np.ndarray]:
    """Named points (mm, LPS: the ct frame) from Slicer point-list markups (``Fiducial``),
    as Slicer saves the fiducials a user placed on a CT; RAS converted where stated.

    A control point is named by its ``label``; points not placed (``positionStatus`` other
    than ``defined``) are refused, not dropped, since a fiducial the user meant to place is
    missing.

    Raises
    ------
    InputError
        A schema violation, no point list, an unplaced or unnamed point, a name twice.
    """
    path = Path(path)
    doc = _document(path)
    out: dict[str, np.ndarray] = {}
    lists = [(k, m) for k, m in enumerate(doc["markups"]) if m.get("type") == "Fiducial"]
    if not lists:
        raise InputError(str(path), "markups", "a point list (type Fiducial)", "none")
    for k, m in lists:
        flip = _to_lps(path, k, m)
        for i, cp in enumerate(m.get("controlPoints", [])):
            where = f"markups[{k}].controlPoints[{i}]"
            name = str(cp.get("label", "")).strip()
            if not name:
                raise InputError(str(path), f"{where}.label", "a point name", "an empty label")
            if name in out:
                raise InputError(str(path), f"{where}.label", "unique point names", repr(name))
            status = cp.get("positionStatus", "defined")
            if status != "defined":
                raise InputError(str(path), f"{where}.positionStatus", "defined", status)
            out[name] = numbers(cp.get("position"), (3,), str(path), f"{where}.position") * flip
    if not out:
        raise InputError(str(path), "markups", "at least one placed point", "none")
    return out


FCSV_COLUMNS = ("id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label")
# What a ``# CoordinateSystem =`` line says: a name, or (Slicer before 4.11) its number.
FCSV_SYSTEMS = {"RAS": "RAS", "0": "RAS", "LPS": "LPS", "1": "LPS"}


def load_fcsv_points(path: str | Path) -> dict[str, np.ndarray]:
    """Named points (mm, LPS: the ct frame) from a Slicer point list in ``.fcsv``.

    The ``# CoordinateSystem =`` comment says LPS or RAS (``1``/``0`` before Slicer 4.11;
    without one, RAS, as those versions wrote); ``# columns =`` names the columns (without
    one, Slicer's own order). Each row's ``label`` names its point. Python's csv module reads
    the rows: Slicer quotes a label holding a comma.

    Raises
    ------
    InputError
        An unknown coordinate system, a column missing, a non-number (line and column
        named), an empty or duplicate label, no points.
    """
    path = Path(path)
    lines = read_text(path).splitlines()
    system, columns = "RAS", list(FCSV_COLUMNS)
    rows = []
    for number, line in enumerate(lines, start=1):
        if line.startswith("#"):
            key, _, value = (part.strip() for part in line[1:].partition("="))
            if key == "CoordinateSystem":
                if value not in FCSV_SYSTEMS:
                    raise InputError(str(path), "CoordinateSystem", "LPS, RAS, 0 or 1", value)
                system = FCSV_SYSTEMS[value]
            elif key == "columns":
                columns = [c.strip() for c in value.split(",")]
        elif line.strip():
            rows.append((number, line))
    missing = [c for c in ("x", "y", "z", "label") if c not in columns]
    if missing:
        raise InputError(str(path), "columns", "x, y, z and label", f"no {', '.join(missing)}")
    flip = LPS_TO_RAS if system == "RAS" else np.ones(3)
    out: dict[str, np.ndarray] = {}
    for number, line in rows:
        where = f"{path}:{number}"
        try:  # one point a line: a label's quotes open and close on it
            row = next(csv.reader([line], strict=True))
        except csv.Error as exc:
            raise InputError(where, "row", "one point a line, quotes closed", str(exc)) from None
        if len(row) < len(columns):
            raise InputError(where, "row", f"{len(columns)} values", str(len(row)))
        cell = dict(zip(columns, row, strict=False))
        name = cell["label"].strip()
        if not name:
            raise InputError(where, "label", "a point name", "an empty cell")
        if name in out:
            raise InputError(where, "label", "unique point names", repr(name))
        out[name] = np.array([parse_number(cell[c], path, number, c) for c in "xyz"]) * flip
    if not out:
        raise InputError(str(path), "points", "at least one point", "none")
    return out


def read_markups_file(path: str | Path) -> list[Trajectory] | dict[str, np.ndarray]:
    """A markups file of either kind the product reads: Lines (a plan) or a point list
    (``.mrk.json``, or ``.fcsv``)."""
    if str(path).lower().endswith(".fcsv"):
        return load_fcsv_points(path)
    doc = _document(Path(path))
    kinds = {m.get("type") for m in doc["markups"]}
    return load_markups(path) if "Line" in kinds else load_point_markups(path)


def _screw_from(description: str, length: float, default_diameter: float) -> Screw:
    parts = description.replace("screw", "").replace("mm", "").split("x")
    try:
        return Screw(float(parts[0]), float(parts[1]))
    except (ValueError, IndexError, InputError):
        catalogue = load_catalogue()
        diameter = catalogue.largest_diameter(default_diameter) or catalogue.diameters_mm[0]
        return Screw(diameter, catalogue.nearest_length(length))
