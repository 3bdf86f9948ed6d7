"""Issue 35 item 4: a 2D/3D registration's image bounds depend on its shot set. Each shot is an
AP or a lateral, or an oblique (its beam, at the optimum in the CT, further than
``TOL.fluoro_oblique_deg`` from both axes: :func:`oblique_views`), and is held to its kind's
floor at the joint optimum; the mean of the shots' own similarity to the mean of their kinds'
bounds (``TOL.fluoro_shot_bounds``). An AP and a lateral are judged exactly as before.
Decisions only: no image is rendered (the figures are the acceptance's inputs)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from navigation.imaging.fluoro_acceptance import (
    FluoroRegistrationError,
    check_fluoro_result,
    shot_set_bounds,
)
from navigation.imaging.fluoro_registration import FluoroResult
from navigation.imaging.fluoro_similarity import beams_in_ct, oblique_views
from navigation.tolerances import TOL
from robot.transforms import make_transform

AP, LATERAL = (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)  # beams in the CT (LPS)


def _beam(deg: float, axis=(0.0, 0.0, 1.0), base=AP) -> tuple[float, ...]:
    """``base`` turned ``deg`` about ``axis``: about z an oblique, about x a cranial tilt."""
    return tuple(Rotation.from_rotvec(np.radians(deg) * np.asarray(axis)).apply(base))


OBLIQUE_45, OBLIQUE_M45 = _beam(45.0), _beam(-45.0)


def _result(shots, alone, beams, apart=None) -> FluoroResult:
    """An optimum's figures: each shot's similarity at it and alone, its beams (None: unknown)."""
    apart = apart or (TOL.max_fluoro_view_disagreement_mm / 4,) * len(shots)
    sim = float(np.mean(shots))
    return FluoroResult(
        np.eye(4), sim, 10, tuple(shots), None, tuple(alone), tuple(apart), beams_ct=beams
    )


def test_a_beam_is_an_oblique_beyond_the_bound_from_both_axes():
    """AP and lateral beams either way, and within the bound of them, are not obliques; 45 deg
    between them, a 30 deg cranial tilt, and just past the bound, are (0.5 deg either side)."""
    edge = TOL.fluoro_oblique_deg
    principal = [AP, LATERAL, (0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), _beam(edge - 0.5)]
    principal += [_beam(edge - 0.5, (1.0, 0.0, 0.0)), _beam(-(edge - 0.5), base=LATERAL)]
    oblique = [OBLIQUE_45, OBLIQUE_M45, _beam(30.0, (1.0, 0.0, 0.0)), _beam(edge + 0.5)]
    oblique += [_beam(90.0 - edge - 0.5)]
    assert oblique_views(principal, edge) == (False,) * len(principal)
    assert oblique_views(oblique, edge) == (True,) * len(oblique)


def test_beams_in_ct_are_the_c_arm_beams_seen_from_the_ct():
    """At ``T_ref_ct`` (the CT turned 30 deg about z), a C-arm whose beam is the ref's y axis
    looks along the CT's y turned back by 30 deg; unit length."""
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    T_ref_ct = make_transform(R, np.array([5.0, -3.0, 40.0]))
    T_ref_carm = make_transform(Rotation.from_euler("x", -90, degrees=True).as_matrix(), np.ones(3))
    (beam,) = beams_in_ct(T_ref_ct, [T_ref_carm])
    np.testing.assert_allclose(beam, R.T @ T_ref_carm[:3, 2], atol=1e-12)
    assert np.linalg.norm(beam) == pytest.approx(1.0)


def test_an_ap_and_a_lateral_keep_the_bounds_they_were_set_with():
    """Two principal shots: the floor 0.80 at the joint optimum and the views' mean bound
    0.945, the values frozen on bench_fluoro_independent's group 0 (docs/results.md); unknown
    beams are judged so."""
    assert TOL.fluoro_shot_bounds((False, False)) == (True, 0.80, 0.945)
    assert shot_set_bounds(_result((0.98, 0.98), (0.98, 0.98), None)) == (True, 0.80, 0.945)
    found = _result((0.98, 0.98), (0.98, 0.98), (AP, LATERAL))
    assert shot_set_bounds(found) == (True, 0.80, 0.945)


# The tuned value (navigation/tolerances.py says how it was set); a change is a re-tuning.
OBLIQUE_OWN = 0.896


def test_three_or_four_shots_hold_each_floor_alone_and_the_mean_of_their_kinds():
    """The oblique's bound as tuned (``bench_fluoro_shot_sets``, group 21), under the
    principal one; three and four shots hold the floor in each shot alone, and their own bound
    is the mean of their kinds'."""
    vo = TOL.min_fluoro_oblique_view_similarity
    assert vo == OBLIQUE_OWN and 0.85 < vo < TOL.min_fluoro_view_similarity
    joint, floor, own = TOL.fluoro_shot_bounds((False, False, True))
    assert (joint, floor) == (False, 0.80) and own == pytest.approx((2 * 0.945 + vo) / 3)
    joint, floor, own = TOL.fluoro_shot_bounds((False, False, True, True))
    assert (joint, floor) == (False, 0.80) and own == pytest.approx((0.945 + vo) / 2)
    assert TOL.fluoro_shot_bounds((False, False, False))[0] is False  # the count, not the kind


SETS = [(AP, LATERAL, OBLIQUE_45), (AP, LATERAL, OBLIQUE_45, OBLIQUE_M45)]
# Tuning group 21 (docs/measured/fluoro_shot_sets_rows_s7-35_tuning.jsonl): each shot alone at
# the neighbouring vertebra (trial 0 started at L4, at L2), and trial 5, the right pose whose
# figures lay lowest (TRE 0.87 / 0.68 mm): at the joint optimum, alone.
NEIGHBOUR_ALONE = {
    3: ((0.892, 0.910, 0.852), (0.922, 0.928, 0.858)),
    4: ((0.893, 0.908, 0.852, 0.836), (0.911, 0.928, 0.857, 0.876)),
}
RIGHT_LOWEST = {
    3: ((0.985, 0.897, 0.829), (0.989, 0.924, 0.914)),
    4: ((0.987, 0.900, 0.817, 0.892), (0.989, 0.925, 0.914, 0.909)),
}


@pytest.mark.parametrize("beams", SETS)
def test_the_tuning_groups_lowest_right_pose_is_accepted_and_the_former_rule_refused_it(beams):
    """Trial 5 of group 21 (three shots: the views' mean 0.942, under the former 0.945)."""
    shots, alone = RIGHT_LOWEST[len(beams)]
    check_fluoro_result(_result(shots, alone, beams), 3.0)
    if len(beams) == 3:
        with pytest.raises(FluoroRegistrationError, match=r"under the acceptance bound 0\.945"):
            check_fluoro_result(_result(shots, alone, None), 3.0)


@pytest.mark.parametrize("beams", SETS)
def test_a_right_pose_the_former_bounds_refused_is_accepted_by_its_sets_bounds(beams):
    """s6-35's refused right answers (group 1: an oblique at 0.74-0.78 at the joint optimum,
    0.91 alone; the views' mean 0.942 under 0.945) at their set's bounds +0.002: accepted; the
    same figures with the beams unknown (two principal shots' rules) refused."""
    n = len(beams)
    _, floor, own = TOL.fluoro_shot_bounds(oblique_views(beams, TOL.fluoro_oblique_deg))
    shots = [0.95, 0.90] + [0.76] * (n - 2)
    alone = [0.975, 0.965] + [0.0] * (n - 2)
    share = ((own + 0.002) * n - sum(alone)) / (n - 2)  # the obliques' own, the mean just over
    alone[2:] = [share] * (n - 2)
    assert floor + 0.05 < share < 0.945
    check_fluoro_result(_result(shots, alone, beams), 3.0)
    with pytest.raises(FluoroRegistrationError, match=f"under the acceptance bound {0.945:.3f}"):
        check_fluoro_result(_result([0.95, 0.90] + [0.85] * (n - 2), alone, None), 3.0)


@pytest.mark.parametrize("beams", SETS)
def test_a_shot_set_with_obliques_refuses_under_its_kinds_bounds(beams):
    """The views' mean 0.002 under the set's bound; one shot alone 0.005 under the floor (the
    others high); the neighbouring vertebra's figures on group 21: each refused naming its
    bound."""
    n = len(beams)
    _, floor, own = TOL.fluoro_shot_bounds(oblique_views(beams, TOL.fluoro_oblique_deg))
    shots = [0.95, 0.90] + [0.76] * (n - 2)
    under = [own - 0.002] * n
    low = [0.99, 0.99, floor - 0.005] + [0.99] * (n - 3)
    l4, l2 = NEIGHBOUR_ALONE[n]
    cases = [
        (under, f"each registered alone, match at .* under the acceptance bound {own:.3f}"),
        (low, f"shot 3 of {n}, registered alone, matches at .* under the acceptance bound 0.80"),
        (l4, f"under the acceptance bound {own:.3f}"),
        (l2, f"under the acceptance bound {own:.3f}"),
    ]
    for alone, message in cases:
        found = _result(shots, alone, beams)
        with pytest.raises(FluoroRegistrationError, match=message) as refused:
            check_fluoro_result(found, 3.0)
        assert refused.value.result is found


def test_the_predicted_tre_refusal_names_the_next_shot_for_the_limit():
    """Under ``--max-tre-mm 1``: two shots are told to add a third (oblique:45), three a fourth
    (oblique:-45); one line each."""
    from navigation.imaging.fluoro_uncertainty import TrackerBudget, predicted_tre_refusal

    two = predicted_tre_refusal(1.04, TrackerBudget(), 1.0, shots=2)
    three = predicted_tre_refusal(1.02, TrackerBudget(), 1.0, shots=3)
    assert "these 2 shots" in two and "add a third shot from another angle, oblique:45" in two
    assert "these 3 shots" in three and "add a fourth shot" in three and "oblique:-45" in three
    assert "\n" not in two + three
    assert predicted_tre_refusal(0.74, TrackerBudget(), 1.0, shots=4) is None
