"""The paired-point registration's decisions that mutation testing found unpinned: each
quantity at a point and scale where a mutated constant, operator or key changes the answer,
with literal values (a test that reads its expectation from the code passes a drifted one).

- the TRE limit is checked at the worst target, not the last by name;
- the swap tolerance is 5 FLE + 0.2 mm;
- the predicted TRE (Fitzpatrick, West & Maurer 1998) on a set far from the origin;
- the leave-one-out bound: ``sqrt((TRE_others^2 + FLE^2) / 3 * chi2_3(0.999))``, and no bound
  below 4 fiducials;
- the leave-one-out errors recorded, and a fiducial between 1 and 2 of its bounds excluded.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from navigation.registration.paired_points import (
    RegistrationError,
    _leave_one_out,
    find_swap,
    predicted_tre,
    register,
)
from phantoms.markers import PLATE_FIDUCIALS_MM
from robot.transforms import pose_to_matrix, transform_points

FID = np.array(PLATE_FIDUCIALS_MM)  # 8 plate fiducials, mm
T_REF_CT = pose_to_matrix(np.array([10.0, -20.0, 30.0, 0.3, -0.2, 0.4]))
CHI2_3_P999 = 16.266236196238129  # chi-square, 3 degrees of freedom, 0.999 quantile
OFFSET = np.array([300.0, -200.0, 900.0])  # mm: far from the origin
# An octahedron with semi-axes 40, 30, 20 mm (its principal axes x, y, z) around OFFSET.
OCTAHEDRON = OFFSET + np.array(
    [[40.0, 0, 0], [-40.0, 0, 0], [0, 30.0, 0], [0, -30.0, 0], [0, 0, 20.0], [0, 0, -20.0]]
)


def _named(points: np.ndarray) -> tuple[dict, dict]:
    """Exact named pairs: ct, and ref through T_REF_CT."""
    fixed = {f"F{k}": p for k, p in enumerate(points)}
    return fixed, {k: transform_points(T_REF_CT, v[None])[0] for k, v in fixed.items()}


def test_predicted_tre_is_fitzpatricks_formula_far_from_the_origin():
    """On the octahedron, ``f_k^2`` is the mean squared distance from axis k: x (2*30^2 +
    2*20^2)/6, y (2*40^2 + 2*20^2)/6, z (2*40^2 + 2*30^2)/6 mm^2. At (10, 20, 30) mm from the
    centre the sum of d_k^2/f_k^2 is 1300/433.3 + 1000/666.7 + 500/833.3 = 3.0 + 1.5 + 0.6, so
    TRE^2 = 0.25^2/6 (1 + 5.1/3) = 0.028125 mm^2; at the centre 0.25^2/6."""
    targets = OFFSET + np.array([[10.0, 20.0, 30.0], [0.0, 0.0, 0.0], [0.0, 0.0, 300.0]])
    tre = predicted_tre(OCTAHEDRON, targets, 0.25)
    # 300 mm along z: (90000/433.3 + 90000/666.7) / 3 = 114.2307..., TRE^2 = 0.0625/6 * 115.23
    expected = np.sqrt([0.028125, 0.0625 / 6, 0.0625 / 6 * (1 + (207.6923077 + 135.0) / 3)])
    np.testing.assert_allclose(tre, expected, rtol=1e-8)
    # the same set anywhere, turned: the same TREs (mm)
    R = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    np.testing.assert_allclose(
        predicted_tre(OCTAHEDRON @ R.T + [5, 6, 7], targets @ R.T + [5, 6, 7], 0.25),
        expected,
        rtol=1e-8,
    )


def test_the_tre_limit_is_checked_at_the_worst_target_whatever_its_name():
    """Two targets: "A" 300 mm from the fiducials (1.10 mm predicted), "Z" at their centre
    (0.10 mm): with a 0.5 mm limit the registration is refused at A (named and valued), though
    it is not the last target by name; at a 1.2 mm limit both are returned."""
    fixed, moving = _named(OCTAHEDRON)
    targets = {"A": OFFSET + [0.0, 0.0, 300.0], "Z": OFFSET}
    with pytest.raises(RegistrationError, match=r"predicted TRE 1\.10 mm at A exceeds 0\.5 mm"):
        register(fixed, moving, 0.25, targets=targets, max_tre_mm=0.5)
    reg = register(fixed, moving, 0.25, targets=targets, max_tre_mm=1.2)
    assert reg.targets["A"] == pytest.approx(1.0956, abs=1e-4)  # mm
    assert reg.targets["Z"] == pytest.approx(0.1021, abs=1e-4)  # mm


def _swapped_with_error(error_mm: float) -> np.ndarray:
    """The plate fiducials in ref with F1 and F6 swapped and F3 moved ``error_mm`` straight
    away from F5 (the pair F3-F5 then disagrees by exactly ``error_mm``, no pair by more)."""
    b = transform_points(T_REF_CT, FID)
    away = (b[3] - b[5]) / np.linalg.norm(b[3] - b[5])
    b[3] = b[3] + error_mm * away
    b[[1, 6]] = b[[6, 1]]
    return b


def test_the_swap_tolerance_is_five_fle_plus_a_fifth_of_a_mm():
    """FLE 0.25 mm: the tolerance is 5 x 0.25 + 0.2 = 1.45 mm. A swap whose exchange leaves
    a 1.40 mm disagreement is found; one leaving 1.50 mm is not (no exchange makes the
    distances agree)."""
    names = [f"F{k}" for k in range(len(FID))]
    assert find_swap(FID, _swapped_with_error(1.40), names, 0.25) == ("F1", "F6")
    assert find_swap(FID, _swapped_with_error(1.50), names, 0.25) is None
    assert find_swap(FID, _swapped_with_error(0.0), names, 0.25) == ("F1", "F6")
    assert find_swap(FID, transform_points(T_REF_CT, FID), names, 0.25) is None


def test_the_leave_one_out_bound_is_the_chi_square_quantile_of_the_expected_error():
    """Each fiducial's bound: ``sqrt((TRE_others(p)^2 + FLE^2) / 3 * 16.2662)`` mm (its
    expected squared error, a third per axis, times the 3-freedom chi-square quantile at
    p = 0.001); at FLE 0.25 mm on the plate 0.65-0.71 mm."""
    moving = transform_points(T_REF_CT, FID)
    _, loo, bound = _leave_one_out(FID, moving, 0.25)
    np.testing.assert_allclose(loo, 0.0, atol=1e-9)  # mm: exact pairs
    for k in range(len(FID)):
        others = np.delete(FID, k, axis=0)
        tre = predicted_tre(others, FID[k][None], 0.25)[0]
        assert bound[k] == pytest.approx(np.sqrt((tre**2 + 0.0625) / 3 * CHI2_3_P999), rel=1e-9)
    np.testing.assert_allclose(
        bound,
        [0.710124, 0.700963, 0.651748, 0.658151, 0.651649, 0.656201, 0.710976, 0.705475],
        atol=1e-6,
    )  # mm
    # Three fiducials: no leave-one-out (the others are two points), no bound.
    _, loo3, bound3 = _leave_one_out(FID[:3], moving[:3], 0.25)
    assert bound3.dtype == float and np.all(np.isinf(bound3)) and np.all(loo3 == 0.0)


def _leave_one_out_errors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Each point's distance from where the others' fit (scipy's, not the product's) maps it."""
    errors = []
    for k in range(len(a)):
        keep = np.arange(len(a)) != k
        ca, cb = a[keep].mean(axis=0), b[keep].mean(axis=0)
        rot, _ = Rotation.align_vectors(b[keep] - cb, a[keep] - ca)
        errors.append(np.linalg.norm(rot.apply(a[k] - ca) + cb - b[k]))
    return np.array(errors)


def test_the_leave_one_out_errors_are_recorded():
    """The registration's ``loo_errors_mm``: each fiducial's distance from where the others
    put it, as an independent fit computes them (seeded noise of 0.1 mm per axis)."""
    fixed, moving = _named(FID)
    rng = np.random.default_rng(7)
    moving = {k: v + rng.normal(0, 0.1, 3) for k, v in moving.items()}
    reg = register(fixed, moving, 0.25)
    assert reg.outliers == []
    expected = _leave_one_out_errors(FID, np.array([moving[n] for n in reg.names]))
    np.testing.assert_allclose(reg.loo_errors_mm, expected, atol=1e-9)  # mm
    assert expected.min() > 0.02  # mm: not all zero


@pytest.mark.parametrize(("times_bound", "excluded"), [(0.9, []), (1.5, ["F2"])])
def test_a_fiducial_between_one_and_two_bounds_is_excluded(times_bound, excluded):
    """F2's bound at FLE 0.25 mm is 0.6517 mm; moved 1.5 bounds (0.978 mm; the others exact,
    so it stands out on their scale) it is excluded and recorded with its leave-one-out
    error; moved 0.9 bounds it is kept."""
    fixed, moving = _named(FID)
    shift = times_bound * 0.6517484
    moving["F2"] = moving["F2"] + np.array([shift, 0.0, 0.0])
    reg = register(fixed, moving, 0.25)
    assert reg.outliers == excluded
    if excluded:
        assert reg.loo_errors_mm[reg.names.index("F2")] == pytest.approx(shift, abs=1e-9)
        np.testing.assert_allclose(reg.T_moving_fixed, T_REF_CT, atol=1e-9)
