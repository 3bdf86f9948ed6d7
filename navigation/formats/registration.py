"""``registration/1``: ``T_moving_fixed`` (ct into ref), FRE and its bound, predicted TRE, the
fiducials' residuals and leave-one-out errors, excluded fiducials, and the bone-fixed check
points (``check_points``: ``[{"name", "ct_mm", "ref_mm", ...}]``) guidance re-measures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import numbers, read_json, write_json
from navigation.formats import REGISTRATION
from navigation.formats.fields import recorded_checks, rigid_matrix
from navigation.interlocks import RecordedCheck
from navigation.registration.fle import FleEstimate, estimate_from_sums
from navigation.registration.paired_points import Registration


def registration_to_dict(reg: Registration) -> dict:
    """The ``registration/1`` JSON object of a checked registration (without check points:
    the caller that measured them adds ``check_points``)."""
    return {
        "format": REGISTRATION,
        "T_moving_fixed": reg.T_moving_fixed.tolist(),
        "fre_mm": reg.fre_mm,
        "fle_mm": reg.fle_mm,
        "fre_bound_mm": reg.fre_bound_mm,
        "planarity_mm": reg.planarity_mm,
        "excluded": list(reg.outliers),
        "fiducials": [
            {
                "name": n,
                "residual_mm": float(r),
                "leave_one_out_mm": float(e),
                "excluded": n in reg.outliers,
            }
            for n, r, e in zip(reg.names, reg.residuals_mm, reg.loo_errors_mm, strict=True)
        ],
        "targets": [{"name": n, "predicted_tre_mm": t} for n, t in reg.targets.items()],
        "warnings": reg.warnings,
        "fle_used_mm": reg.fle_used_mm,
        "fle_estimate": None
        if reg.fle_estimate is None
        else {
            "fle_mm": reg.fle_estimate.fle_mm,
            "plausible_range_mm": [reg.fle_estimate.low_mm, reg.fle_estimate.high_mm],
            "degrees_of_freedom": reg.fle_estimate.dof,
            "registrations": reg.fle_estimate.registrations,
            "stated_mm": reg.fle_estimate.stated_mm,
            "verdict": reg.fle_estimate.verdict,
        },
        "fle_own": None
        if reg.fle_own is None
        else {
            "ssr_mm2": reg.fle_own.ssr_mm2,
            "degrees_of_freedom": reg.fle_own.dof,
            "stated_mm": reg.fle_own.stated_mm,
        },
    }


def check_point_records(
    T_moving_fixed: np.ndarray, checks: dict[str, tuple[np.ndarray, np.ndarray]]
) -> list[dict]:
    """The ``check_points`` entries of bone-fixed points kept out of the fit: each point's
    ``(ct, ref)`` positions and how far the registration maps the one from the other (mm)."""
    out = []
    for name, (p_ct, p_ref) in checks.items():
        predicted = T_moving_fixed[:3, :3] @ p_ct + T_moving_fixed[:3, 3]
        out.append(
            {
                "name": name,
                "ct_mm": np.asarray(p_ct, float).tolist(),
                "ref_mm": np.asarray(p_ref, float).tolist(),
                "registration_error_mm": float(np.linalg.norm(predicted - p_ref)),
            }
        )
    return out


def save_registration(
    reg: Registration,
    path: str | Path,
    checks: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> Path:
    """Write a ``registration/1`` file atomically (with the check points, when given)."""
    data = registration_to_dict(reg)
    data["check_points"] = check_point_records(reg.T_moving_fixed, checks or {})
    return write_json(path, data)


def read_registration_file(
    path: str | Path,
) -> tuple[np.ndarray, dict[str, np.ndarray], list[RecordedCheck]]:
    """``T_ref_ct``, the bone-fixed check points' positions in ref at registration
    (``check_points``: ``[{"name", "ref_mm"}]``), and the checks the file records."""
    data = read_json(path, (REGISTRATION,))
    T = rigid_matrix(data, "T_moving_fixed", str(path))
    points = {}
    check_points = data.get("check_points", [])
    if not isinstance(check_points, list):
        raise InputError(
            str(path), "check_points", "a list of {name, ref_mm}", repr(check_points)[:40]
        )
    for k, cp in enumerate(check_points):
        name = cp.get("name") if isinstance(cp, dict) else None
        if not isinstance(name, str) or not name:
            raise InputError(str(path), f"check_points[{k}].name", "a point name", repr(name)[:40])
        points[name] = numbers(cp.get("ref_mm"), (3,), str(path), f"check_points[{k}].ref_mm")
    return T, points, recorded_checks(data, str(path))


def read_registration(path: str | Path) -> np.ndarray:
    """``T_ref_ct`` (the ``T_moving_fixed`` of a ``registration/1`` file with fixed = ct)."""
    return read_registration_file(path)[0]


def read_fle_estimate(path: str | Path, stated_mm: float) -> FleEstimate:
    """A registration's own residuals (``fle_own``) as an FLE estimate, to pool over a session.

    Raises
    ------
    InputError
        None recorded (a registration written before they were, or a 2D/3D one), or another
        stated FLE (another pointer or other images: not one session).
    """
    data = read_json(path, (REGISTRATION,))
    block = data.get("fle_own")
    if not isinstance(block, dict):
        raise InputError(
            str(path), "fle_own", "a paired-point registration's own residuals", "none"
        )
    ssr = numbers(block.get("ssr_mm2"), (), str(path), "fle_own.ssr_mm2")
    dof = block.get("degrees_of_freedom")
    if not isinstance(dof, int) or isinstance(dof, bool) or dof < 1:
        raise InputError(
            str(path), "fle_own.degrees_of_freedom", "a positive integer", repr(dof)[:40]
        )
    stated = numbers(block.get("stated_mm"), (), str(path), "fle_own.stated_mm")
    if not (float(ssr) >= 0 and abs(float(stated) - stated_mm) < 1e-9):
        raise InputError(
            str(path),
            "fle_own.stated_mm",
            f"the same stated FLE as this registration ({stated_mm:g} mm: one pointer, one "
            "set of images)",
            f"{float(stated):g} mm" if float(ssr) >= 0 else "a negative residual sum",
        )
    return estimate_from_sums(float(ssr), dof, stated_mm)
