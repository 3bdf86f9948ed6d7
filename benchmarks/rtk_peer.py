"""RTK's Joseph forward projector (``itk-rtk``), called as a user of the field's library calls
it: the benchmarks' peer projector, sharing no code with ``navigation.imaging.carm`` (it imports
numpy and itk only).

A C-arm shot is given to RTK as its general geometry (``ThreeDCircularProjectionGeometry``
``AddProjection(source, detector centre, detector u, detector v)``), all in ITK's physical
frame, which is LPS like the product's ct frame; the volume is an ITK image whose index -> LPS
map is the NIfTI voxel -> RAS affine with x and y negated.
"""

from __future__ import annotations

import numpy as np


def rtk_volume(mu: np.ndarray, affine: np.ndarray):
    """An ITK image of ``mu`` (I, J, K, 1/mm; NIfTI ``affine`` voxel -> RAS), in LPS. ITK's
    numpy views are (z, y, x): the image's x axis is the array's last, so the direction
    matrix takes the affine's columns reversed."""
    import itk

    mu = np.ascontiguousarray(mu, dtype=np.float32)
    A = (np.diag([-1.0, -1.0, 1.0]) @ affine[:3, :3])[:, ::-1]
    spacing = np.linalg.norm(A, axis=0)
    image = itk.image_from_array(mu)  # a copy: the image owns its buffer
    image.SetSpacing(spacing.tolist())
    image.SetOrigin((np.diag([-1.0, -1.0, 1.0]) @ affine[:3, 3]).tolist())
    image.SetDirection(itk.matrix_from_array(np.ascontiguousarray(A / spacing)))
    return image


def rtk_project(
    volume,
    source: np.ndarray,
    R: np.ndarray,
    sid_mm: float,
    detector_mm: float,
    n: int,
    threads: int = 2,
) -> np.ndarray:
    """Line integrals (n, n) through an RTK volume (:func:`rtk_volume`) of the shot whose
    source is ``source`` (3,) (LPS, mm) and whose axes are the columns of ``R`` (3, 3): u
    (right), v (down), the beam; the detector square, ``detector_mm`` across in ``n`` pixels,
    ``sid_mm`` along the beam, centred on it (rows are v)."""
    import itk
    from itk import RTK

    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(threads)
    pix = detector_mm / n
    corner = -(n - 1) / 2.0 * pix
    stack = itk.image_from_array(np.zeros((1, n, n), np.float32))
    stack.SetSpacing([pix, pix, 1.0])
    stack.SetOrigin([corner, corner, 0.0])
    geometry = RTK.ThreeDCircularProjectionGeometry.New()
    point, vector = itk.Point[itk.D, 3], itk.Vector[itk.D, 3]
    source = np.asarray(source, float)
    geometry.AddProjection(
        point(source.tolist()),
        point((source + sid_mm * R[:, 2]).tolist()),
        vector(R[:, 0].tolist()),
        vector(R[:, 1].tolist()),
    )
    image_type = itk.Image[itk.F, 3]
    projector = RTK.JosephForwardProjectionImageFilter[image_type, image_type].New()
    projector.SetInput(0, stack)
    projector.SetInput(1, volume)
    projector.SetGeometry(geometry)
    projector.Update()
    return itk.array_from_image(projector.GetOutput())[0].astype(np.float64)
