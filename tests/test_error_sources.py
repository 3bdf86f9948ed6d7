"""The simulated world's error sources as issue 23 made them truer: skiving with a tilt, the
tube's mounting error, fiducials localised through the tracker, scaled sources and the error
budget's arithmetic."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from navigation.planning.raycast import raycasting_scene
from phantoms.as_built import make_as_built
from phantoms.error_sources import SOURCE_GROUPS, ErrorSources, TrackerErrorModel, skived
from phantoms.surgical_scene import place_robot_over
from phantoms.tool_sim import POINTER_TIP_MM, simulate_pivot, touched_points
from robot.default import default_robot
from robot.transforms import pose_to_matrix, rotation_angle


def _slope_scene(slope_deg: float):
    """A slab whose top face is tilted ``slope_deg`` about x (its top at z = 0 at the origin)."""
    slab = trimesh.creation.box(extents=[200.0, 200.0, 20.0])
    slab.apply_translation([0.0, 0.0, -10.0])
    slab.apply_transform(trimesh.transformations.rotation_matrix(np.deg2rad(slope_deg), [1, 0, 0]))
    return raycasting_scene(slab)


@pytest.mark.parametrize("slope_deg", [0.0, 20.0, 40.0])
def test_skiving_shifts_the_entry_and_tilts_the_drill_downhill(slope_deg):
    sources = ErrorSources()
    entry, axis = skived(_slope_scene(slope_deg), np.zeros(3), np.array([0.0, 0.0, -1.0]), sources)
    shift = sources.skiving_mm_per_10deg * slope_deg / 10.0  # mm
    tilt = sources.skiving_deg_per_10deg * slope_deg / 10.0  # deg
    assert np.linalg.norm(entry) == pytest.approx(shift, abs=1e-5)
    angle = np.degrees(np.arccos(np.clip(-axis[2], -1.0, 1.0)))
    assert angle == pytest.approx(tilt, abs=1e-4) and np.linalg.norm(axis) == pytest.approx(1.0)
    if slope_deg > 0:  # both downhill: the tilted face falls toward -y
        assert entry[1] < 0 and axis[1] < 0 and abs(entry[0]) < 1e-6
    none = dataclasses.replace(sources, skiving_mm_per_10deg=0.0, skiving_deg_per_10deg=0.0)
    entry, axis = skived(_slope_scene(slope_deg), np.zeros(3), np.array([0.0, 0.0, -1.0]), none)
    np.testing.assert_allclose(entry, 0.0, atol=1e-9)
    np.testing.assert_allclose(axis, [0.0, 0.0, -1.0], atol=1e-12)


def test_the_tube_mounting_error_moves_the_real_tube_only():
    """The mounting error puts the real tube (what the tool calibration sees and the drill
    follows) off its design pose, by the stated RMS over many robots; the design and the
    calibration's fixture are untouched."""
    nominal = default_robot()
    as_built = make_as_built(nominal, 4)
    rng = np.random.default_rng(8)
    shifts, turns = [], []
    for _ in range(400):
        mounted = as_built.with_tube_mounting(rng, 0.2, 0.2)
        T = mounted.T_design_tube
        shifts.append(np.linalg.norm(T[:3, 3]))
        turns.append(np.degrees(rotation_angle(T[:3, :3])))
    assert np.sqrt(np.mean(np.square(shifts))) == pytest.approx(0.2, rel=0.1)
    assert np.sqrt(np.mean(np.square(turns))) == pytest.approx(0.2, rel=0.1)
    mounted = as_built.with_tube_mounting(np.random.default_rng(1), 0.2, 0.2)
    ideal = place_robot_over(nominal, as_built, np.eye(4), np.eye(4), np.eye(4))
    real = place_robot_over(nominal, mounted, np.eye(4), np.eye(4), np.eye(4))
    np.testing.assert_allclose(
        np.linalg.inv(ideal.T_fixture_guide) @ real.T_fixture_guide, mounted.T_design_tube
    )
    assert mounted.truth is as_built.truth  # the calibration's robot: no change
    np.testing.assert_allclose(as_built.T_design_tube, np.eye(4))


def test_fiducials_touched_through_the_tracker():
    """A perfect tracker, an exact tip and no seating error localise exactly; the stated
    Vega-class tracker with a pivot-calibrated tip and 0.15 mm seating gives more than the
    seat alone (measured 0.18 mm RMS, under the 0.25 mm a user states for a pointer)."""
    T_tracker_ref = pose_to_matrix(np.array([30.0, -20.0, 1400.0, 0.2, 2.9, 0.1]))
    points = np.random.default_rng(0).uniform(-80, 80, (300, 3))
    perfect = TrackerErrorModel(np.ones((1, 3)), np.zeros(1), np.zeros((1, 3)), 0.0)
    none = dataclasses.replace(ErrorSources(), pointer_touch_mm=0.0)
    exact = touched_points(
        perfect, np.random.default_rng(1), T_tracker_ref, points, POINTER_TIP_MM, none
    )
    np.testing.assert_allclose(exact, points, atol=1e-8)
    rng = np.random.default_rng(2)
    tracker = TrackerErrorModel.sample(rng)
    pivot = simulate_pivot(tracker, rng, T_tracker_ref[:3, 3] + 40.0)
    seen = touched_points(tracker, rng, T_tracker_ref, points, pivot.tip_mm)
    fle = np.sqrt(np.mean(np.sum((seen - points) ** 2, axis=1)))
    assert 0.155 < fle < 0.4


def test_a_scaled_source_scales_its_group_alone():
    base = ErrorSources()
    for source, names in SOURCE_GROUPS.items():
        twice = base.scaled(source, 2.0)
        for f in dataclasses.fields(base):
            want = 2.0 * getattr(base, f.name) if f.name in names else getattr(base, f.name)
            assert getattr(twice, f.name) == want, (source, f.name)
    with pytest.raises(ValueError, match="error source"):
        base.scaled("the weather", 2.0)


def test_the_error_budget_is_where_grade_a_crosses_the_target():
    from workflow.study.sensitivity import SensitivityPoint, budget

    def curve(*rates):
        return [
            SensitivityPoint("s", x, 50, r, 0.5) for x, r in zip((1, 2, 3, 4), rates, strict=True)
        ]

    assert budget(curve(1.0, 0.99, 0.91, 0.8)) == pytest.approx(2.5)  # 0.99 -> 0.91 at 0.95
    assert budget(curve(1.0, 1.0, 0.98, 0.96)) is None
    assert budget(curve(0.9, 0.8, 0.7, 0.6)) == 1.0


def test_a_point_whose_screws_were_all_refused_is_not_borrowed_from_another_source():
    """The 1x point is every source's; any other point is its own: a source whose screws a
    check refused (fiducials too poor to register) shows 0 placed and 100 % refused, and the
    budget counts the refusals."""
    from workflow.study.results import ScrewResult
    from workflow.study.sensitivity import budget, points

    def rows(status, grade="A", tip=0.3):
        return [
            ScrewResult(
                "corrected", 0, "L1", side, 0.2, tip, 0.1, 0.0, grade, 1.2, 3.0, 0.2, status
            )
            for side in ("left", "right")
        ]

    jobs = [("a", 1.0, 1, 1, 0, 1.0), ("a", 4.0, 1, 1, 0, 1.0), ("b", 4.0, 1, 1, 0, 1.0)]
    results = [rows("placed"), rows("placed", "B", 2.0), rows("refused-by-check")]
    got = {(p.source, p.scale): p for p in points(jobs, results)}
    assert got[("b", 1.0)] == dataclasses.replace(got[("a", 1.0)], source="b")
    assert got[("a", 4.0)].grade_a == 0.0 and got[("a", 4.0)].p95_tip_mm == pytest.approx(2.0)
    b4 = got[("b", 4.0)]
    assert b4.screws == 0 and b4.refused == 1.0 and np.isnan(b4.p95_tip_mm)
    assert budget([got[("b", 1.0)], b4]) == pytest.approx(1.0 + 0.05 * 3.0)
