"""The largest safe screw and the length rule (navigation.planning.sizing), and level names
(navigation.planning.levels)."""

from __future__ import annotations

import numpy as np
import pytest

from anatomy_helpers import human
from common.errors import InputError
from navigation.formats.catalogue import load_catalogue
from navigation.formats.mesh import load_mesh
from navigation.planning.autoplan import breach_context, plan_vertebra_full
from navigation.planning.levels import level_index, parse_range, region_of
from navigation.planning.margins import screw_margins
from navigation.planning.raycast import raycasting_scene
from navigation.planning.sizing import MAX_ENTRY_ZONE_MM, length_window
from navigation.screws import Catalogue


def test_length_rule_is_bounded_below_by_the_pedicle_axis_depth_and_the_level():
    """The shortest acceptable screw is the shortest catalogue length that reaches 70 % of the
    axis's depth (rounded up, never to the nearest below it), never under the level's minimum;
    the longest is within 80 %; where no length lies between, the minimum alone if it stops
    3 mm short of the anterior cortex, else refused."""
    c = load_catalogue()  # 20-60 mm in 5 mm steps; lumbar 35, thoracic 25, porcine 20
    w, _ = length_window(60.0, "lumbar", c, 0.8)  # 42 -> 45; 48 -> 45
    assert w.lengths_mm == (45.0,) and w.minimum_mm == 45.0
    w, _ = length_window(66.0, "lumbar", c, 0.8)  # 46.2 -> 50; 52.8 -> 50
    assert w.lengths_mm == (50.0,)
    w, _ = length_window(75.0, "thoracic", c, 0.8)  # 52.5 -> 55; 60
    assert w.lengths_mm == (60.0, 55.0)
    w, _ = length_window(64.0, "lumbar", c, 0.8)  # 44.8 -> 45; 51.2 -> 50
    assert w.lengths_mm == (50.0, 45.0)
    w, _ = length_window(51.0, "lumbar", c, 0.8)  # 35.7 -> 40; 40.8 -> 40
    assert w.lengths_mm == (40.0,)
    w, _ = length_window(48.0, "lumbar", c, 0.8)  # 33.6 -> 35; 38.4 -> 35
    assert w.lengths_mm == (35.0,)
    # No length between 70 and 80 %: the minimum alone (never the 40 mm under 70 % of 58).
    w, _ = length_window(58.0, "lumbar", c, 0.8)  # 40.6 -> 45; 46.4 -> 45
    assert w.lengths_mm == (45.0,) and not w.allows(40.0, 80.0)
    # The level minimum above 80 % of the depth: the minimum if it stops 3 mm short.
    w, _ = length_window(40.0, "lumbar", c, 0.8)
    assert w.lengths_mm == (35.0,) and w.level_min_mm == 35.0
    assert not w.allows(30.0, 60.0)  # never under the minimum, on any line
    # ... and refused, naming the depth and the minimum, where it does not.
    w, why = length_window(37.0, "lumbar", c, 0.8)
    assert w is None and "37.0 mm deep" in why and "35 mm" in why
    # A porcine vertebra (body taller than deep): the porcine minimum, the fraction rule.
    w, _ = length_window(28.0, "lumbar", c, 0.8, porcine=True)  # 19.6 -> 20; 22.4
    assert w.lengths_mm == (20.0,)
    # 31 mm deep (bench_sizing's pig L2 by sections): 21.7 -> 25, above 80 % (24.8) and
    # 3 mm short of the cortex: 25 alone; the nearest, 20 mm, is 65 % of it.
    w, _ = length_window(31.0, "lumbar", c, 0.8, porcine=True)
    assert w.lengths_mm == (25.0,) and w.allows(25.0, 28.0) and not w.allows(20.0, 40.0)
    w, why = length_window(27.0, "lumbar", c, 0.8, porcine=True)  # 18.9 -> 20; 21.6
    assert w.lengths_mm == (20.0,)
    w, why = length_window(36.5, "lumbar", c, 0.8, porcine=True)  # 25.55 -> 30; 29.2
    assert w.lengths_mm == (30.0,)  # 30 alone: 3 mm short of the cortex (33.5)
    w, why = length_window(22.0, "lumbar", c, 0.8, porcine=True)  # the 20 mm minimum > 19
    assert w is None and "22.0 mm deep" in why and "20 mm" in why
    w, _ = length_window(30.0, "lumbar", c, 0.8)  # the same depth, human: refused
    assert w is None
    # The longest catalogue screw short of 70 %: refused, naming it.
    w, why = length_window(90.0, "lumbar", c, 0.8)
    assert w is None and "60 mm" in why and "70 %" in why
    # A catalogue's own minima replace the defaults.
    own = Catalogue(c.diameters_mm, c.lengths_mm, "", {"lumbar": 40})
    assert length_window(48.0, "lumbar", own, 0.8)[0].lengths_mm == (40.0,)
    # Every window's shortest reaches 70 % of its depth (the rule's floor), 20-90 mm.
    for depth in np.arange(20.0, 90.0, 0.25):
        for region, porcine in (("lumbar", False), ("thoracic", False), ("lumbar", True)):
            w, _ = length_window(float(depth), region, c, 0.8, porcine)
            assert w is None or min(w.lengths_mm) >= 0.7 * depth - 1e-9, (depth, region)


def test_a_line_too_short_for_the_minimum_is_no_candidate():
    """The rule on each screw's own line: a diverging line whose own chord is 28 mm takes no
    lumbar screw (issue 36: a 7.0 x 20 mm screw in an L5), though the axis is 60 mm deep."""
    c = load_catalogue()
    w, _ = length_window(60.0, "lumbar", c, 0.8)
    assert not w.allows(40.0, 28.0) and not w.allows(20.0, 28.0)
    assert w.allows(45.0, 56.25) and not w.allows(45.0, 56.0) and not w.allows(40.0, 50.0)
    assert not w.allows(35.0, 70.0) and w.lengths_mm == (45.0,)
    w, _ = length_window(40.0, "lumbar", c, 0.8)  # the minimum, 3 mm short of the cortex
    assert w.allows(35.0, 38.0) and not w.allows(35.0, 37.9)


@pytest.mark.parametrize(
    ("name", "region"),
    [
        ("T11", "thoracic"),
        ("L3 left", "lumbar"),
        ("pig s2 T16", "thoracic"),
        ("L6", "lumbar"),
        ("S1", "sacral"),
        ("C7", "cervical"),
        ("label 22", None),
        ("T18", None),
        ("vertebra", None),
    ],
)
def test_region_of_a_level_name(name, region):
    assert region_of(name) == region


def test_level_ranges_in_anatomical_order():
    present = ["L5", "T12", "L1", "T11", "L2", "L4", "L3", "T10"]
    assert parse_range("T11-L2", present) == ["T11", "T12", "L1", "L2"]
    assert parse_range("all", present) == ["T10", "T11", "T12", "L1", "L2", "L3", "L4", "L5"]
    assert parse_range("L3", present) == ["L3"]
    assert parse_range("T12,L4-L5", present) == ["T12", "L4", "L5"]
    assert level_index("T16") < level_index("L1") < level_index("L6") < level_index("S1")
    for bad, words in (
        ("L5-T10", "cranial-to-caudal"),
        ("T10-X5", "all, a level"),
        ("T19", "level names"),
        ("T9-L5", "not present"),
        ("", "at least one"),
    ):
        with pytest.raises(InputError, match=words):
            parse_range(bad, present)


@pytest.fixture(scope="module")
def plans():
    return {lvl: (human(lvl), plan_vertebra_full(human(lvl), lvl)) for lvl in ("L3", "L5")}


def test_the_planned_screw_is_the_largest_on_its_line_and_keeps_the_rule(plans):
    """A screw one catalogue step thicker does not keep the margin on the planned line at the
    planned length (else diameter was left in the pedicle); the length is in the window."""
    catalogue = load_catalogue()
    for mesh, plan in plans.values():
        scene = raycasting_scene(mesh)
        context = breach_context(plan.frame)
        for t in plan.trajectories:
            sizing = t.info["sizing"]
            depth = sizing["pedicle_axis_depth_mm"]
            path = t.info["path_to_anterior_cortex_mm"]
            assert t.screw.length_mm <= max(0.8 * path, sizing["length_min_mm"]) + 1e-9
            assert t.screw.length_mm >= max(35.0, sizing["length_min_mm"])  # lumbar
            assert t.screw.length_mm >= 0.7 * depth - 5.0  # within a step of 70 % of it
            assert t.info["medial_angle_deg"] >= 0.0
            assert not sizing["porcine"] and sizing["length_floor_mm"] == 35.0
            assert t.info["margins"]["full_entry_mm"] <= MAX_ENTRY_ZONE_MM
            bigger = [d for d in catalogue.diameters_mm if d > t.screw.diameter_mm]
            if bigger:
                m = screw_margins(
                    scene,
                    t.entry_ct,
                    t.direction,
                    t.screw.length_mm,
                    bigger[0],
                    None,
                    context,
                )
                assert m.grade != "A" or m.margin_mm < 1.0, (t.name, m)
            # The entry is through the posterior elements, behind the canal's posterior wall.
            entry_v = plan.frame.to_vertebra(t.entry_ct[None])[0]
            arch_front = plan.frame.canal_center_vertebra[1] + plan.frame.canal_half_depth_mm
            assert entry_v[1] >= arch_front


def test_human_lumbar_screws_fill_the_pedicle(plans):
    """The mean human L3 and L5 (shared anatomy) take the catalogue's largest lumbar screws
    where the bone allows: measured against the exhaustive search (benchmarks.bench_sizing),
    L3 8.0-8.5 mm and L5 8.5 mm fit with the 1.0 mm margin; the planner's earlier sizing on the
    corridor's centre gave L5 5.0-5.5 mm."""
    l3 = [t.screw.diameter_mm for t in plans["L3"][1].trajectories]
    l5 = [t.screw.diameter_mm for t in plans["L5"][1].trajectories]
    assert min(l3) >= 7.5 and min(l5) >= 8.0
    for _, plan in plans.values():
        for t in plan.trajectories:
            assert not t.info["warnings"] and t.info["margins"]["grade"] == "A"
            assert t.info["margins"]["margin_mm"] >= 1.0 - 1e-6
            assert 0.0 < t.info["medial_angle_deg"] < 35.0
            assert np.isfinite(t.info["sizing"]["grid_diameter_mm"])


def _thoracic_like(pedicle_width: float, path):
    """A vertebra with thoracic pedicles from the phantom's model: narrow and tall, converging
    little (human mid-thoracic pedicles are 4-7 mm wide and 10-14 mm tall, 5-10 deg medial:
    Zindrick et al. 1987)."""
    from dataclasses import replace

    from phantoms.vertebra import mesh_vertebra, nominal_dims

    d = replace(
        nominal_dims("L1"),
        pedicle_width=pedicle_width,
        pedicle_height=12.0,
        pedicle_medial_deg=6.0,
    )
    mesh_vertebra(d, 0.5).outer.export(path)
    return load_mesh(path)  # as a user's file is read


def test_a_thoracic_vertebra_gets_thoracic_screws_and_a_hopeless_one_is_refused(tmp_path):
    """Nothing assumes lumbar proportions: a thoracic-sized vertebra named T11 gets a thin
    screw that keeps the margin (the phantom model's body is a pig's: the porcine minimum);
    one with 3.5 mm pedicles has no screw that keeps 1.0 mm, and the command refuses that
    vertebra naming the best it found instead of
    planning a 3.5 mm screw outside the margin."""
    from workflow.cli import main

    plan = plan_vertebra_full(_thoracic_like(6.0, tmp_path / "T11.stl"), "T11")
    for t in plan.trajectories:
        assert not t.info["warnings"], t.info["warnings"]
        assert t.info["margins"]["grade"] == "A" and t.info["margins"]["margin_mm"] >= 1.0
        assert 3.5 <= t.screw.diameter_mm <= 4.5  # a 6 mm pedicle less 2 x 1 mm
        assert t.info["sizing"]["region"] == "thoracic"
        # The phantom's model has a pig's body (taller than deep): the porcine minimum.
        assert t.info["sizing"]["porcine"]
        assert t.info["sizing"]["length_floor_mm"] == 20.0
        assert t.screw.length_mm >= t.info["sizing"]["length_min_mm"]
    mesh = tmp_path / "T8.stl"
    _thoracic_like(3.5, mesh)
    out = tmp_path / "plan.json"
    assert main(["plan", "--mesh", str(mesh), "--auto", "--name", "T8", "--out", str(out)]) == 2
    assert not out.exists()
