"""Issue 35 item 5: the compiled projector (``navigation.imaging.drr_kernel``) keeps its values
whatever order it takes the rays in. Each DRR is checked against a slow Joseph ray-sum written
apart here (numpy and scipy's ``map_coordinates``, sharing no code with the kernel or with
``navigation.imaging.carm``'s ray geometry), and against RTK's
``JosephForwardProjectionImageFilter`` itself in tests/test_itk_twoprojection_peer.py (ITK's
child process, loaded once for both peers)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from navigation.imaging.carm import CArm, Shot, drr_of_slabs, projection, render_drr, shot_at
from navigation.imaging.drr_kernel import row_spans, slab_volumes
from robot.transforms import make_transform

# The kernel sums float32 voxels in float64 as the reference does; what differs is the order of
# the sums (fastmath) and the slice range's end at 1e-6 voxel of the border: far under this
# (line integrals here reach ~2).
ATOL = 1e-5


def _reference_drr(mu, affine, source_ct, R_ct_carm, sid_mm, pix_mm, n, principal):
    """Joseph's line integrals (n, n), one ray at a time: the ray from the source to each
    pixel's centre, in voxel indices; on every slice of its main axis ahead of the source the
    bilinear sample (trilinear at a whole slice index), zeros beyond the volume (scipy's
    ``grid-constant``); the sum times the ray's mm per slice."""
    A_inv = np.linalg.inv(affine)
    to_ijk = A_inv[:3, :3] * np.array([-1.0, -1.0, 1.0])  # ct (LPS) -> RAS -> voxel indices
    s = to_ijk @ source_ct + A_inv[:3, 3]
    cu, cv = principal
    out = np.zeros((n, n))
    for r in range(n):
        for c in range(n):
            w = R_ct_carm @ np.array([(c - cu) * pix_mm, (r - cv) * pix_mm, sid_mm])
            d = to_ijk @ (w / np.linalg.norm(w))  # voxel indices per mm along the ray
            a = int(np.argmax(np.abs(d)))
            m = np.arange(mu.shape[a], dtype=float)
            t = (m - s[a]) / d[a]
            t = t[t >= 0.0]
            points = s[:, None] + d[:, None] * t[None, :]
            samples = ndimage.map_coordinates(
                mu, points, order=1, mode="grid-constant", cval=0.0, output=np.float64
            )
            out[r, c] = samples.sum() / abs(d[a])
    return out


def _volume(seed: int, shape=(34, 30, 26), order=(0, 1, 2), flip=(1.0, 1.0, 1.0)):
    """A smooth random volume (1/mm) with air about it, 2 mm voxels, its voxel axes along the
    ct axes in ``order`` with the signs ``flip`` (the storage a CT could have)."""
    rng = np.random.default_rng(seed)
    mu = ndimage.gaussian_filter(rng.random(shape), 1.5).astype(np.float32) * 0.04
    mu[:2], mu[-2:], mu[:, :2], mu[:, -2:] = 0.0, 0.0, 0.0, 0.0
    columns = np.zeros((3, 3))
    for k, (axis, sign) in enumerate(zip(order, flip, strict=True)):
        columns[axis, k] = 2.0 * sign * (-1.0 if axis < 2 else 1.0)  # RAS columns of an LPS axis
    affine = np.eye(4)
    affine[:3, :3] = columns
    affine[:3, 3] = -columns @ ((np.array(shape) - 1) / 2.0) + rng.normal(0.0, 3.0, 3)
    return mu, affine


def _turned_shot(carm: CArm, seed: int) -> Shot:
    """A C-arm turned at random about the origin (the volume's main axis changes across it)."""
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(0.0, 0.6, 3)).as_matrix()
    T_ct_carm = make_transform(R, -carm.sod_mm * R[:, 2] + rng.normal(0.0, 4.0, 3))
    return Shot(carm, projection(carm, T_ct_carm), T_ct_carm, "")


def _check(mu, affine, shot, n):
    got = render_drr(mu, affine, shot, pixels=n, crop=False)
    cu, cv = shot.carm.principal_at(n)
    want = _reference_drr(
        mu,
        affine,
        shot.source_ct,
        shot.T_ct_carm[:3, :3],
        shot.carm.sid_mm,
        shot.carm.detector_mm / n,
        n,
        (cu, cv),
    )
    assert want.max() > 0.5  # the volume is in view
    np.testing.assert_allclose(got, want, rtol=0.0, atol=ATOL)
    # Cutting the CT to matter changes nothing but the time.
    np.testing.assert_allclose(render_drr(mu, affine, shot, pixels=n), want, rtol=0, atol=ATOL)
    return got


CARM = CArm(sid_mm=1000.0, sod_mm=600.0, detector_mm=160.0, pixels=40, principal_px=(22.3, 17.6))


@pytest.mark.parametrize(
    ("view", "order", "flip"),
    [
        ("ap", (0, 1, 2), (1, 1, 1)),
        ("lateral", (0, 1, 2), (-1, 1, -1)),
        ("oblique:40", (2, 0, 1), (1, -1, 1)),  # the contiguous voxel axis along ct y
        ("ap", (2, 1, 0), (1, 1, 1)),  # ... along ct x: the image's u
    ],
)
def test_the_drr_equals_a_joseph_sum_written_apart(view, order, flip):
    """Named views of volumes stored in any axis order and handedness (the kernel takes its
    rays down the columns or along the rows, whichever reads memory in order) equal the
    reference, off-centre principal point included."""
    mu, affine = _volume(0, order=order, flip=flip)
    centre = (affine @ np.r_[(np.array(mu.shape) - 1) / 2.0, 1.0])[:3] * [-1, -1, 1]
    _check(mu, affine, shot_at(CARM, view, centre + [1.5, -2.0, 0.7]), 40)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_turned_c_arm_equals_the_reference(seed):
    """A pose turned at random (rays near the diagonal of two voxel axes, each slab used), at
    two sizes: the detector's and a coarser read-out."""
    mu, affine = _volume(seed, order=(1, 2, 0))
    shot = _turned_shot(CARM, seed)
    for n in (40, 23):
        _check(mu, affine, shot, n)


def test_the_drr_on_row_spans_is_the_full_drr_there_and_zero_elsewhere():
    """Only the pixels of each row's span are rendered, with the full DRR's values exactly
    (both ray orders)."""
    rng = np.random.default_rng(5)
    for order in ((0, 1, 2), (2, 1, 0)):
        mu, affine = _volume(4, order=order)
        A_inv = np.linalg.inv(affine)
        M, m0 = A_inv[:3, :3] @ np.diag([-1.0, -1.0, 1.0]), A_inv[:3, 3]
        shot = shot_at(CARM, "ap", np.zeros(3))
        support = rng.random((40, 40)) < 0.05
        spans = row_spans(support, 40)
        full = drr_of_slabs(slab_volumes(mu), M, m0, shot, 40)
        part = drr_of_slabs(slab_volumes(mu), M, m0, shot, 40, threads=1, spans=spans)
        inside = np.zeros((40, 40), bool)
        for r, (a, b) in enumerate(spans):
            inside[r, a:b] = True
        assert inside.any() and not inside.all()
        assert np.array_equal(part[inside], full[inside])
        assert np.all(part[~inside] == 0.0)


def test_one_or_two_threads_give_the_same_drr():
    mu, affine = _volume(6)
    shot = _turned_shot(CARM, 6)
    one = render_drr(mu, affine, shot, threads=1)
    assert np.array_equal(one, render_drr(mu, affine, shot, threads=2))


@pytest.mark.parametrize(("given", "expected"), [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_openmp_threads_wait_asleep_unless_the_user_chose(given, expected):
    """The kernel's module asks OpenMP's threads to wait asleep between renders (spinning cost
    more CPU than a 128 px DRR on a busy 2-core machine); a user's own setting stands."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given is not None:
        env["OMP_WAIT_POLICY"] = given
    code = "import os, navigation.imaging.drr_kernel; print(os.environ['OMP_WAIT_POLICY'])"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == expected


def test_the_ct_is_cut_to_the_box_find_objects_gives():
    """``render_drr``'s cut to matter (the mask's projections on each axis) is the box scipy's
    ``find_objects`` gives, one voxel of air about it, on random sparse volumes; an empty one is
    left whole."""
    from navigation.imaging.carm import MU_WATER_PER_MM, _crop_to_matter

    rng = np.random.default_rng(11)
    affine = np.diag([-0.8, 0.7, 1.1, 1.0])
    affine[:3, 3] = [4.0, -3.0, 2.0]
    for _ in range(60):
        mu = np.zeros(rng.integers(1, 10, 3), np.float32)
        mu[rng.random(mu.shape) < 0.08] = 0.02
        mu[rng.random(mu.shape) < 0.05] = 0.5 * MU_WATER_PER_MM  # under the threshold: air
        cut, shifted = _crop_to_matter(mu, affine)
        box = ndimage.find_objects((mu > 0.1 * MU_WATER_PER_MM).astype(np.int8))
        if not box:
            assert cut is mu and shifted is affine
            continue
        sl = tuple(
            slice(max(0, b.start - 1), min(n, b.stop + 1))
            for b, n in zip(box[0], mu.shape, strict=True)
        )
        assert np.array_equal(cut, mu[sl])
        lo = np.array([s.start for s in sl], float)
        np.testing.assert_allclose(shifted[:3, 3], affine[:3, :3] @ lo + affine[:3, 3])
