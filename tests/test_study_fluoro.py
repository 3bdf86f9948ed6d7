"""The study's 2D/3D registration setting (issue 22 item 4): ``evaluate --registration 2d3d``
registers each trial's patient from tracked AP and lateral shots instead of paired fiducials,
and a failed 2D/3D registration refuses its trial with the reason."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from common.errors import InputError
from workflow.cli import main
from workflow.cli.study import run_study


def _rows(folder):
    with open(folder / "screws.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_a_2d3d_study_places_screws_registered_from_the_shots(tmp_path):
    fid = run_study(tmp_path / "fid", 1, 1, phantoms=1, workers=1, progress=lambda m: None)
    fl = run_study(
        tmp_path / "fl", 1, 1, phantoms=1, workers=1, progress=lambda m: None, registration="2d3d"
    )
    assert fl["meta"]["registration"] == "2d3d" and fid["meta"]["registration"] == "fiducial"
    placed = [r for r in _rows(tmp_path / "fl") if r["status"] == "placed"]
    assert len(placed) >= 10  # of 12 pedicles x 3 arms: the trial was not refused
    # No fiducial error model: no predicted TRE (the fiducial arm states one for every screw).
    assert all(r["predicted_tre_mm"] == "nan" for r in placed)
    assert all(np.isfinite(float(r["predicted_tre_mm"])) for r in _rows(tmp_path / "fid"))
    # The calibrated robot on a 2D/3D registration lands as well as on the fiducial one.
    tips = [float(r["tip_error_mm"]) for r in placed if r["arm"] == "corrected"]
    assert np.mean(tips) < 2.0, tips
    assert fl["arms"]["corrected"]["grade_a"] > 0.8
    report = (tmp_path / "fl" / "report.md").read_text()
    assert "2D/3D registration of its CT to tracked AP and lateral C-arm shots" in report


@pytest.mark.slow  # a whole study run: its phantom, CT and shots built (~30 CPU-s cold)
def test_a_failed_2d3d_registration_refuses_its_trial(tmp_path, monkeypatch):
    # The registration's own refusals (poor similarity, a far optimum) are tested in
    # test_fluoro_registration; here: the study turns one into its trial's refusal, with the
    # reason, and places nothing on it.
    import workflow.study.fluoro_trial as fluoro_trial
    from navigation.imaging.fluoro_registration import FluoroRegistrationError

    calls = []

    def refused(hu, affine, shots, start, targets):
        calls.append((hu.shape, len(shots), start.shape, targets.shape))
        raise FluoroRegistrationError("2D/3D registration: similarity 0.41 at the optimum")

    monkeypatch.setattr(fluoro_trial, "register_fluoro", refused)
    run_study(
        tmp_path / "fl", 1, 1, phantoms=1, workers=1, progress=lambda m: None, registration="2d3d"
    )
    assert len(calls) == 1 and calls[0][1] == 2 and calls[0][2] == (4, 4)
    rows = _rows(tmp_path / "fl")
    assert rows and all(r["status"] != "placed" for r in rows)
    assert all("similarity 0.41" in r["reason"] for r in rows), rows[0]
    # A study of refused trials is still written: no grade rate (null), every refusal counted.
    summary = json.loads((tmp_path / "fl" / "summary.json").read_text())
    assert summary["arms"]["corrected"]["grade_a"] is None
    assert summary["arms"]["corrected"]["refused"] == len(rows) // 3


def test_a_registration_the_study_does_not_know_is_refused(tmp_path, capsys):
    with pytest.raises(InputError, match="registration"):
        run_study(tmp_path / "x", 1, 1, registration="surface")
    assert (
        main(["evaluate", "--trials", "1", "--registration", "ct", "--out", str(tmp_path / "y")])
        == 2
    )
    assert "--registration" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
