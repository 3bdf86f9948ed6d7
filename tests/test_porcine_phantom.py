"""The porcine phantom T10-T15 / L1-L6 (issue 22 item 1): its levels measure as the published
porcine morphometry, vary inside the published spread, and meet their neighbours across
facet joints; its CT path plans thoracic levels."""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np
import pytest

from common.errors import InputError
from navigation.planning.labelmap import LABEL_SCHEMES
from phantoms.facets import joint_gaps
from phantoms.porcine_morphometry import FIELDS, LUMBAR, PORCINE_LEVELS, THORACIC, morphometry
from phantoms.spine import level_poses, parse_levels, posed_levels
from phantoms.vertebra import (
    LEVELS,
    facet_joints,
    nominal_dims,
    varied_dims,
    vertebra_sdf,
)
from phantoms.vertebra_truth import measure_morphometry


def test_the_pigs_levels_and_their_names():
    assert LEVELS == PORCINE_LEVELS == THORACIC + LUMBAR
    assert parse_levels("all") == list(LEVELS) and len(LEVELS) == 12
    assert parse_levels("T14-L2") == ["T14", "T15", "L1", "L2"]
    assert parse_levels("t12") == ["T12"]
    for bad in ("T9", "T16", "L7", "L2-T14", "L1-L2-L3", "lumbar"):
        with pytest.raises(InputError):
            parse_levels(bad)
    # VerSe numbering, extended past its own T13 (28) for the pig's T14-T17.
    verse = LABEL_SCHEMES["verse"]
    assert [verse[k] for k in ("T12", "T13", "T14", "T15", "L1", "L6")] == [19, 28, 29, 30, 20, 25]
    assert len(set(verse.values())) == len(verse)


@pytest.mark.parametrize("level", PORCINE_LEVELS)
def test_each_nominal_level_measures_as_the_published_means(level):
    measured = measure_morphometry(nominal_dims(level))
    ref = morphometry(level)
    for field in FIELDS:
        # mm / deg; a thoracic superior process rises from its pedicle and adds up to 0.55 mm
        # to the isthmus height measured through it.
        tol = 0.6 if not field.endswith("_deg") else 0.01
        assert measured[field] == pytest.approx(ref.mean[field], abs=tol), field


def test_published_trends_hold_in_the_table():
    # Regional patterns both papers report: end plates widen caudally, the lumbar pedicles
    # widen from L1 to L6, the facets turn from coronal (thorax) to sagittal (lumbar).
    width = [morphometry(k).mean["body_width"] for k in PORCINE_LEVELS]
    assert np.all(np.diff(width) > 0)
    lumbar_pedicle = [morphometry(k).mean["pedicle_width"] for k in LUMBAR]
    assert np.all(np.diff(lumbar_pedicle) > 0)
    assert (
        morphometry("T10").mean["facet_angle_deg"] > 60 > morphometry("L1").mean["facet_angle_deg"]
    )


def test_seeded_variation_stays_within_one_published_sd():
    for seed in range(40):
        rng = np.random.default_rng(seed)
        for level in PORCINE_LEVELS:
            d = varied_dims(level, rng)
            nominal, ref = nominal_dims(level), morphometry(level)
            assert d.pedicle_medial_deg == pytest.approx(
                nominal.pedicle_medial_deg, abs=ref.sd["pedicle_angle_deg"] + 1e-9
            )
            for key, field in (
                ("pedicle_width", "pedicle_width"),
                ("body_half_width", "body_width"),
            ):
                rel = ref.sd[field] / ref.mean[field]
                assert abs(getattr(d, key) / getattr(nominal, key) - 1.0) <= rel + 1e-9
            if level in LUMBAR:
                assert 7.2 <= d.pedicle_width <= 8.8
    # Variation does happen: not every draw sits on the mean.
    spread = [varied_dims("T12", np.random.default_rng(s)).body_half_width for s in range(20)]
    assert np.std(spread) > 0.2


def _pair_overlap_points(cranial, T_cranial, caudal, T_caudal) -> int:
    """Grid points (0.5 mm) of the posterior elements inside both vertebrae."""
    T = np.linalg.inv(T_cranial) @ T_caudal
    z = np.arange(-cranial.body_half_height - 12.0, -cranial.body_half_height + 8.0, 0.5)
    x = np.arange(-22.0, 22.0, 0.5)
    y = np.arange(5.0, 40.0, 0.5)
    grid = np.stack(np.meshgrid(x, y, z, indexing="ij"), -1).reshape(-1, 3)
    in_cranial = vertebra_sdf(grid, cranial) < 0.0
    in_caudal = vertebra_sdf((grid - T[:3, 3]) @ T[:3, :3], caudal) < 0.0
    return int(np.sum(in_cranial & in_caudal))


@pytest.mark.parametrize("seed", [1, 5, pytest.param(9, marks=pytest.mark.slow)])
def test_facet_joints_meet_their_neighbour_across_a_gap(seed):
    levels = list(LEVELS)
    dims, poses, joints = posed_levels(levels, np.random.default_rng(seed))
    assert len(joints) == 2 * (len(levels) - 1)
    for joint in joints:
        assert 1.0 < joint["gap_mm"] < 1.6, joint  # the joint space, about 1-2 mm
    # Nowhere do two neighbours share bone (spot check: the thoracolumbar junction and L3-L4).
    for k in (4, 5, 8):
        assert _pair_overlap_points(dims[k], poses[k], dims[k + 1], poses[k + 1]) == 0
    # Thoracic joints coronal, lumbar ones sagittal: the superior facet's normal.
    t12 = next(j for j in facet_joints(dims[2]) if j.process == "superior")
    l3 = next(j for j in facet_joints(dims[8]) if j.process == "superior")
    assert abs(t12.normal[1]) > 0.9 and abs(l3.normal[0]) > 0.9


def test_without_the_spines_facet_shift_the_posed_joints_would_be_wrong():
    # The seeded poses move neighbours apart or together: the facet shift is what keeps the
    # joint space (a mutant that skipped it would fail the test above; this shows why).
    levels = ["L2", "L3", "L4", "L5"]
    rng = np.random.default_rng(3)
    dims = [varied_dims(k, rng) for k in levels]
    poses = level_poses(dims, rng)
    raw = []
    for k in range(3):
        d = replace(dims[k], inferior_facet_angle_deg=dims[k + 1].facet_angle_deg)
        raw += list(joint_gaps(d, poses[k], dims[k + 1], poses[k + 1]).values())
    dims_set, _, joints = posed_levels(levels, np.random.default_rng(3))
    set_gaps = [j["gap_mm"] for j in joints]
    assert np.ptp(raw) > 2.0 * np.ptp(set_gaps)
    assert asdict(dims_set[-1])["iap_shift_left_mm"] == 0.0  # the last level has no neighbour


@pytest.mark.slow
def test_a_thoracolumbar_phantom_scans_and_plans_from_its_label_map(tmp_path):
    from navigation.formats.mesh import load_mesh
    from navigation.formats.plan import load_plan
    from navigation.planning.margins import screw_margins
    from navigation.planning.raycast import raycasting_scene
    from phantoms.formats import read_truth
    from workflow.cli import main

    out = tmp_path / "phantom"
    assert main(["phantom", "--out", str(out), "--levels", "T14-L1", "--ct", "--seed", "3"]) == 0
    truth = read_truth(out / "truth.json")
    assert [j["levels"] for j in truth["facet_joints"][::2]] == ["T14-T15", "T15-L1"]
    plan_path = tmp_path / "plan.json"
    args = ["plan", "--seg", str(out / "labels.nii.gz"), "--ct", str(out / "ct.nii.gz")]
    assert main([*args, "--levels", "all", "--auto", "--out", str(plan_path)]) == 0
    plan = load_plan(plan_path)
    assert {t.name.split()[0] for t in plan} == {"T14", "T15", "L1"}
    for t in plan:
        level = t.name.split()[0]
        true = raycasting_scene(load_mesh(out / f"{level}_outer.stl"))
        m = screw_margins(true, t.entry_ct, t.direction, t.screw.length_mm, t.screw.diameter_mm)
        assert m.grade == "A" and m.margin_mm > 0.5, (t.name, m)
        assert 200 < t.info["wall_hu_mean"] < 1300, t.info["wall_hu_mean"]
        # A pig's thoracic pedicle (6-7 mm) takes a thinner screw than its lumbar one.
        assert t.screw.diameter_mm <= 5.0
