"""The ITK peer's computations (tests/test_itk_twoprojection_peer.py: ITK's two-projection
registration, and RTK's Joseph projector beside the product's DRR), run in a child process of
their own: ITK's native modules never load into the pytest process, beside VTK, open3d
and numba's OpenMP threads (the whole suite in one process once ended in a segmentation
fault at the interpreter's teardown). Each function returns the figures its test asserts
on, or ``None`` when ITK's two-projection module is not importable (the test skips)."""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from benchmarks.itk_geometry import fixed_image, itk_geometry, itk_volume, load_itk, ray_lengths
from benchmarks.itk_registration import itk_drr, metric_at, register_itk
from navigation.imaging.carm import CArm, Shot, projection, render_drr, shot_at
from navigation.imaging.fluoro_registration import FluoroShot
from robot.transforms import make_transform, transform_points

AFFINE = np.array(
    [[-0.8, 0.0, 0.0, 30.0], [0.0, -0.8, 0.0, 25.0], [0.0, 0.0, 0.8, -20.0], [0, 0, 0, 1.0]]
)
SHAPE = (76, 64, 52)
T_REF_CT = make_transform(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), [5.0, -40.0, 12.0])
POINTS_CT = np.array([[-8.0, -5.0, -3.0], [7.0, 4.0, 2.0], [0.0, 10.0, 8.0]])  # mm, ct


def ct() -> np.ndarray:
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


def shots(mu: np.ndarray) -> list[FluoroShot]:
    """An AP and a lateral of ``mu`` (the product's DRR), their C-arms not sharing an
    isocentre, a calibrated principal point off centre, in ref."""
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


def _itk_or_none():
    try:
        itk = load_itk()
        itk.SiddonJacobsRayCastInterpolateImageFunction  # noqa: B018
    except (ImportError, AttributeError):
        return None
    return itk


def drr_and_metric() -> dict | None:
    """ITK's DRR at the true pose against the product's (correlation, sum ratio, per view);
    ITK's metric at the truth and 5 mm off along each axis of ct."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # as pytest's filterwarnings = error
        if _itk_or_none() is None:
            return None
        mu = ct()
        views = shots(mu)
        start = T_REF_CT @ make_transform(np.eye(3), [2.0, 1.0, -1.0])
        geo = itk_geometry(views, start, np.zeros((1, 3)))
        volume, T_ct_W = itk_volume(mu, AFFINE)
        correlation, ratio = [], []
        for v, shot in enumerate(views):
            ours = shot.line_integrals / ray_lengths(geo, v)
            theirs = itk_drr(volume, T_ct_W, geo, v, T_REF_CT)
            correlation.append(float(np.corrcoef(ours.ravel(), theirs.ravel())[0, 1]))
            ratio.append(float(theirs.sum() / ours.sum()))
        fixed = [fixed_image(s.line_integrals, geo, v) for v, s in enumerate(views)]
        at_truth = float(metric_at(volume, T_ct_W, fixed, geo, T_REF_CT))
        off = [
            float(metric_at(volume, T_ct_W, fixed, geo, T_REF_CT @ make_transform(np.eye(3), d)))
            for d in np.eye(3) * 5.0
        ]
    return {"correlation": correlation, "ratio": ratio, "at_truth": at_truth, "off": off}


def registration() -> dict | None:
    """ITK's registration from 3 mm and 2 deg off: the start's and the result's errors (mm) at
    three points of the CT."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        if _itk_or_none() is None:
            return None
        mu = ct()
        views = shots(mu)
        R = Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
        start = T_REF_CT @ make_transform(R, [2.0, -2.0, 1.0])
        geo = itk_geometry(views, start, POINTS_CT)
        volume, T_ct_W = itk_volume(mu, AFFINE)
        fixed = [fixed_image(s.line_integrals, geo, v) for v, s in enumerate(views)]
        found = register_itk(volume, T_ct_W, fixed, geo, start)["T_ref_ct"]
    truth = transform_points(T_REF_CT, POINTS_CT)

    def error_mm(T: np.ndarray) -> list[float]:
        return np.linalg.norm(transform_points(T, POINTS_CT) - truth, axis=1).tolist()

    return {"error_mm": error_mm(found), "start_error_mm": error_mm(start)}


def rtk_drrs(mu: np.ndarray, affine: np.ndarray, shots_: list[Shot]) -> list | None:
    """RTK's Joseph line integrals (n, n) of ``mu`` (NIfTI ``affine``) for each shot, through
    ``benchmarks.rtk_peer`` (numpy and itk only); ``None`` when ITK is not importable."""
    from benchmarks.rtk_peer import rtk_project, rtk_volume

    if _itk_or_none() is None:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        volume = rtk_volume(mu, affine)
        return [
            rtk_project(
                volume,
                s.source_ct,
                s.T_ct_carm[:3, :3],
                s.carm.sid_mm,
                s.carm.detector_mm,
                s.carm.pixels,
            )
            for s in shots_
        ]
