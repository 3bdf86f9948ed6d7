"""Reflection-safe least-squares rigid fit of paired points, with its residuals and the
mirror-image test: :func:`common.geometry.kabsch` (Arun, Huang & Blostein 1987; Umeyama 1991)
is the fit, this module what registration and tracking need around it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import kabsch
from robot.transforms import make_transform


@dataclass(frozen=True)
class RigidFit:
    """``T_to_from`` mapping ``from`` points onto ``to`` points, with residuals (mm).

    Attributes
    ----------
    T : (4, 4) ndarray
    residuals_mm : (N,) ndarray
        Distance of each mapped point from its partner.
    rms_mm : float
    reflection_better : bool
        True when a reflection would have fitted markedly better: the point sets are mirror
        images (never returned as a transform).
    """

    T: np.ndarray
    residuals_mm: np.ndarray
    rms_mm: float
    reflection_better: bool


def rigid_fit(points_from: np.ndarray, points_to: np.ndarray) -> RigidFit:
    """Best rotation and translation (no scaling, never a reflection) with ``to ~ R from + t``.

    Parameters
    ----------
    points_from, points_to : (N, 3) ndarray
        Paired points, N >= 3, mm.
    """
    a = np.asarray(points_from, dtype=float)
    b = np.asarray(points_to, dtype=float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    R, t, S, sign = kabsch(a, b)
    residuals = np.linalg.norm(a @ R.T + t - b, axis=1)
    rms = float(np.sqrt(np.mean(residuals**2)))
    reflection_better = False
    if sign < 0:
        # The unconstrained optimum is a reflection. Its residual: compare sums of squares.
        total = np.sum((a - ca) ** 2) + np.sum((b - cb) ** 2)
        ss_proper = total - 2.0 * (S[0] + S[1] - S[2])
        ss_mirror = total - 2.0 * (S[0] + S[1] + S[2])
        reflection_better = ss_proper > 4.0 * max(ss_mirror, 1e-12) and ss_proper > 1e-6
    return RigidFit(make_transform(R, t), residuals, rms, bool(reflection_better))
