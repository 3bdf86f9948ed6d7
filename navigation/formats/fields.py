"""What the navigation room's JSON files share: rigid transforms and recorded checks.

Every JSON file of the room may carry ``"checks": [{"name", "passed", ...}]``; guidance
refuses to use a file with a failed check.
"""

from __future__ import annotations

import numpy as np

from common.errors import InputError


def rigid_matrix(data: dict, key: str, source: str) -> np.ndarray:
    """``data[key]`` as a 4x4 rigid transform, or an InputError naming ``source`` and ``key``."""
    try:
        T = np.array(data[key], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputError(source, key, "a 4x4 matrix (rows)", "missing or malformed") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(source, key, "a 4x4 matrix of finite numbers", f"shape {T.shape}")
    R = T[:3, :3]
    if not (
        np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        and np.linalg.det(R) > 0
        and np.allclose(T[3], [0, 0, 0, 1])
    ):
        raise InputError(
            source, key, "a rigid transform (orthonormal rotation, det +1)", "not rigid"
        )
    return T


def failed_checks(data: dict, source: str) -> list[str]:
    """Names of the checks a file records as failed (``"checks": [{"name", "passed"}]``)."""
    checks = data.get("checks", [])
    if not isinstance(checks, list):
        raise InputError(source, "checks", "a list of {name, passed}", type(checks).__name__)
    return [f"{source}: {c.get('name', '?')}" for c in checks if not c.get("passed", False)]
