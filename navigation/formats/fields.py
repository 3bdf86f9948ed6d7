"""What the navigation room's JSON files share: rigid transforms and recorded checks.

Every JSON file of the room may carry ``"checks": [{"name", "passed", ...}]``, read here
strictly (``passed`` a JSON boolean: ``"false"``, a string, is refused, not taken as passed);
guidance refuses to use a file with a failed check (:func:`navigation.interlocks.check_recorded`).
"""

from __future__ import annotations

import numpy as np

from common.errors import InputError
from common.files import numbers, required
from navigation.interlocks import RecordedCheck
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


def recorded_checks(data: dict, source: str) -> list[RecordedCheck]:
    """The checks a file records (``"checks": [{"name": str, "passed": bool}, ...]``; none
    when the key is absent).

    Raises
    ------
    InputError
        Not a list of objects, a check without a name, or ``passed`` not true or false.
    """
    checks = data.get("checks", [])
    if not isinstance(checks, list):
        raise InputError(source, "checks", "a list of {name, passed}", type(checks).__name__)
    out = []
    for k, check in enumerate(checks):
        if not isinstance(check, dict):
            raise InputError(source, f"checks[{k}]", "an object {name, passed}", repr(check)[:40])
        name, passed = check.get("name"), check.get("passed")
        if not isinstance(name, str) or not name.strip():
            raise InputError(source, f"checks[{k}].name", "the check's name", repr(name)[:40])
        if not isinstance(passed, bool):
            raise InputError(source, f"checks[{k}].passed", "true or false", repr(passed)[:40])
        out.append(RecordedCheck(name, passed, source))
    return out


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
