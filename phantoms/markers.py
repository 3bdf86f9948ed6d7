"""Marker geometries (like NDI ``.rom`` definitions) and the phantom's fiducials.

They are written as ``marker-geometry/1`` files (:mod:`phantoms.formats`): marker positions in
the array's own frame. Identification of a rigid
body relies on all its inter-marker distances differing (docs/design.md section 8).
"""

from __future__ import annotations

import itertools

import numpy as np

# NDI 8700339 passive rigid body (docs/design.md section 8): distances 50-88 mm, all different.
REF_MARKERS_MM = ((0.0, 0.0, 0.0), (0.0, 28.59, 41.02), (0.0, 0.0, 88.0), (0.0, -44.32, 40.45))
# The robot's tool-interface array: another geometry (found by a seeded search), every distance
# at least 4.4 mm away from the others and from every distance of the reference array.
ROBOT_MARKERS_MM = ((0.0, 0.0, 0.0), (0.0, 0.0, 45.0), (0.0, -49.0, 129.0), (0.0, 28.0, 122.0))
SPHERE_DIAMETER_MM = 11.5
# Eight fiducials at four heights on two sides of a plate, like the phantom's plate: the layout
# registration tests and benchmarks use (mm, ct).
PLATE_FIDUCIALS_MM = (
    (62.0, -30.0, -80.0),
    (-62.0, -4.0, -74.0),
    (62.0, -4.0, -27.0),
    (-62.0, 20.0, -21.0),
    (62.0, -18.0, 27.0),
    (-62.0, -30.0, 33.0),
    (62.0, 20.0, 80.0),
    (-62.0, -18.0, 86.0),
)


def pair_distances(markers: np.ndarray) -> np.ndarray:
    """All inter-marker distances, sorted, mm."""
    m = np.asarray(markers, dtype=float)
    return np.sort(
        [np.linalg.norm(m[i] - m[j]) for i, j in itertools.combinations(range(len(m)), 2)]
    )


def fiducial_positions(spine_half_length: float, plate_y: float) -> dict[str, np.ndarray]:
    """Eight fiducial spheres on posts of different heights around the spine, ``ct`` frame (mm).

    Spread along the whole spine on both sides, at four post heights, so that they are neither
    collinear nor coplanar and surround every level (good predicted TRE, Fitzpatrick 1998).
    """
    zs = np.array([-1.0, -0.35, 0.35, 1.0]) * (spine_half_length + 10.0)
    heights = (12.0, 38.0, 24.0, 48.0)
    out = {}
    for k, (z, h) in enumerate(zip(zs, heights, strict=True)):
        out[f"F{2 * k + 1}"] = np.array([62.0, plate_y + h, z])
        out[f"F{2 * k + 2}"] = np.array([-62.0, plate_y + heights[(k + 2) % 4], z + 6.0])
    return out
