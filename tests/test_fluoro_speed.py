"""Issue 35 (speed and capture of 2D/3D registration): the DRR rendered on only the pixels a
registration compares gives the very similarity of the full DRR; a refused given start is tried
again from a grid's best starts, each through the same acceptance, and every refusal carries
the given start's result."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from navigation.imaging.carm import CArm, drr_of_slabs, shot_at
from navigation.imaging.drr_kernel import row_spans, slab_volumes
from navigation.imaging.fluoro_similarity import ComparedShot, gradient_correlation
from navigation.imaging.fluoro_start import DISTINCT_MM, grid_seeds, mask_of


def test_row_spans_cover_each_rows_support_and_nothing_else():
    support = np.zeros((6, 8), bool)
    support[1, 2:5] = True
    support[3, [0, 7]] = True  # a row with a gap: its span runs across it
    spans = row_spans(support, 6)[:, :]
    assert spans.shape == (6, 2) and spans.dtype == np.int64
    assert spans.tolist() == [[0, 0], [2, 5], [0, 0], [0, 8], [0, 0], [0, 0]]
    assert row_spans(None, 4).tolist() == [[0, 4]] * 4


def _scene(seed: int):
    """A random smooth volume (0.8 mm voxels about the origin), a shot of it, a noisy 'shot'."""
    rng = np.random.default_rng(seed)
    mu = ndimage.gaussian_filter(rng.random((40, 44, 36)), 2.0).astype(np.float32) * 0.03
    affine = np.diag([-0.8, -0.8, 0.8, 1.0])
    affine[:3, 3] = -0.4 * np.array([-40, -44, 36])
    A_inv = np.linalg.inv(affine)
    M, m0 = A_inv[:3, :3] @ np.diag([-1.0, -1.0, 1.0]), A_inv[:3, 3]
    shot = shot_at(CArm(pixels=64, detector_mm=100.0), "oblique:20", rng.normal(0.0, 2.0, 3))
    return slab_volumes(mu), M, m0, shot, rng


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_drr_on_the_compared_pixels_gives_the_full_drrs_similarity_exactly(seed):
    """On the rows' spans of the mask's 3 x 3 neighbourhood the DRR is the full DRR's, bit for
    bit, and the similarity computed over the mask's box equals Penney's gradient correlation
    of the full images (the same sums, the same order): the speed-up changes no optimum."""
    slabs, M, m0, shot, rng = _scene(seed)
    n = 64
    full = drr_of_slabs(slabs, M, m0, shot, n, threads=1)
    observed = (full + rng.normal(0.0, 0.02, full.shape)).astype(np.float32)
    mask = mask_of(full, n)
    assert 50 < mask.sum() < n * n / 2  # a region, not the whole image
    compared = ComparedShot.of(observed, mask)
    part = drr_of_slabs(slabs, M, m0, shot, n, threads=1, spans=compared.spans)
    near = ndimage.binary_dilation(mask, structure=np.ones((3, 3), bool))
    np.testing.assert_array_equal(part[near], full[near])
    assert np.count_nonzero(part) < np.count_nonzero(full)  # rays outside were not cast
    assert compared(part) == gradient_correlation(full, observed, mask)
    # A DRR wrong on one pixel the mask's gradients see changes the similarity.
    spoiled = part.copy()
    spoiled[tuple(np.argwhere(mask)[0])] += 1.0
    assert compared(spoiled) != compared(part)


def test_an_empty_mask_scores_zero_without_a_warning():
    compared = ComparedShot.of(np.ones((16, 16), np.float32), np.zeros((16, 16), bool))
    assert compared(np.ones((16, 16))) == 0.0
    assert not compared.spans.any()


def test_grid_seeds_are_the_best_distinct_translations_away_from_the_start():
    """Best first; none within ``DISTINCT_MM`` of a better one; the start and the grid points
    within ``away_mm`` of it left out (a start already tried); ``count`` 0: none."""
    peaks = [np.array([8.0, -4.0, 0.0]), np.array([-8.0, 8.0, 4.0]), np.zeros(3)]
    heights = [1.0, 0.9, 2.0]  # the start itself scores best (it was tried: left out)
    widths = [50.0, 50.0, 4.0]  # (mm^2)

    def score(x):
        return sum(
            h * np.exp(-np.sum((x[:3] - p) ** 2) / w)
            for h, p, w in zip(heights, peaks, widths, strict=True)
        )

    seeds = grid_seeds(score, 12.0, 4.0, 2, away_mm=4.0)
    assert len(seeds) == 2
    np.testing.assert_allclose(seeds[0], peaks[0])
    assert np.linalg.norm(seeds[1] - seeds[0]) > DISTINCT_MM
    assert all(np.linalg.norm(s) > 4.0 for s in seeds)
    assert grid_seeds(score, 12.0, 4.0, 0) == []
    np.testing.assert_allclose(grid_seeds(score, 12.0, 4.0, 1)[0], np.zeros(3))


class _Refusing:
    """A registration's attempts scripted: the start offsets tried, accepted at ``accept_at``."""

    def __init__(self, accept_at: int | None):
        self.tried, self.accept_at = [], accept_at

    def __call__(self, problem, x0, targets_ct):
        from navigation.imaging.fluoro_registration import FluoroRegistrationError, FluoroResult

        self.tried.append(np.asarray(x0, float).copy())
        found = FluoroResult(np.eye(4), 0.5, len(self.tried), (0.5, 0.5), np.eye(4))
        if len(self.tried) - 1 != self.accept_at:
            raise FluoroRegistrationError(f"refused attempt {len(self.tried)}", found)
        return found


@pytest.mark.parametrize("accept_at", [None, 0, 1, 2, 3])
def test_a_refused_start_is_tried_again_from_the_grid_and_every_refusal_carries_the_first(
    monkeypatch, accept_at
):
    """The given start first; refused, the grid's seeds in their order, then (the grid refused
    too) the given start's optimum turned; the first accepted returned with how far its start
    lay (``restart_mm``) and how far it was turned (``restart_deg``); all refused: the given
    start's refusal (its message and result), saying how many starts were tried. Searched
    starts (no ``--init``) are not retried."""
    import navigation.imaging.fluoro_registration as fr

    seeds = [np.array([4.0, 8.0, 0.0]), np.array([-8.0, 0.0, 4.0])]
    turned = [(np.array([1.0, 2.0, 2.0, 5.0, 0.0, 0.0]), 5.0)]
    asked = []
    attempts = _Refusing(accept_at)
    monkeypatch.setattr(fr, "_Problem", lambda *a: object())
    monkeypatch.setattr(fr, "_attempt", attempts)
    monkeypatch.setattr(fr, "_restarts", lambda problem: seeds)
    monkeypatch.setattr(fr, "_turned", lambda problem, result, t: asked.append(result) or turned)
    monkeypatch.setattr(fr, "_with_predicted_tre", lambda found, *a: found)
    args = (None, None, [], np.eye(4), np.zeros((2, 3)))
    if accept_at is None:
        with pytest.raises(fr.FluoroRegistrationError, match="refused attempt 1 ") as refused:
            fr.register_fluoro(*args)
        assert "and from 3 other starts: 2 on a +/-12 mm grid" in str(refused.value)
        assert "1 its optimum turned" in str(refused.value)
        assert refused.value.result.evaluations == 1  # the given start's result
        assert len(attempts.tried) == 4
    else:
        res = fr.register_fluoro(*args)
        assert len(attempts.tried) == accept_at + 1
        starts = [np.zeros(3), *seeds, turned[0][0][:3]]
        assert res.restart_mm == pytest.approx(float(np.linalg.norm(starts[accept_at])))
        assert res.restart_deg == (5.0 if accept_at == 3 else 0.0)
    # The turned starts are asked for only once the grid is refused, from the given start's.
    assert len(asked) == (1 if accept_at is None or accept_at == 3 else 0)
    if asked:
        assert asked[0].evaluations == 1
    np.testing.assert_array_equal(attempts.tried[0], np.zeros(6))
    for x, t in zip(attempts.tried[1:3], seeds, strict=False):
        np.testing.assert_array_equal(x, np.r_[t, 0.0, 0.0, 0.0])
    if len(attempts.tried) == 4:
        np.testing.assert_array_equal(attempts.tried[3], turned[0][0])
    monkeypatch.setattr(fr, "RESTARTS", 0)
    monkeypatch.setattr(fr, "_turned", lambda *a: [])
    attempts.tried, attempts.accept_at = [], None
    with pytest.raises(fr.FluoroRegistrationError, match=r"refused attempt 1$"):
        fr.register_fluoro(*args)


def test_a_turned_start_is_the_pose_turned_about_the_axis_through_the_centre():
    """``turned_about``: the parameters of ``delta @ R(axis, deg)``; a turn and its opposite
    cancel; the centre (the parameters' origin) stays where ``delta`` puts it."""
    from navigation.imaging.fluoro_start import turned_about
    from robot.transforms import pose_to_matrix

    x = np.array([3.0, -2.0, 1.0, 4.0, -3.0, 2.0])
    delta = pose_to_matrix(np.r_[x[:3], np.radians(x[3:])])
    y = turned_about(delta, np.array([1.0, 0.0, 0.0]), 5.0)
    T = pose_to_matrix(np.r_[y[:3], np.radians(y[3:])])
    np.testing.assert_allclose(T[:3, 3], delta[:3, 3], atol=1e-12)  # the centre stays
    turn = np.linalg.inv(delta) @ T
    assert np.degrees(np.arccos((np.trace(turn[:3, :3]) - 1) / 2)) == pytest.approx(5.0)
    np.testing.assert_allclose(turn[:3, :3] @ [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], atol=1e-12)
    back = turned_about(T, np.array([1.0, 0.0, 0.0]), -5.0)
    np.testing.assert_allclose(back, x, atol=1e-9)
