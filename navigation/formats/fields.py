"""What the navigation room's JSON files share: rigid transforms and recorded checks.

Every JSON file of the room may carry ``"checks": [{"name", "passed", ...}]``; guidance
refuses to use a file with a failed check.
"""

from __future__ import annotations

import numpy as np

from common.errors import InputError
from common.files import numbers, required
from navigation.tolerances import TOL


def rigid_matrix(data: dict, key: str, source: str, prefix: str = "") -> np.ndarray:
    """``data[key]`` as a 4x4 rigid transform, or an InputError naming ``source`` and the
    field (``prefix + key``)."""
    field = prefix + key
    T = numbers(required(data, key, source, prefix), (4, 4), source, field)
    R = T[:3, :3]
    if not (
        np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        and np.linalg.det(R) > 0
        and np.allclose(T[3], [0, 0, 0, 1])
    ):
        raise InputError(
            source, field, "a rigid transform (orthonormal rotation, det +1)", "not rigid"
        )
    return T


def failed_checks(data: dict, source: str) -> list[str]:
    """Names of the checks a file records as failed (``"checks": [{"name", "passed"}]``)."""
    checks = data.get("checks", [])
    if not isinstance(checks, list) or not all(isinstance(c, dict) for c in checks):
        raise InputError(source, "checks", "a list of {name, passed}", type(checks).__name__)
    return [f"{source}: {c.get('name', '?')}" for c in checks if not c.get("passed", False)]


def check_tracked(T_tracker_marker: np.ndarray, source: str, field: str) -> None:
    """Refuse a tracked pose (4, 4) whose marker is not where an optical tracker sees one
    (:attr:`navigation.tolerances.NavigationTolerances.tracker_range_mm`): metres or another
    frame's pose written as the tracker's."""
    lo, hi = TOL.tracker_range_mm
    distance = float(np.linalg.norm(T_tracker_marker[:3, 3]))
    if not lo <= distance <= hi:
        hint = " (metres?)" if distance < 10.0 else ""
        raise InputError(
            source,
            field,
            f"a marker {lo:.0f}-{hi:.0f} mm from the tracker",
            f"{distance:.4g} mm{hint}",
        )
