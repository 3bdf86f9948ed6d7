"""ISO 9283 pose accuracy (AP) and pose repeatability (RP) of the tool point.

The test poses lie in a cube in the workspace (ISO 9283 section 6.2): P1 at its centre, P2-P5
on its diagonal plane at 80 % of the way from the centre to the four corners of that plane.
Each is reached ``cycles`` times (30 in the standard). With ``x_j`` the attained positions of
one pose, ``x_bar`` their mean and ``x_c`` the commanded position (ISO 9283 sections 7.2.1,
7.2.2):

    AP = |x_bar - x_c|,   RP = l_bar + 3 S_l,   l_j = |x_j - x_bar|,
    S_l = sqrt(sum (l_j - l_bar)^2 / (n - 1)).
"""

from __future__ import annotations

import numpy as np

ISO_CYCLES = 30


def cube_points(half_side_mm: float) -> np.ndarray:
    """The five ISO test positions (5, 3) relative to the cube's centre, mm."""
    h = 0.8 * half_side_mm
    diagonal_plane = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1]], float)
    return np.vstack([np.zeros(3), h * diagonal_plane])


def accuracy_repeatability(
    commanded: np.ndarray, attained: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """AP and RP (mm) per pose from commanded (P, 3) and attained (P, n, 3) positions."""
    mean = attained.mean(axis=1)
    ap = np.linalg.norm(mean - commanded, axis=1)
    lengths = np.linalg.norm(attained - mean[:, None, :], axis=2)
    rp = lengths.mean(axis=1) + 3.0 * lengths.std(axis=1, ddof=1)
    return ap, rp
