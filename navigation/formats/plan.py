"""``screw-plan/1``: planned trajectories (entry, target, screw) in ct (LPS, mm) with what
planning measured (margins, angles, grade). A screw needs only a plausible size
(:class:`navigation.screws.Screw`): a plan made with another catalogue still reads.
"""

from __future__ import annotations

from pathlib import Path

from common.errors import InputError, reported_as
from common.files import read_json, write_json
from navigation.formats import SCREW_PLAN
from navigation.screws import Screw, Trajectory

# The trajectory's field names (navigation.screws) -> the file's.
PLAN_FIELDS = {"entry_ct": "entry_mm", "target_ct": "target_mm", "target": "target_mm"}


def plan_to_dict(
    trajectories: list[Trajectory],
    mesh: str = "",
    notes: list[str] | None = None,
    refused: dict[str, str] | None = None,
) -> dict:
    """The ``screw-plan/1`` JSON object; a plan of several levels adds ``notes`` (what the
    label map's review and the planner found) and ``refused`` (level or pedicle -> why)."""
    extra = {"notes": list(notes or []), "refused": dict(refused or {})}
    return {
        "format": SCREW_PLAN,
        "frame": "ct (LPS, mm)",
        "mesh": mesh,
        "trajectories": [
            {
                "name": t.name,
                "entry_mm": t.entry_ct.tolist(),
                "target_mm": t.target_ct.tolist(),
                "screw": {"diameter_mm": t.screw.diameter_mm, "length_mm": t.screw.length_mm},
                "info": t.info,
            }
            for t in trajectories
        ],
        **(extra if notes is not None or refused is not None else {}),
    }


def save_plan(
    trajectories: list[Trajectory],
    path: str | Path,
    mesh: str = "",
    notes: list[str] | None = None,
    refused: dict[str, str] | None = None,
) -> Path:
    """Write a ``screw-plan/1`` file atomically."""
    return write_json(path, plan_to_dict(trajectories, mesh, notes, refused))


def load_plan(path: str | Path) -> list[Trajectory]:
    """Read a ``screw-plan/1`` file.

    Raises
    ------
    InputError
        Unknown format or a malformed trajectory (named by its index).
    """
    data = read_json(path, (SCREW_PLAN,))
    items = data.get("trajectories")
    if not isinstance(items, list) or not items:
        raise InputError(str(path), "trajectories", "a non-empty list", repr(items)[:40])
    out = []
    for k, item in enumerate(items):
        try:
            with reported_as(str(path), PLAN_FIELDS, prefix=f"trajectories[{k}]."):
                screw = item["screw"]
                out.append(
                    Trajectory(
                        str(item.get("name", f"screw {k + 1}")),
                        item["entry_mm"],
                        item["target_mm"],
                        Screw(float(screw["diameter_mm"]), float(screw["length_mm"])),
                        dict(item.get("info", {})),
                    )
                )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(
                str(path),
                f"trajectories[{k}]",
                "entry_mm, target_mm and screw {diameter_mm, length_mm}",
                type(exc).__name__,
            ) from None
    return out
