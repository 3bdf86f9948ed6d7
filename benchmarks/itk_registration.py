"""ITK's two-projection registration wired as the module's example
``TwoProjection2D3DRegistration`` wires it (the peer of
:mod:`benchmarks.bench_itk_twoprojection`): an Euler3DTransform about the isocentre, a
Siddon-Jacobs ray-cast interpolator per shot, normalized correlation with the mean subtracted,
Powell with the example's settings; ITK's DRR through ResampleImageFilter. Nothing is tuned.
The geometry it runs on: :mod:`benchmarks.itk_geometry`.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.itk_geometry import ItkGeometry, place

# The module's example's optimiser (TwoProjection2D3DRegistration.cxx), as it is.
POWELL = {"iterations": 10, "line_iterations": 4, "step": 4.0, "step_tol": 0.02, "value_tol": 1e-3}


def euler_of(T_W: np.ndarray, c: np.ndarray):
    """ITK's Euler3DTransform (ZYX, centre ``c``) equal to ``T_W`` (4, 4)."""
    import itk

    t = itk.Euler3DTransform[itk.D].New()
    t.SetComputeZYX(True)
    t.SetCenter(c.tolist())
    t.SetMatrix(itk.matrix_from_array(np.ascontiguousarray(T_W[:3, :3])))
    t.SetTranslation((T_W[:3, 3] - c + T_W[:3, :3] @ c).tolist())
    return t


def matrix_of(transform) -> np.ndarray:
    """An ITK transform's (4, 4) matrix."""
    T = np.eye(4)
    import itk

    T[:3, :3] = itk.array_from_matrix(transform.GetMatrix())
    T[:3, 3] = np.asarray(transform.GetOffset())
    return T


def interpolator(volume, geo: ItkGeometry, view: int, transform):
    import itk

    ImageType = type(volume)
    interp = itk.SiddonJacobsRayCastInterpolateImageFunction[ImageType, itk.D].New()
    interp.SetProjectionAngle(geo.theta[view])
    interp.SetFocalPointToIsocenterDistance(geo.D)
    interp.SetThreshold(0.0)
    interp.SetTransform(transform)
    interp.Initialize()
    return interp


def itk_drr(volume, T_ct_W: np.ndarray, geo: ItkGeometry, view: int, T_ref_ct: np.ndarray):
    """ITK's DRR (pixels, pixels; rows v) of the volume at ``T_ref_ct``: the ray sums over the
    rays' lengths (as :func:`fixed_image`'s), through ResampleImageFilter as the example."""
    import itk

    transform = euler_of(geo.M @ T_ref_ct @ T_ct_W, geo.c)
    interp = interpolator(volume, geo, view, transform)
    ImageType = type(volume)
    ref = itk.image_from_array(np.zeros((1, geo.pixels, geo.pixels), np.float32))
    place(ref, geo, view)
    resample = itk.ResampleImageFilter[ImageType, ImageType].New()
    resample.SetInput(volume)
    resample.SetInterpolator(interp)
    resample.SetDefaultPixelValue(0.0)
    resample.UseReferenceImageOn()
    resample.SetReferenceImage(ref)
    resample.Update()
    return itk.array_from_image(resample.GetOutput())[0].copy()


def _wire(method, volume, geo: ItkGeometry, transform, fixed, regions=None) -> None:
    """Give ITK's two-image ``method`` (the metric or the registration: the same setters) the
    transform, one interpolator per shot, the ``fixed`` images (or ``regions`` of them) and the
    moving ``volume``."""
    method.SetTransform(transform)
    method.SetInterpolator1(interpolator(volume, geo, 0, transform))
    method.SetInterpolator2(interpolator(volume, geo, 1, transform))
    method.SetFixedImage1(fixed[0])
    method.SetFixedImage2(fixed[1])
    method.SetMovingImage(volume)
    regions = regions or [f.GetBufferedRegion() for f in fixed]
    method.SetFixedImageRegion1(regions[0])
    method.SetFixedImageRegion2(regions[1])


def _metric(volume):
    """ITK's normalized correlation of two images to one, the mean subtracted (the example's)."""
    import itk

    ImageType = type(volume)
    metric = itk.NormalizedCorrelationTwoImageToOneImageMetric[ImageType, ImageType].New()
    metric.ComputeGradientOff()
    metric.SetSubtractMean(True)
    return metric


def metric_at(volume, T_ct_W, fixed, geo: ItkGeometry, T_ref_ct: np.ndarray, regions=None):
    """ITK's metric (-NCC with the mean subtracted, the two shots' mean; lower is better) of
    the ``fixed`` images (two :func:`fixed_image` s, or ``regions`` of them) at ``T_ref_ct``
    (ref <- ct, 4 x 4)."""
    transform = euler_of(geo.M @ T_ref_ct @ T_ct_W, geo.c)
    metric = _metric(volume)
    _wire(metric, volume, geo, transform, fixed, regions)
    metric.Initialize()
    return float(metric.GetValue(transform.GetParameters()))


def _powell():
    """ITK's Powell optimiser with the example's settings (:data:`POWELL`)."""
    import itk

    optimizer = itk.PowellOptimizer.New()
    optimizer.SetMaximize(False)
    optimizer.SetMaximumIteration(POWELL["iterations"])
    optimizer.SetMaximumLineIteration(POWELL["line_iterations"])
    optimizer.SetStepLength(POWELL["step"])
    optimizer.SetStepTolerance(POWELL["step_tol"])
    optimizer.SetValueTolerance(POWELL["value_tol"])
    scales = itk.OptimizerParameters[itk.D](6)
    for i, s in enumerate([180.0 / np.pi] * 3 + [1.0] * 3):  # the example's: 1/rad-per-deg
        scales.SetElement(i, s)
    optimizer.SetScales(scales)
    return optimizer


def register_itk(volume, T_ct_W, fixed, geo: ItkGeometry, start: np.ndarray, regions=None):
    """ITK's two-projection registration of ``fixed`` (two :func:`fixed_image` s) from
    ``start`` (ref <- ct, 4 x 4), the example's set-up (the whole images, or ``regions`` of
    them): ``T_ref_ct`` found, the metric (-NCC, the two shots' mean) there, Powell's
    iterations and stop, wall and CPU s."""
    import itk

    ImageType = type(volume)
    transform = euler_of(geo.M @ start @ T_ct_W, geo.c)
    optimizer = _powell()
    reg = itk.TwoProjectionImageRegistrationMethod[ImageType, ImageType].New()
    reg.SetMetric(_metric(volume))
    reg.SetOptimizer(optimizer)
    _wire(reg, volume, geo, transform, fixed, regions)
    reg.SetInitialTransformParameters(transform.GetParameters())
    t0, c0 = time.perf_counter(), time.process_time()
    reg.StartRegistration()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    found = itk.Euler3DTransform[itk.D].New()
    found.SetComputeZYX(True)
    found.SetCenter(geo.c.tolist())
    found.SetParameters(reg.GetLastTransformParameters())
    T_W = matrix_of(found)
    T_ref_ct = np.linalg.inv(geo.M) @ T_W @ np.linalg.inv(T_ct_W)
    return {
        "T_ref_ct": T_ref_ct,
        "metric": float(optimizer.GetValue()),
        "iterations": int(optimizer.GetCurrentIteration()),
        "stop": str(optimizer.GetStopConditionDescription()),
        "seconds": wall,
        "cpu_seconds": cpu,
    }
