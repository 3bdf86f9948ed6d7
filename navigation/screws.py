"""Screws, trajectories and the product's plan file (``screw-plan/1``).

A trajectory is an entry point and a target point in ``ct`` (mm) plus a screw from the
catalogue: diameters 4.0-6.5 mm in 0.5 mm steps, lengths 25-55 mm in 5 mm steps (porcine
lumbar screws are 4.0-5.0 mm x 30 mm, DESIGN section 8).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robot.errors import InputError
from robot.files import read_json, write_json

DIAMETERS_MM = (4.0, 4.5, 5.0, 5.5, 6.0, 6.5)
LENGTHS_MM = (25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0)
PLAN_FORMAT = "screw-plan/1"


@dataclass(frozen=True)
class Screw:
    """A catalogue screw, mm."""

    diameter_mm: float
    length_mm: float

    def __post_init__(self) -> None:
        if self.diameter_mm not in DIAMETERS_MM:
            raise InputError(
                "screw", "diameter_mm", f"one of {DIAMETERS_MM}", str(self.diameter_mm)
            )
        if self.length_mm not in LENGTHS_MM:
            raise InputError("screw", "length_mm", f"one of {LENGTHS_MM}", str(self.length_mm))

    @property
    def name(self) -> str:
        return f"{self.diameter_mm:.1f} x {self.length_mm:.0f} mm"


def largest_diameter(limit_mm: float) -> float | None:
    """The largest catalogue diameter not above ``limit_mm``, or None."""
    fitting = [d for d in DIAMETERS_MM if d <= limit_mm + 1e-9]
    return max(fitting) if fitting else None


def longest_length(limit_mm: float) -> float | None:
    """The longest catalogue length not above ``limit_mm``, or None."""
    fitting = [n for n in LENGTHS_MM if n <= limit_mm + 1e-9]
    return max(fitting) if fitting else None


@dataclass(frozen=True)
class Trajectory:
    """A planned screw: entry and target in ``ct`` (mm) and the screw.

    Attributes
    ----------
    name : str
        E.g. ``"L3 left"``.
    entry_ct, target_ct : (3,) ndarray
        Entry on the posterior cortex and screw tip target, mm.
    screw : Screw
    info : dict
        What planning measured (isthmus width, margins, grade, warnings).
    """

    name: str
    entry_ct: np.ndarray
    target_ct: np.ndarray
    screw: Screw
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ("entry_ct", "target_ct"):
            v = np.array(getattr(self, key), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise InputError("trajectory", key, "3 finite numbers (mm)", str(v.tolist()))
            object.__setattr__(self, key, v)
        if np.linalg.norm(self.target_ct - self.entry_ct) < 1.0:
            raise InputError(
                "trajectory",
                "target",
                "a target at least 1 mm from the entry",
                f"{np.linalg.norm(self.target_ct - self.entry_ct):.3g} mm",
            )

    @property
    def direction(self) -> np.ndarray:
        """Unit insertion direction, ct."""
        d = self.target_ct - self.entry_ct
        return d / np.linalg.norm(d)

    @property
    def tip_ct(self) -> np.ndarray:
        """Where the screw tip ends: the entry plus the screw length along the direction."""
        return self.entry_ct + self.screw.length_mm * self.direction


def plan_to_dict(trajectories: list[Trajectory], mesh: str = "") -> dict:
    """The ``screw-plan/1`` JSON object."""
    return {
        "format": PLAN_FORMAT,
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
    }


def save_plan(trajectories: list[Trajectory], path: str | Path, mesh: str = "") -> Path:
    """Write a ``screw-plan/1`` file atomically."""
    return write_json(path, plan_to_dict(trajectories, mesh))


def load_plan(path: str | Path) -> list[Trajectory]:
    """Read a ``screw-plan/1`` file.

    Raises
    ------
    InputError
        Unknown format or a malformed trajectory (named by its index).
    """
    data = read_json(path, (PLAN_FORMAT,))
    items = data.get("trajectories")
    if not isinstance(items, list) or not items:
        raise InputError(str(path), "trajectories", "a non-empty list", repr(items)[:40])
    out = []
    for k, item in enumerate(items):
        try:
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
        except InputError as exc:
            raise InputError(
                str(path), f"trajectories[{k}].{exc.field}", exc.expected, exc.got
            ) from None
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                str(path),
                f"trajectories[{k}]",
                "entry_mm, target_mm and screw {diameter_mm, length_mm}",
                type(exc).__name__,
            ) from None
    return out
