"""The 2D/3D registration's predicted TRE counts the registration's own error (issue 35,
item 4): each shot's image match off by ``TOL.fluoro_image_sigma_mm`` per axis, propagated
through the same least-squares map as the tracked C-arm's error, on geometries whose answer is
known, and in the product's prediction of a registration (``shots_predicted_tre_mm``)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.optimize import brentq

from navigation.imaging.fluoro_uncertainty import (
    TrackerBudget,
    image_sensitivity,
    predicted_tre_mm,
    shots_predicted_tre_mm,
)
from navigation.tolerances import TOL
from robot.transforms import make_transform

TARGETS = np.array([[10.0, 5.0, -8.0], [-10.0, 5.0, -8.0], [0.0, -15.0, 12.0]])


def _views(sid_mm: float, sod_mm: float):
    """An AP (beam along ref +y; image u = ref x, v = ref -z) and a lateral (beam along ref
    +x; u = ref y, v = ref -z) about the origin, 0.5 mm pixels: K (3, 3) and ``T_ref_carm``."""
    f = sid_mm / 0.5
    K = np.array([[f, 0.0, 128.0], [0.0, f, 128.0], [0.0, 0.0, 1.0]])
    R_ap = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    R_lat = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    return [K, K], [make_transform(R, -sod_mm * R[:, 2]) for R in (R_ap, R_lat)]


def _three_views():
    """Parallel beams: the AP and the lateral of :func:`_views` and an oblique between them
    (beam along ref (1, 1, 0) / sqrt 2; u = (1, -1, 0) / sqrt 2, v = ref -z)."""
    K, T = _views(1e6, 6e5)
    R = np.column_stack(
        [[1.0, -1.0, 0.0] / np.sqrt(2), [0.0, 0.0, -1.0], [1.0, 1.0, 0.0] / np.sqrt(2)]
    )
    return K + [K[0]], T + [make_transform(R, -6e5 * R[:, 2])]


def _translation_map(T: list, w: list) -> np.ndarray:
    """(3, 2S): the weighted least-squares translation that explains each view's image shift
    (u, v) of parallel beams: ``(sum w P^T P)^-1 [w_k P_k^T]``, ``P_k`` the view's (u, v) axes
    in ref (2, 3): the closed form, written apart from the product's map."""
    P = [Tk[:3, :2].T for Tk in T]
    N = sum(wk * Pk.T @ Pk for wk, Pk in zip(w, P, strict=True))
    return np.linalg.solve(N, np.hstack([wk * Pk.T for wk, Pk in zip(w, P, strict=True)]))


def _cloud(seed: int = 0, n: int = 300, radius_mm: float = 20.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-radius_mm, radius_mm, (n, 3))


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4))
def test_an_image_shift_moves_the_targets_by_what_its_view_alone_sees(s):
    """Parallel beams: the AP's image shifted along u (ref x, which only the AP sees) moves
    every target by as much along x; the lateral's along u (ref y) along y; a shift along v
    (ref -z, seen by both) is split between the two views (their mean)."""
    K, T = _views(1e6, 6e5)
    B = image_sensitivity(K, T, _cloud(), TARGETS)
    assert B.shape == (3 * len(TARGETS), 4)
    moves = (B @ np.array(s)).reshape(-1, 3)
    expected = np.array([s[0], s[2], -0.5 * (s[1] + s[3])])
    np.testing.assert_allclose(moves, np.tile(expected, (len(TARGETS), 1)), atol=2e-3)  # mm


@pytest.mark.parametrize("w", [1.0, 0.3])
def test_an_obliques_weight_sets_its_share_of_the_joint_optimum(w):
    """AP, lateral and an oblique (weight ``w``): each view's image shift moves the targets by
    the weighted least-squares translation (closed form); an oblique of weight 0.3 pulls the
    targets less than one of weight 1 (its u shift: w / (sqrt 2 (1 + w)) along x)."""
    K, T = _three_views()
    B = image_sensitivity(K, T, _cloud(), TARGETS, [1.0, 1.0, w])
    M = _translation_map(T, [1.0, 1.0, w])
    np.testing.assert_allclose(
        B.reshape(len(TARGETS), 3, 6), np.tile(M, (len(TARGETS), 1, 1)), atol=5e-3
    )
    assert M[0, 4] == pytest.approx(w / (np.sqrt(2.0) * (1.0 + w)))


def test_at_a_c_arms_geometry_the_shift_is_stated_at_the_targets_centre():
    """SID 1000 mm, the patient 600 mm from the source: 1 mm of the AP's image at the targets'
    centre (1.67 mm on the detector) still moves the targets' centre 1 mm along x."""
    K, T = _views(1000.0, 600.0)
    B = image_sensitivity(K, T, _cloud(), TARGETS)
    centre = B.reshape(len(TARGETS), 3, 4).mean(axis=0)  # targets' mean move per shift
    assert centre[0, 0] == pytest.approx(1.0, abs=0.02)
    assert np.all(np.abs(centre[1:, 0]) < 0.05), centre


def test_the_quantile_of_one_shots_image_error_is_the_rayleigh_distributions():
    """One target moved 1:1 by shot 1's image shift (u, v): its error is |N(0, s^2 I2)|, whose
    95 % value is s sqrt(-2 ln 0.05); the tracker's map zero; without the image term: 0."""
    A, B = np.zeros((3, 12)), np.zeros((3, 4))
    B[0, 0] = B[1, 1] = 1.0
    none = TrackerBudget(0.0, 0.0)
    value = predicted_tre_mm(A, none, 0.95, image=B, image_sigma_mm=0.3)
    assert value == pytest.approx(0.3 * np.sqrt(-2.0 * np.log(0.05)), rel=0.03)
    assert predicted_tre_mm(A, none, 0.95, image=B, image_sigma_mm=0.0) == 0.0
    assert predicted_tre_mm(A, none, 0.95) == 0.0


def test_the_tracker_figure_alone_is_unchanged_by_an_image_term_of_zero():
    """The image errors are drawn after the marker errors: sigma 0 reproduces the tracker's
    own figure exactly (the seeded draws are the same)."""
    A = np.random.default_rng(3).normal(size=(6, 12))
    B = np.random.default_rng(4).normal(size=(6, 4))
    budget = TrackerBudget()
    alone = predicted_tre_mm(A, budget)
    assert predicted_tre_mm(A, budget, image=B, image_sigma_mm=0.0) == alone
    assert predicted_tre_mm(A, budget, image=B, image_sigma_mm=0.2) > alone


def _bone_ct():
    """A 1 mm CT (LPS ct = -RAS x, y) holding a 30 mm cube of bone about the origin."""
    hu = np.full((61, 61, 61), -1000.0)
    hu[15:46, 15:46, 15:46] = 700.0
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    affine[:3, 3] = [-30.0, -30.0, -30.0]
    return hu, affine


def _stub_shots(K: list, T: list, sid_mm: float = 1e6) -> list:
    """What ``shots_predicted_tre_mm`` reads of a shot: its intrinsics, SID and C-arm pose."""
    return [
        SimpleNamespace(
            carm=SimpleNamespace(intrinsics=lambda k=k: k, sid_mm=sid_mm), T_ref_carm=lambda t=t: t
        )
        for k, t in zip(K, T, strict=True)
    ]


def test_the_products_prediction_weighs_an_oblique_by_the_tolerance():
    """AP, lateral and an oblique: ``shots_predicted_tre_mm`` classes the oblique by its beam
    in the CT and weighs it ``TOL.fluoro_oblique_weight`` in both maps (the same figure as the
    maps weighted by hand, to the bit); equal weights would predict less."""
    from navigation.imaging.fluoro_uncertainty import (
        bone_points_ct,
        shot_weights,
        target_sensitivity,
    )
    from robot.transforms import transform_points

    assert 0.0 < TOL.fluoro_oblique_weight < 1.0
    K, T = _three_views()
    hu, affine = _bone_ct()
    T_ref_ct, targets_ct = np.diag([-1.0, -1.0, 1.0, 1.0]), TARGETS * np.array([-1.0, -1.0, 1.0])
    assert shot_weights(T_ref_ct, T) == [1.0, 1.0, TOL.fluoro_oblique_weight]
    budget = TrackerBudget()
    value = shots_predicted_tre_mm(T_ref_ct, hu, affine, _stub_shots(K, T), targets_ct, 5.0, budget)
    points = transform_points(T_ref_ct, bone_points_ct(hu, affine, targets_ct, 5.0))
    m = [np.array([0.0, 0.0, 1e6])] * 3

    def by_hand(w):
        A = target_sensitivity(K, T, m, points, TARGETS, w)
        return predicted_tre_mm(A, budget, image=image_sensitivity(K, T, points, TARGETS, w))

    assert value == by_hand([1.0, 1.0, TOL.fluoro_oblique_weight])
    assert value > 1.01 * by_hand([1.0, 1.0, 1.0])


def test_the_products_prediction_counts_the_image_match_error():
    """``shots_predicted_tre_mm`` with no tracker error (budget 0) predicts what each shot's
    image-match error alone does: for an AP and a lateral of parallel beams every target moves
    by (s_ap_u, s_lat_u, -(s_ap_v + s_lat_v) / 2), so the 95 % value is that of
    |N(0, diag(1, 1, 1/2) sigma^2)|, computed here by quadrature. Dropping the term predicts 0."""
    assert TOL.fluoro_image_sigma_mm > 0.0
    K, T = _views(1e6, 6e5)
    shots = _stub_shots(K, T)
    hu, affine = _bone_ct()
    targets_ct = TARGETS * np.array([-1.0, -1.0, 1.0])  # the same points in ct (LPS) as ref
    T_ref_ct = np.diag([-1.0, -1.0, 1.0, 1.0])  # ref = RAS-like: x, y flipped from ct
    value = shots_predicted_tre_mm(
        T_ref_ct, hu, affine, shots, targets_ct, 5.0, TrackerBudget(0, 0)
    )

    def cdf(r: float) -> float:  # P(|N(0, diag(1, 1, 1/2))| <= r): radial in x, y, then z
        z = np.linspace(-r, r, 2001)
        inner = 1.0 - np.exp(-(r**2 - z**2) / 2.0)  # Rayleigh cdf of the x, y part
        return float(np.trapezoid(inner * stats.norm.pdf(z, scale=np.sqrt(0.5)), z))

    q = float(brentq(lambda r: cdf(r) - 0.95, 0.5, 5.0))
    assert value == pytest.approx(TOL.fluoro_image_sigma_mm * q, rel=0.03)
