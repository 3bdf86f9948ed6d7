"""The product's C-arm geometry expressed in ITK's two-projection model
(benchmarks/itk_geometry.py, benchmarks/itk_registration.py) is the geometry the product
renders: ITK's own Siddon-Jacobs DRR at the true pose matches the product's Joseph DRR (a
projector sharing no code with it), and ITK's metric is better at the truth than 5 mm off. A
small CT of its own, a calibrated principal point off centre, two C-arms not sharing an
isocentre, ref != ct.

ITK runs in one child process for the module (tests/itk_peer_helpers.py; spawned, so ITK's
native modules never load into the pytest process); the tests assert on its figures here. In
the same child, RTK's Joseph forward projector (``itk-rtk``, ``benchmarks.rtk_peer``) renders
the product's shots: the product's DRR kernel against the field's library."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

import itk_peer_helpers as peer
from benchmarks.itk_geometry import volume_frame
from navigation.imaging.carm import CArm, render_drr, shot_at
from robot.transforms import transform_points

NOT_IMPORTABLE = "itk-twoprojectionregistration is not importable (pip install .[dev])"


@pytest.fixture(scope="module")
def itk_child():
    """One spawned process for the module's ITK work (ITK loads once, ~35 s of CPU)."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield pool


def test_volume_frame_maps_voxel_centres():
    shape, affine = peer.SHAPE, peer.AFFINE
    T, spacing, flip = volume_frame(affine, shape)
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
    idx = np.array([[0, 0, 0], [75, 63, 51], [10, 20, 30]])  # (i, j, k) of the array
    ct = (idx @ affine[:3, :3].T + affine[:3, 3]) * np.array([-1.0, -1.0, 1.0])
    xyz = idx[:, ::-1].astype(float)  # ITK's x is the array's last axis
    if flip:
        xyz[:, 2] = shape[0] - 1 - xyz[:, 2]
    assert np.allclose(transform_points(T, (xyz + 0.5) * spacing), ct, atol=1e-9)


@pytest.mark.slow
def test_itk_drr_and_metric_at_the_truth(itk_child):
    found = itk_child.submit(peer.drr_and_metric).result()
    if found is None:
        pytest.skip(NOT_IMPORTABLE)
    for correlation, ratio in zip(found["correlation"], found["ratio"], strict=True):
        assert correlation > 0.999
        assert abs(ratio - 1.0) < 0.01  # the same attenuation seen
    at_truth = found["at_truth"]
    assert len(found["off"]) == 3
    for off in found["off"]:  # 5 mm off along each axis of ct
        assert at_truth < off - 0.01
    assert at_truth < -0.99  # -NCC: the DRR is the shot


@pytest.mark.slow
def test_itk_registration_comes_back_to_the_truth(itk_child):
    """The registration's plumbing (the start into ITK's Euler transform, its result back to
    ``T_ref_ct``): on the clean shots, from 3 mm and 2 deg off, ITK lands within 1 mm."""
    found = itk_child.submit(peer.registration).result()
    if found is None:
        pytest.skip(NOT_IMPORTABLE)
    assert max(found["start_error_mm"]) > 3.0
    assert max(found["error_mm"]) < 1.0


@pytest.mark.slow
def test_the_drr_matches_rtks_joseph_projector(itk_child):
    """RTK on the same volume and shots (AP and a 30 deg oblique): Joseph's method as the
    field's library computes it (in float32, its border handled its own way) gives the
    product's line integrals within 0.5 % of the largest, with no bias."""
    mu = peer.ct()
    carm = CArm(sid_mm=1000.0, sod_mm=600.0, detector_mm=200.0, pixels=64)
    shots = [shot_at(carm, view, np.zeros(3)) for view in ("ap", "oblique:30")]
    found = itk_child.submit(peer.rtk_drrs, mu, peer.AFFINE, shots).result()
    if found is None:
        pytest.skip(NOT_IMPORTABLE)
    for shot, theirs in zip(shots, found, strict=True):
        ours = render_drr(mu, peer.AFFINE, shot)
        assert theirs.max() > 1.0
        assert np.abs(ours - theirs).max() < 0.005 * theirs.max()
        assert abs(float(np.mean(ours - theirs))) < 0.0005 * theirs.max()
