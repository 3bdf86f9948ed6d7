"""The 2D/3D registration's predicted TRE from the tracked C-arm's error budget (issue 35):
the first-order map on geometries whose answer is known, its Monte Carlo quantile, the budget
a user states, and the refusal over the bound."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import InputError
from navigation.imaging.fluoro_uncertainty import (
    TrackerBudget,
    predicted_tre_mm,
    predicted_tre_refusal,
    target_sensitivity,
    tracker_budget,
)
from navigation.tolerances import TOL
from robot.transforms import make_transform


def _views(sid_mm: float, sod_mm: float):
    """An AP (beam along ref +y) and a lateral (beam along ref +x) C-arm about the origin:
    K (3, 3), ``T_ref_carm`` (4, 4) and the marker on the detector (C-arm frame), each."""
    f = sid_mm / 0.5  # 0.5 mm pixels
    K = np.array([[f, 0.0, 128.0], [0.0, f, 128.0], [0.0, 0.0, 1.0]])
    # C-arm frame: x along u, y along v, z the beam; columns are its axes in ref.
    R_ap = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    R_lat = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    Ts = [make_transform(R, -sod_mm * R[:, 2]) for R in (R_ap, R_lat)]
    marker = np.array([0.0, 0.0, sid_mm])
    return [K, K], Ts, [marker, marker]


def _cloud(seed: int = 0, n: int = 300, radius_mm: float = 20.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-radius_mm, radius_mm, (n, 3))


TARGETS = np.array([[10.0, 5.0, -8.0], [-10.0, 5.0, -8.0], [0.0, -15.0, 12.0]])


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
)
def test_two_orthogonal_views_map_a_marker_translation_one_to_one(ap, lateral):
    """Nearly parallel beams (SID 1e6 mm): an AP marker error along ref x (the lateral's
    depth) moves every target 1:1; a lateral error along ref y likewise; along z, which both
    views see, the registration splits the two (their mean). Any other error of the AP (its
    depth, y) is invisible to it: the lateral decides y."""
    K, T, m = _views(1e6, 6e5)
    A = target_sensitivity(K, T, m, _cloud(), TARGETS)
    tau_ap, tau_lat = T[0][:3, :3].T @ np.array(ap), T[1][:3, :3].T @ np.array(lateral)
    e = np.r_[tau_ap, 0.0, 0.0, 0.0, tau_lat, 0.0, 0.0, 0.0]  # translations, C-arm frames
    moves = (A @ e).reshape(-1, 3)
    expected = np.array([ap[0], lateral[1], 0.5 * (ap[2] + lateral[2])])
    np.testing.assert_allclose(moves, np.tile(expected, (len(TARGETS), 1)), atol=2e-3)  # mm


def test_at_a_c_arms_real_geometry_the_unshared_translation_still_maps_nearly_one_to_one():
    """SID 1000 mm, the patient 600 mm from the source: the lateral's perspective now sees its
    depth a little (magnification), so the AP's 1 mm along x moves the targets 0.9-1.0 mm."""
    K, T, m = _views(1000.0, 600.0)
    A = target_sensitivity(K, T, m, _cloud(), TARGETS)
    e = np.zeros(12)
    e[:3] = T[0][:3, :3].T @ np.array([1.0, 0.0, 0.0])
    moves = (A @ e).reshape(-1, 3)
    assert np.all(moves[:, 0] > 0.9) and np.all(moves[:, 0] <= 1.0 + 1e-6), moves
    assert np.all(np.abs(moves[:, 1:]) < 0.1), moves


def test_a_marker_rotation_moves_the_patient_by_its_lever_arm():
    """0.05 deg at the marker on the detector, 400 mm from the isocentre, is a 0.35 mm move
    across the beam there: the AP turned about its u axis moves the targets along v (ref z,
    seen by both views: half of it)."""
    K, T, m = _views(1e6, 1e6 - 400.0)  # parallel beams, the marker 400 mm beyond the iso
    A = target_sensitivity(K, T, m, _cloud(), TARGETS)
    e = np.zeros(12)
    e[3] = np.radians(0.05)  # about the AP's x (u) axis, at its marker
    moves = (A @ e).reshape(-1, 3)
    lever = 400.0 * np.radians(0.05)
    # At the targets' centre exactly half; about it the tilted view turns the pose a little.
    assert np.mean(np.abs(moves[:, 2])) == pytest.approx(0.5 * lever, rel=0.01)
    np.testing.assert_allclose(np.abs(moves[:, 2]), 0.5 * lever, rtol=0.05)


def test_the_quantile_of_an_isotropic_error_is_the_chi_distributions():
    """One target moved 1:1 by shot 1's translation: its error is |N(0, s^2 I3)|, whose 95 %
    value is s sqrt(7.815) (chi-square, 3 degrees of freedom)."""
    A = np.zeros((3, 12))
    A[:, :3] = np.eye(3)
    budget = TrackerBudget(0.3, 0.0)
    assert predicted_tre_mm(A, budget, 0.95) == pytest.approx(0.3 * np.sqrt(7.815), rel=0.03)
    assert predicted_tre_mm(A, budget, 0.95) == predicted_tre_mm(A, budget, 0.95)  # seeded
    assert predicted_tre_mm(A, TrackerBudget(0.0, 0.0), 0.95) == 0.0


def test_a_predicted_tre_over_the_bound_is_refused_naming_the_figure_and_the_budget():
    bound, budget = TOL.max_tre_mm, TrackerBudget(0.2, 0.05)
    assert predicted_tre_refusal(bound, budget) is None
    assert predicted_tre_refusal(0.5 * bound, budget) is None
    reason = predicted_tre_refusal(bound + 0.04, budget)
    assert reason is not None and "\n" not in reason
    assert f"{bound + 0.04:.2f} mm" in reason and "0.2 mm / 0.05 deg" in reason
    assert predicted_tre_refusal(float("nan"), budget) is not None  # nothing predicted: refused
    assert predicted_tre_refusal(1.04, budget, 1.0) is not None  # --max-tre-mm 1
    assert predicted_tre_refusal(1.04, budget) is None  # the default: TOL.max_tre_mm, 2 mm


@pytest.mark.parametrize("mm, deg", [(-0.1, 0.05), (0.2, -1.0), (6.0, 0.05), (0.2, float("nan"))])
def test_a_stated_budget_out_of_range_is_refused(mm, deg):
    with pytest.raises(InputError, match="--carm-tracking-error"):
        tracker_budget(mm, deg, "--carm-tracking-error")
    assert tracker_budget(0.1, 0.025, "x") == TrackerBudget(0.1, 0.025)
