"""The accuracy study's results: a screw's row (:class:`ScrewResult`: placed, unplannable or
refused, with the reason), the arms and statuses a row may have, and the summary per arm."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.errors import LimitError
from workflow.study.stats import breach_figures
from workflow.study.world import PhantomCase

ARMS = ("nominal", "calibrated", "corrected")
# Every screw of every trial gives a row with one of these (``reason`` says why if not placed).
STATUSES = ("placed", "unplannable", "refused-by-limits", "refused-by-check")
# How a trial registers its patient: paired fiducials, or its CT to tracked C-arm shots
# (:mod:`workflow.study.fluoro_trial`).
REGISTRATIONS = ("fiducial", "2d3d")


@dataclass(frozen=True)
class ScrewResult:
    """One placed (or refused) screw."""

    arm: str
    trial: int
    level: str
    side: str
    entry_error_mm: float
    tip_error_mm: float
    angle_error_deg: float
    breach_mm: float
    grade: str
    margin_mm: float
    tilt_deg: float
    predicted_tre_mm: float
    status: str
    reason: str = ""

    @classmethod
    def not_placed(
        cls, arm: str, trial: int, name: str, status: str, reason: str, tre: float = np.nan
    ) -> ScrewResult:
        """A screw that was not placed (``status`` one of :data:`STATUSES`), with the reason."""
        level, side = name.split()
        nan = float("nan")
        return cls(arm, trial, level, side, nan, nan, nan, nan, "", nan, nan, tre, status, reason)


def one_line(exc: Exception) -> str:
    """An exception's message on one line, whole."""
    return " ".join(str(exc).split())  # one line, whole: a reason cut mid-number is data lost


def refused_trial(trial: int, case: PhantomCase, reason: str) -> list[ScrewResult]:
    """Every screw of a trial refused by a check upstream of guidance (calibration,
    registration), or unplannable."""
    return [
        ScrewResult.not_placed(
            arm,
            trial,
            name,
            "unplannable" if name in case.unplannable else "refused-by-check",
            case.unplannable.get(name, reason),
        )
        for name in case.screw_names
        for arm in ARMS
    ]


def refused_row(
    arm: str, trial: int, name: str, exc: Exception, tre_mm: float = np.nan
) -> ScrewResult:
    """The row of a screw a limit (``refused-by-limits``) or a check refused."""
    status = "refused-by-limits" if isinstance(exc, LimitError) else "refused-by-check"
    return ScrewResult.not_placed(arm, trial, name, status, one_line(exc), tre_mm)


def summarise(results: list[ScrewResult]) -> dict[str, dict]:
    """Per arm: mean, SD, 95th percentile and max of each error; grade rates; refusals."""
    out = {}
    for arm in ARMS:
        rows = [r for r in results if r.arm == arm and r.status == "placed"]
        refused = sum(1 for r in results if r.arm == arm and r.status != "placed")
        counts = {k: sum(1 for r in results if r.arm == arm and r.status == k) for k in STATUSES}
        stats = {"screws": len(rows), "refused": refused, "status": counts}
        for key in ("entry_error_mm", "tip_error_mm", "angle_error_deg", "breach_mm"):
            v = np.array([getattr(r, key) for r in rows])
            stats[key] = (
                {
                    "mean": float(v.mean()),
                    "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                    "p95": float(np.percentile(v, 95)),
                    "max": float(v.max()),
                }
                if len(v)
                else {}
            )
        grades = [r.grade for r in rows]
        stats["grade_a"] = float(np.mean([g == "A" for g in grades])) if grades else float("nan")
        stats["grade_ab"] = (
            float(np.mean([g in ("A", "B") for g in grades])) if grades else float("nan")
        )
        stats["breach"] = breach_figures(sum(r.grade != "A" for r in rows), len(rows))
        out[arm] = stats
    return out
