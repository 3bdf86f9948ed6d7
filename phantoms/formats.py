"""The phantom room's file formats (see :mod:`common.formats`), side by side.

- ``phantom-truth/1`` (``truth.json`` of a phantom folder): the ground truth of the synthetic
  spine: per level its pose ``T_ct_level``, pedicles (isthmus, corridor) and canal; the
  fiducial sphere centres; the reference array's pose ``ref.T_ct_ref``; the base plate.
- ``marker-geometry/1``: a marker array's sphere centres in its own frame and their diameter
  (like an NDI ``.rom`` definition).

The phantom folder itself (meshes, these files, ``fiducials_ct.csv``) is written by
:func:`phantoms.spine.write_phantom`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.errors import InputError
from common.files import numbers, read_json, write_json
from common.formats import Format

PHANTOM_TRUTH = "phantom-truth/1"
MARKER_GEOMETRY = "marker-geometry/1"

FORMATS = [
    Format(
        PHANTOM_TRUTH,
        "json",
        "phantoms.formats:read_truth",
        "phantoms.formats:write_truth",
        "the phantom's ground truth: levels, pedicles, fiducials, the reference array",
        names=("truth.json",),
    ),
    Format(
        MARKER_GEOMETRY,
        "json",
        "phantoms.formats:read_marker_geometry",
        "phantoms.formats:write_marker_geometry",
        "a marker array's sphere centres and diameter",
        names=("*_geometry.json",),
    ),
]


def write_truth(path: str | Path, truth: dict[str, Any]) -> Path:
    """Write a phantom's ``phantom-truth/1`` object atomically (it carries its ``format``)."""
    if truth.get("format") != PHANTOM_TRUTH:
        raise InputError(str(path), "format", repr(PHANTOM_TRUTH), repr(truth.get("format")))
    return write_json(path, truth)


def read_truth(path: str | Path) -> dict[str, Any]:
    """A ``phantom-truth/1`` file, with the fields the product uses checked.

    Raises
    ------
    InputError
        Unknown format; a level without its name, 4x4 pose or pedicles; a fiducial without its
        name and centre; no reference array pose.
    """
    source = str(path)
    truth = read_json(path, (PHANTOM_TRUTH,))
    levels = truth.get("levels")
    if not isinstance(levels, list) or not levels:
        raise InputError(source, "levels", "a non-empty list of levels", repr(levels)[:40])
    for k, level in enumerate(levels):
        if not isinstance(level, dict) or not isinstance(level.get("level"), str):
            raise InputError(source, f"levels[{k}].level", "a level name", repr(level)[:40])
        numbers(level.get("T_ct_level"), (4, 4), source, f"levels[{k}].T_ct_level")
        pedicles = level.get("pedicles")
        if not isinstance(pedicles, list):
            raise InputError(source, f"levels[{k}].pedicles", "a list of pedicles")
        for j, ped in enumerate(pedicles):
            field = f"levels[{k}].pedicles[{j}]"
            if not isinstance(ped, dict) or ped.get("side") not in ("left", "right"):
                raise InputError(source, f"{field}.side", "left or right", repr(ped)[:40])
            numbers(ped.get("isthmus_center_mm"), (3,), source, f"{field}.isthmus_center_mm")
            width = numbers(ped.get("isthmus_width_mm"), (), source, f"{field}.isthmus_width_mm")
            if not width > 0:
                raise InputError(source, f"{field}.isthmus_width_mm", "a width > 0 mm", str(width))
    fiducials = truth.get("fiducials")
    if not isinstance(fiducials, list):
        raise InputError(source, "fiducials", "a list of {name, center_mm}", repr(fiducials)[:40])
    for k, fid in enumerate(fiducials):
        if not isinstance(fid, dict) or not isinstance(fid.get("name"), str):
            raise InputError(source, f"fiducials[{k}].name", "a fiducial name", repr(fid)[:40])
        numbers(fid.get("center_mm"), (3,), source, f"fiducials[{k}].center_mm")
    ref = truth.get("ref")
    numbers(ref.get("T_ct_ref") if isinstance(ref, dict) else None, (4, 4), source, "ref.T_ct_ref")
    return truth


def marker_geometry_dict(name: str, markers_mm: Any, sphere_diameter_mm: float) -> dict:
    """A ``marker-geometry/1`` JSON object (markers (N, 3) in the array's frame, mm)."""
    return {
        "format": MARKER_GEOMETRY,
        "name": name,
        "markers_mm": [list(m) for m in markers_mm],
        "sphere_diameter_mm": sphere_diameter_mm,
    }


def write_marker_geometry(
    path: str | Path, name: str, markers_mm: Any, sphere_diameter_mm: float
) -> Path:
    """Write a ``marker-geometry/1`` file atomically."""
    return write_json(path, marker_geometry_dict(name, markers_mm, sphere_diameter_mm))


def read_marker_geometry(path: str | Path) -> tuple[np.ndarray, float]:
    """The sphere centres (N, 3) in the array's frame (mm) and their diameter (mm).

    Raises
    ------
    InputError
        Unknown format, fewer than 3 markers, a non-positive diameter.
    """
    source = str(path)
    data = read_json(path, (MARKER_GEOMETRY,))
    raw = data.get("markers_mm")
    count = len(raw) if isinstance(raw, list) and len(raw) >= 3 else 3
    markers = numbers(raw, (count, 3), source, "markers_mm")
    diameter = float(numbers(data.get("sphere_diameter_mm"), (), source, "sphere_diameter_mm"))
    if not diameter > 0:
        raise InputError(source, "sphere_diameter_mm", "a positive diameter", f"{diameter:g}")
    return markers, diameter
