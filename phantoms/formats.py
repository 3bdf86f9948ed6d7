"""The phantom room's file formats (see :mod:`common.formats`)."""

from __future__ import annotations

from common.formats import Format

PHANTOM_TRUTH = "phantom-truth/1"
MARKER_GEOMETRY = "marker-geometry/1"

FORMATS = [
    Format(
        PHANTOM_TRUTH,
        "json",
        "",
        "phantoms.spine:write_phantom",
        "the phantom's ground truth: levels, pedicles, fiducials, the reference array",
    ),
    Format(
        MARKER_GEOMETRY,
        "json",
        "",
        "phantoms.markers:geometry_dict",
        "a marker array's sphere centres and diameter",
    ),
]
