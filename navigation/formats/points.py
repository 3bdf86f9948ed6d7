"""Named points CSV: ``name,x_mm,y_mm,z_mm`` (fiducials in ct or in ref, targets, check points)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import parse_number, read_csv, write_text
from navigation.formats import POINT_COLUMNS


def read_points(path: str | Path) -> dict[str, np.ndarray]:
    """Named points from ``name,x_mm,y_mm,z_mm``, or from a 3D Slicer point list
    (``.mrk.json`` or ``.fcsv``: the fiducials as placed on the CT in Slicer, in LPS).

    Raises
    ------
    InputError
        Missing columns, a non-number (line and column named), an empty or duplicate name.
    """
    if str(path).lower().endswith(".mrk.json"):
        from navigation.formats.slicer import load_point_markups

        return load_point_markups(path)
    if str(path).lower().endswith(".fcsv"):
        from navigation.formats.slicer import load_fcsv_points

        return load_fcsv_points(path)
    need = POINT_COLUMNS
    header, rows = read_csv(path, need)
    col = {c: header.index(c) for c in need}
    out: dict[str, np.ndarray] = {}
    for n, row in enumerate(rows, start=2):
        if len(row) < len(header):
            raise InputError(f"{path}:{n}", "row", f"{len(header)} values", str(len(row)))
        name = row[col["name"]].strip()
        if not name:
            raise InputError(f"{path}:{n}", "name", "a point name", "an empty cell")
        if name in out:
            raise InputError(f"{path}:{n}", "name", "unique point names", repr(name))
        out[name] = np.array([parse_number(row[col[c]], path, n, c) for c in need[1:]])
    return out


def write_points(path: str | Path, points: dict[str, np.ndarray]) -> Path:
    """Write named points (mm, 6 decimals) atomically."""
    rows = [",".join(POINT_COLUMNS)] + [
        f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for n, p in points.items()
    ]
    return write_text(path, "\n".join(rows) + "\n")
