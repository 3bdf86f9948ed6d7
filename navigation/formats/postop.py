"""``postop-check/1``: the post-operative check of placed screws against their plan, measured
from C-arm shots (:mod:`navigation.imaging.postop`): ``shots`` (their files), ``ct``, ``plan``,
``tolerances`` (``entry_mm``, ``angle_deg``: on plan within these), and ``screws``, one per
planned screw in the plan's order: ``name``, ``status`` (``"measured"``, ``"absent"``: no metal
where it was planned, or ``"outside"``: not in every shot's field), and when measured
``head_mm`` and ``tip_mm`` (ct, LPS), ``planned_entry_mm``, ``planned_tip_mm``,
``entry_deviation_mm``, ``tip_deviation_mm``, ``angle_deg``, ``length_mm``, ``misfit``,
``on_plan``, ``shared`` (per shot, the screws whose shadows overlap this one's there)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import numbers, read_json, required, write_json
from navigation.formats import POSTOP_CHECK
from navigation.imaging.postop import MeasuredScrew
from navigation.tolerances import TOL

STATUSES = ("measured", "absent", "outside")


def postop_to_dict(
    measured: list[MeasuredScrew], planned: list[tuple], sources: dict[str, str]
) -> dict:
    """The ``postop-check/1`` object of a check (``planned``: the rows it measured, as
    :func:`navigation.imaging.postop.check_screws` takes them; ``sources``: ``shots``, ``ct``,
    ``plan``)."""
    rows = []
    for m, (name, entry, tip, _, _) in zip(measured, planned, strict=True):
        row: dict = {"name": name, "status": m.status}
        if m.status == "measured":
            row |= {
                "head_mm": m.head_ct.tolist(),
                "tip_mm": m.tip_ct.tolist(),
                "planned_entry_mm": np.asarray(entry).tolist(),
                "planned_tip_mm": np.asarray(tip).tolist(),
                "entry_deviation_mm": m.entry_deviation_mm,
                "tip_deviation_mm": m.tip_deviation_mm,
                "angle_deg": float(np.degrees(m.angle_rad)),
                "length_mm": m.length_mm,
                "misfit": m.misfit,
                "on_plan": m.on_plan,
                "shared": {k: list(s.overlaps) for k, s in m.shadows.items() if s.overlaps},
            }
        rows.append(row)
    return {
        "format": POSTOP_CHECK,
        **sources,
        "tolerances": {"entry_mm": TOL.postop_entry_mm, "angle_deg": TOL.postop_angle_deg},
        "screws": rows,
    }


def save_postop(path: str | Path, data: dict) -> Path:
    """Write a ``postop-check/1`` object atomically."""
    return write_json(path, data)


def read_postop_file(path: str | Path) -> dict:
    """A checked ``postop-check/1`` file.

    Raises
    ------
    InputError
        A screw without a name or with an unknown status, a measured screw without its
        positions (3 numbers each) or deviations.
    """
    src = str(path)
    data = read_json(path, (POSTOP_CHECK,))
    screws = required(data, "screws", src)
    if not isinstance(screws, list) or not screws:
        raise InputError(src, "screws", "a list of the plan's screws", repr(screws)[:40])
    for k, row in enumerate(screws):
        prefix = f"screws[{k}]."
        name = required(row, "name", src, prefix)
        status = required(row, "status", src, prefix)
        if status not in STATUSES:
            raise InputError(src, f"{prefix}status", f"one of {STATUSES}", repr(status))
        if status != "measured":
            continue
        for key in ("head_mm", "tip_mm", "planned_entry_mm", "planned_tip_mm"):
            numbers(required(row, key, src, prefix), (3,), src, f"{name} {key}")
        for key in ("entry_deviation_mm", "tip_deviation_mm", "angle_deg", "length_mm"):
            numbers(required(row, key, src, prefix), (), src, f"{name} {key}")
    return data
