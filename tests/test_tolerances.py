"""Issue 24: each room's refusal thresholds live in its one tolerance object, each documented
there, and the commands' help reads them (no value typed twice)."""

from __future__ import annotations

import dataclasses
import importlib
import re

import pytest

ROOMS = ("robot", "calibration", "navigation")


@pytest.mark.parametrize("room", ROOMS)
def test_every_tolerance_is_documented_in_its_object(room):
    tol = importlib.import_module(f"{room}.tolerances").TOL
    doc = type(tol).__doc__ or ""
    named = set(re.findall(r"\b([a-z][a-z0-9_]+)\b", doc))
    missing = [f.name for f in dataclasses.fields(tol) if f.name not in named]
    assert missing == []


def test_refusal_thresholds_are_read_from_the_tolerances():
    """The thresholds moved into ``navigation.TOL`` drive the checks: a stricter pivot RMS
    refuses a pivot the default accepts."""
    import numpy as np

    from common.errors import SpineNavError
    from navigation.registration import tool_calibration
    from navigation.tolerances import TOL
    from robot.transforms import pose_to_matrix

    rng = np.random.default_rng(0)
    tip = np.array([0.0, -160.0, 0.0])
    poses = []
    for _ in range(30):
        T = pose_to_matrix(np.append([0.0, 0.0, 0.0], rng.uniform(-0.4, 0.4, 3)))
        T[:3, 3] = np.array([10.0, 20.0, 1500.0]) - T[:3, :3] @ tip + rng.normal(0, 0.05, 3)
        poses.append(T)
    poses = np.array(poses)
    fit = tool_calibration.pivot_calibration(poses, "pivot.csv")
    assert fit.rms_mm < TOL.max_pivot_rms_mm
    strict = dataclasses.replace(TOL, max_pivot_rms_mm=fit.rms_mm / 2)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tool_calibration, "TOL", strict)
        with pytest.raises(SpineNavError, match="RMS"):
            tool_calibration.pivot_calibration(poses, "pivot.csv")
