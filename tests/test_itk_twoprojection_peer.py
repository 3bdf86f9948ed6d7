"""The product's C-arm geometry expressed in ITK's two-projection model
(benchmarks/bench_itk_twoprojection.py) is the geometry the product renders: ITK's own
Siddon-Jacobs DRR at the true pose matches the product's Joseph DRR (a projector sharing no
code with it), and ITK's metric is better at the truth than 5 mm off. A small CT of its own,
a calibrated principal point off centre, two C-arms not sharing an isocentre, ref != ct."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.bench_itk_twoprojection import (
    fixed_image,
    itk_drr,
    itk_geometry,
    itk_volume,
    load_itk,
    metric_at,
    ray_lengths,
    register_itk,
    volume_frame,
)
from navigation.imaging.carm import CArm, Shot, projection, render_drr, shot_at
from navigation.imaging.fluoro_registration import FluoroShot
from robot.transforms import make_transform, transform_points

AFFINE = np.array(
    [[-0.8, 0.0, 0.0, 30.0], [0.0, -0.8, 0.0, 25.0], [0.0, 0.0, 0.8, -20.0], [0, 0, 0, 1.0]]
)
SHAPE = (76, 64, 52)
T_REF_CT = make_transform(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), [5.0, -40.0, 12.0])


def _ct() -> np.ndarray:
    """Attenuation (1/mm) of soft tissue with two bone-like ellipsoids and a rod, in air."""
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in SHAPE], indexing="ij"), -1)
    ras = ijk @ AFFINE[:3, :3].T + AFFINE[:3, 3]
    x = ras * np.array([-1.0, -1.0, 1.0])  # ct (LPS)
    mu = np.full(SHAPE, 0.02, np.float32)
    for c, r, m in (((-8, -5, -3), (9, 6, 7), 0.05), ((7, 4, 2), (5, 8, 4), 0.04)):
        mu[np.sum(((x - c) / r) ** 2, -1) < 1] = m
    mu[np.sum(((x - (0, 10, 8)) / (3, 3, 12)) ** 2, -1) < 1] = 0.08
    # Air about the body: at the volume's faces Joseph's interpolation (the product's, as
    # RTK's) reaches half a voxel past the box, Siddon-Jacobs's voxels do not (3 % more
    # attenuation when the soft tissue fills the box to its faces).
    inner = mu.copy()
    mu[:] = 0.0
    mu[3:-3, 3:-3, 3:-3] = inner[3:-3, 3:-3, 3:-3]
    return mu


def _shots(mu):
    centre = np.array([0.0, 0.0, 0.0])
    carm = CArm(
        sid_mm=1000.0, sod_mm=600.0, detector_mm=160.0, pixels=128, principal_px=(70.3, 57.6)
    )
    out = []
    for view, off in (("ap", (0.0, 0.0, 0.0)), ("lateral", (3.0, -4.0, 5.0))):
        T_ct_carm = shot_at(carm, view, centre + np.array(off)).T_ct_carm
        drr = render_drr(mu, AFFINE, Shot(carm, projection(carm, T_ct_carm), T_ct_carm, view))
        out.append(FluoroShot(drr, projection(carm, T_REF_CT @ T_ct_carm), carm))
    return out


def test_volume_frame_maps_voxel_centres():
    T, spacing, flip = volume_frame(AFFINE, SHAPE)
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
    idx = np.array([[0, 0, 0], [75, 63, 51], [10, 20, 30]])  # (i, j, k) of the array
    ct = (idx @ AFFINE[:3, :3].T + AFFINE[:3, 3]) * np.array([-1.0, -1.0, 1.0])
    xyz = idx[:, ::-1].astype(float)  # ITK's x is the array's last axis
    if flip:
        xyz[:, 2] = SHAPE[0] - 1 - xyz[:, 2]
    assert np.allclose(transform_points(T, (xyz + 0.5) * spacing), ct, atol=1e-9)


@pytest.mark.slow
def test_itk_drr_and_metric_at_the_truth():
    try:
        itk = load_itk()
        itk.SiddonJacobsRayCastInterpolateImageFunction  # noqa: B018
    except (ImportError, AttributeError):
        pytest.skip("itk-twoprojectionregistration is not importable (pip install .[dev])")
    mu = _ct()
    shots = _shots(mu)
    start = T_REF_CT @ make_transform(np.eye(3), [2.0, 1.0, -1.0])
    geo = itk_geometry(shots, start, np.zeros((1, 3)))
    volume, T_ct_W = itk_volume(mu, AFFINE)
    for v, shot in enumerate(shots):
        ours = shot.line_integrals / ray_lengths(geo, v)
        theirs = itk_drr(volume, T_ct_W, geo, v, T_REF_CT)
        assert np.corrcoef(ours.ravel(), theirs.ravel())[0, 1] > 0.999
        assert abs(theirs.sum() / ours.sum() - 1.0) < 0.01  # the same attenuation seen
    fixed = [fixed_image(s.line_integrals, geo, v) for v, s in enumerate(shots)]
    at_truth = metric_at(volume, T_ct_W, fixed, geo, T_REF_CT)
    for d in np.eye(3) * 5.0:  # 5 mm off along each axis of ct
        off = T_REF_CT @ make_transform(np.eye(3), d)
        assert at_truth < metric_at(volume, T_ct_W, fixed, geo, off) - 0.01
    assert at_truth < -0.99  # -NCC: the DRR is the shot


@pytest.mark.slow
def test_itk_registration_comes_back_to_the_truth():
    """The registration's plumbing (the start into ITK's Euler transform, its result back to
    ``T_ref_ct``): on the clean shots, from 3 mm and 2 deg off, ITK lands within 1 mm."""
    try:
        load_itk().SiddonJacobsRayCastInterpolateImageFunction  # noqa: B018
    except (ImportError, AttributeError):
        pytest.skip("itk-twoprojectionregistration is not importable (pip install .[dev])")
    mu = _ct()
    shots = _shots(mu)
    R = Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    start = T_REF_CT @ make_transform(R, [2.0, -2.0, 1.0])
    points_ct = np.array([[-8.0, -5.0, -3.0], [7.0, 4.0, 2.0], [0.0, 10.0, 8.0]])
    geo = itk_geometry(shots, start, points_ct)
    volume, T_ct_W = itk_volume(mu, AFFINE)
    fixed = [fixed_image(s.line_integrals, geo, v) for v, s in enumerate(shots)]
    found = register_itk(volume, T_ct_W, fixed, geo, start)["T_ref_ct"]
    err = transform_points(found, points_ct) - transform_points(T_REF_CT, points_ct)
    start_err = transform_points(start, points_ct) - transform_points(T_REF_CT, points_ct)
    assert np.linalg.norm(start_err, axis=1).max() > 3.0
    assert np.linalg.norm(err, axis=1).max() < 1.0
