"""Lines through a pedicle and the fans of lines about one (vertebra frame), as the size search
of :mod:`navigation.planning.sizing` moves them: the local fan of the grid's climb, the one-step
moves of
the exact climb, and the centring fan about the corridor with its weighted centre."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from navigation.planning.corridor import axial_basis, direction_from_angles

MEDIAL_LIMIT_DEG = (0.0, 50.0)  # the medial angles a screw may take: convergent, always
SAGITTAL_LIMIT_DEG = (-20.0, 20.0)  # and the sagittal angles, from the superior endplate
CENTRING_FAN = (
    1.0,
    12.0,
    8.0,
    2.0,
)  # about the corridor: pivot mm, +/- medial, +/- sagittal, step (deg)
CENTRE_BAND_MM = 1.0  # the lines whose diameter room is within this of the best are the centre


@dataclass(frozen=True)
class Line:
    """A line through a pedicle: a pivot (vertebra frame, mm) and its angles (rad)."""

    pivot: np.ndarray
    medial: float
    sagittal: float


def clamp_angles(medial: np.ndarray, sagittal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = np.clip(medial, *np.deg2rad(MEDIAL_LIMIT_DEG))
    return m, np.clip(sagittal, *np.deg2rad(SAGITTAL_LIMIT_DEG))


def local_fan(sign: float, line: Line, pivot_mm: float, angle_deg: float) -> list[Line]:
    """Lines about ``line``: the pivot moved across the line and the angles turned by one step
    of ``pivot_mm`` and ``angle_deg`` each way (3^4 lines, the first is ``line`` itself;
    angles kept within the limits)."""
    d = direction_from_angles(sign, line.medial, line.sagittal)
    u, v = axial_basis(d)
    k = np.array([0, -1, 1])
    a, b, m, g = (x.ravel() for x in np.meshgrid(k, k, k, k, indexing="ij"))
    pivots = line.pivot + pivot_mm * (a[:, None] * u + b[:, None] * v)
    step = np.deg2rad(angle_deg)
    medial, sagittal = clamp_angles(line.medial + step * m, line.sagittal + step * g)
    return [Line(p, float(x), float(y)) for p, x, y in zip(pivots, medial, sagittal, strict=True)]


def moves(sign: float, line: Line, pivot_mm: float, angle_deg: float) -> list[Line]:
    """The eight one-step moves of a line: its pivot across it (both axes, each way), its
    medial and its sagittal angle each way (within the limits)."""
    u, v = axial_basis(direction_from_angles(sign, line.medial, line.sagittal))
    out = [
        Line(line.pivot + s * pivot_mm * w, line.medial, line.sagittal)
        for w in (u, v)
        for s in (1, -1)
    ]
    a = np.deg2rad(angle_deg)
    for s in (1.0, -1.0):
        medial, sagittal = clamp_angles(
            np.array(line.medial + s * a), np.array(line.sagittal + s * a)
        )
        if abs(float(medial) - line.medial) > 1e-9:
            out.append(Line(line.pivot, float(medial), line.sagittal))
        if abs(float(sagittal) - line.sagittal) > 1e-9:
            out.append(Line(line.pivot, line.medial, float(sagittal)))
    return out


@dataclass(frozen=True)
class Fan:
    """A fan of lines (vertebra frame): pivots (P, 3) times medial (M,) and sagittal (S,)
    angles (rad), as lines ``p``, ``d`` (P * M * S, 3) in that order."""

    pivots: np.ndarray
    medial: np.ndarray
    sagittal: np.ndarray
    p: np.ndarray
    d: np.ndarray

    @classmethod
    def about(cls, sign: float, line: Line) -> Fan:
        """The centring fan about a line: its pivot moved across it on a 3 x 3 grid of
        ``CENTRING_FAN[0]`` mm, the medial angle ``CENTRING_FAN[1]`` deg and the sagittal
        ``CENTRING_FAN[2]`` deg each way in ``CENTRING_FAN[3]`` deg steps (within the limits):
        wider medially, where a wide pedicle's screws spread (L5), than along the endplate."""
        pivot_mm, medial_deg, sagittal_deg, step_deg = CENTRING_FAN
        u, v = axial_basis(direction_from_angles(sign, line.medial, line.sagittal))
        k = np.arange(-1, 2)
        a, b = (x.ravel() for x in np.meshgrid(k, k, indexing="ij"))
        pivots = line.pivot + pivot_mm * (a[:, None] * u + b[:, None] * v)

        def turns(half_deg: float) -> np.ndarray:
            return np.deg2rad(np.arange(-half_deg, half_deg + 1e-9, step_deg))

        medial = np.unique(np.clip(line.medial + turns(medial_deg), *np.deg2rad(MEDIAL_LIMIT_DEG)))
        sagittal = np.unique(
            np.clip(line.sagittal + turns(sagittal_deg), *np.deg2rad(SAGITTAL_LIMIT_DEG))
        )
        M, G = np.meshgrid(medial, sagittal, indexing="ij")
        d = direction_from_angles(sign, M.ravel(), G.ravel())
        p = np.repeat(pivots, len(d), axis=0)
        return cls(pivots, medial, sagittal, p, np.tile(d, (len(pivots), 1)))

    def centre(self, excess: np.ndarray) -> Line | None:
        """The weighted centre of the lines with ``excess`` >= 0 (mm), weighted as the
        corridor is (:func:`navigation.planning.corridor.choose_corridor`): from 0 at
        ``CENTRE_BAND_MM`` below the largest excess to 1 at it, in the connected set of
        angles that holds the largest; None if none. Relative to the largest, the weights are
        continuous in the bone (a line near the size's threshold does not flip the centre)."""
        e = excess.reshape(len(self.pivots), len(self.medial), len(self.sagittal))
        if not (e >= 0).any():
            return None
        top = float(e.max())
        w = np.where(e >= 0, np.clip((e - (top - CENTRE_BAND_MM)) / CENTRE_BAND_MM, 0.0, 1.0), 0.0)
        _, i, j = np.unravel_index(int(np.argmax(e)), e.shape)
        labels, _ = ndimage.label((e >= 0).any(axis=0))
        w = w * (labels == labels[i, j])[None]
        total = float(w.sum())
        return Line(  # the weighted mean of the pivots and of the angles
            w.sum(axis=(1, 2)) @ self.pivots / total,
            float(w.sum(axis=(0, 2)) @ self.medial / total),
            float(w.sum(axis=(0, 1)) @ self.sagittal / total),
        )

    def nearest(self, excess: np.ndarray, centre: Line, count: int) -> list[Line]:
        """The ``count`` lines with ``excess`` >= 0 nearest to ``centre`` (1 mm of pivot
        counting as 1 deg)."""
        P, M, S = len(self.pivots), len(self.medial), len(self.sagittal)
        q, i, j = np.unravel_index(np.flatnonzero(excess >= 0), (P, M, S))
        far = (
            np.linalg.norm(self.pivots[q] - centre.pivot, axis=1)
            + np.degrees(np.abs(self.medial[i] - centre.medial))
            + np.degrees(np.abs(self.sagittal[j] - centre.sagittal))
        )
        order = np.argsort(far, kind="stable")[:count]
        return [
            Line(self.pivots[q[k]], float(self.medial[i[k]]), float(self.sagittal[j[k]]))
            for k in order
        ]
