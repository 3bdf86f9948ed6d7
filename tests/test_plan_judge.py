"""The planner's screws graded by the independent judge (benchmarks.judge, issue 36), and the
meshes that are not one vertebra."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomy_helpers import human
from benchmarks.judge import Judge, canal_front
from navigation.planning.autoplan import PlanningError, plan_vertebra_full
from navigation.planning.plan_checks import check_one_body
from navigation.planning.vertebra_frame import find_frame


def test_judge_reads_a_known_geometry():
    """A 20 x 20 x 60 mm box, a 6 mm screw down its axis from one face: grade A, the margin
    the entry face's 2.25 mm (walls from 2 mm past the full entry at 0.25 mm; the sides are
    7 mm); moved 9 mm off the axis the screw reaches 2 mm beyond the side (grade C); a void on
    the axis (a cavity, facing in) is outside the bone: a breach."""
    box = trimesh.creation.box((20.0, 20.0, 60.0))
    judge = Judge(box)
    entry, down = np.array([0.0, 0.0, 30.0]), np.array([0.0, 0.0, -1.0])
    v = judge.screw(entry, down, 40.0, 6.0)
    assert v.grade == "A" and v.margin_mm == pytest.approx(2.25, abs=0.01)
    assert v.full_entry_mm == pytest.approx(0.25, abs=0.26)
    off = judge.screw(entry + [9.0, 0.0, 0.0], down, 40.0, 6.0)
    assert off.breach_mm == pytest.approx(2.0, abs=0.05) and off.grade == "C"
    void = trimesh.creation.icosphere(subdivisions=3, radius=4.0)
    void.invert()
    void.apply_translation([0.0, 0.0, 0.0])
    hollow = Judge(trimesh.util.concatenate([box, void]))
    v = hollow.screw(entry, down, 40.0, 3.0)
    assert v.grade != "A" and v.breach_mm > 1.0


@pytest.fixture(scope="module")
def plans():
    return {lvl: (human(lvl), plan_vertebra_full(human(lvl), lvl)) for lvl in ("L2", "L5")}


def test_every_planned_screw_passes_the_judge_with_the_margin(plans):
    """The planner's own margin is no more than the judge's + 0.1 mm, the judge grades every
    screw A with the 1.0 mm margin; lengths keep the minimum (lumbar 35 mm), medial >= 0."""
    for mesh, plan in plans.values():
        judge = Judge(mesh)
        for t in plan.trajectories:
            v = judge.screw(
                t.entry_ct,
                t.direction,
                t.screw.length_mm,
                t.screw.diameter_mm,
                canal_front(plan.frame),
            )
            assert v.grade == "A" and v.margin_mm >= 1.0 - 1e-6, (t.name, v)
            # The planner never claims more margin than the judge finds (by more than 0.1 mm);
            # it may claim less: its walls start a station early (bench_sizing lists those).
            assert v.margin_mm >= t.info["margins"]["margin_mm"] - 0.1, (t.name, v)
            assert t.screw.length_mm >= max(35.0, t.info["sizing"]["length_min_mm"])
            assert t.info["medial_angle_deg"] >= 0.0


def test_placed_screws_reach_70_percent_of_the_pedicle_axis_measured_by_sections(plans):
    """The length rule checked by geometry the planner does not share: the pedicle axis by
    coronal sections and a ray cast (benchmarks.pedicle_slices). On the shared human L2 (a mean
    shape, mirror-symmetric to 0.7 mm) both sides read the same depth, 53-57 mm (the judge's
    former axis, the line of most room, read 52 and 62 mm: the superior articular process
    behind the pedicle), the reference's minimum is the same both sides, and every planned
    screw reaches 70 % of it (rounded up: the planner never takes the nearest length below)."""
    from benchmarks.pedicle_slices import slice_axis
    from benchmarks.reference_search import length_rule

    mesh, plan = plans["L2"]
    lengths = (20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0, 60.0)
    depth = {}
    for t in plan.trajectories:
        axis = slice_axis(mesh, plan.frame.T_vertebra_ct, t.info["side"])
        depth[t.info["side"]] = axis.depth_mm
        assert 0.0 <= axis.medial_deg <= 30.0 and axis.spread_mm[1] - axis.spread_mm[0] < 5.0
        assert not t.info["warnings"], t.info["warnings"]
        assert t.screw.length_mm >= 0.7 * axis.depth_mm, (t.name, axis.depth_mm)
        assert t.screw.length_mm >= length_rule(axis.depth_mm, lengths, 35.0).minimum_mm
    assert set(depth) == {"left", "right"}
    assert min(depth.values()) >= 53.0 and max(depth.values()) <= 57.0, depth
    assert abs(depth["left"] - depth["right"]) <= 1.5, depth
    rules = [length_rule(d, lengths, 35.0) for d in depth.values()]
    assert rules[0].minimum_mm == rules[1].minimum_mm == 40.0


def test_a_second_body_is_refused_and_a_cavity_named(tmp_path):
    """Two vertebrae in one mesh: refused naming the second body (one line, exit 2 from the
    command, nothing written); a void inside the body: named in every screw's notes."""
    from workflow.cli import main

    mesh = human("L3")
    other = mesh.copy()
    other.apply_translation([0.0, 0.0, 60.0])
    two = trimesh.util.concatenate([mesh, other])
    with pytest.raises(PlanningError, match="2 bodies"):
        plan_vertebra_full(two, "L3")
    path, out = tmp_path / "two.stl", tmp_path / "plan.json"
    two.export(path)
    assert main(["plan", "--mesh", str(path), "--auto", "--name", "L3", "--out", str(out)]) == 2
    assert not out.exists()
    void = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    void.invert()
    void.apply_translation(find_frame(mesh).to_ct(np.array([[0.0, -8.0, 0.0]]))[0])
    notes = check_one_body(trimesh.util.concatenate([mesh, void]))
    assert len(notes) == 1 and "inner cavity" in notes[0]
    assert check_one_body(mesh) == []
    # a body facing out inside the bone (an inclusion, a neighbour overlapping it) is no void
    solid = trimesh.creation.icosphere(subdivisions=2, radius=6.0)
    solid.apply_translation(find_frame(mesh).to_ct(np.array([[0.0, -8.0, 0.0]]))[0])
    with pytest.raises(PlanningError, match="2 bodies"):
        check_one_body(trimesh.util.concatenate([mesh, solid]))
