"""ITK's two-projection model of the product's shots and CT (the peer of
:mod:`benchmarks.bench_itk_twoprojection`; checked by ``tests/test_itk_twoprojection_peer.py``:
ITK's DRR at the true pose against the product's):

- **the volume**: the Siddon-Jacobs interpolator ignores an image's origin and direction: its
  world frame W is the volume's corner, voxel (x, y, z) spanning ``[x, x + 1) * spacing``. The
  CT (the product's ``attenuation`` of its HU, 1/mm) goes in as it is; ``T_ct_W`` maps W to ct
  (an axis is flipped first when the voxel axes are left-handed in ct).
- **the C-arm**: ITK's sources lie in the plane through the isocentre ``c`` normal to W's z, at
  ``D`` from it, at projection angles ``theta`` about z. Two sources anywhere fit that: ``c`` is
  the point of the plane bisecting the two tracked sources nearest the start's view of the
  targets, ``D`` its distance to them (the two C-arms need not share an isocentre), ``theta`` 0
  and the angle between them at ``c``; ``M`` (ref -> ITK's frame) is the rigid map that puts
  them there. ITK's registration transform is then ``T = M T_ref_ct T_ct_W``.
- **the detector**: a fixed image's physical points are taken as the detector's pixels in ITK's
  camera frame (source at the origin), so each shot's detector goes in exactly, its principal
  point (calibrated or not) and SID included, through the fixed image's origin, spacing and
  direction.
- **the intensities**: ITK's ray sum is the line integral over the ray's length from the source
  to the pixel (its parameter runs 0 to 1 there), so each shot's line integrals are divided by
  that length; the shots are binned 2 x 2 to 128 pixels (the product's finest level).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PIXELS = 128  # the shots binned to the product's finest level


def load_itk():
    """``itk`` with every module loaded (~35 s of CPU once). Its SWIG modules warn, as they load,
    that their builtin types have no ``__module__`` (a DeprecationWarning); raised as an error
    (pytest's ``filterwarnings = error``) inside a module's initialisation it crashes the
    interpreter, so they load here with that warning ignored."""
    import warnings

    import itk

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        itk.force_load()
    return itk


@dataclass(frozen=True)
class ItkGeometry:
    """Two shots in ITK's two-projection model: ``M`` (4, 4) ref -> ITK's frame, the isocentre
    ``c`` (3,) mm and source distance ``D`` mm, projection angles ``theta`` (2,) rad, each
    detector's camera -> C-arm rotation ``R_C_carm`` (2, 3, 3) and intrinsics (SID mm,
    principal point px, pixel mm at ``pixels``)."""

    M: np.ndarray
    c: np.ndarray
    D: float
    theta: tuple[float, float]
    R_C_carm: np.ndarray
    sid_mm: tuple[float, float]
    principal_px: tuple[tuple[float, float], tuple[float, float]]
    pixel_mm: tuple[float, float]
    pixels: int


def _rot(axis: int, a: float) -> np.ndarray:
    """A right-handed rotation by ``a`` rad about x, y or z (ITK's Euler3DTransform's)."""
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def camera_of(c: np.ndarray, D: float, theta: float) -> np.ndarray:
    """ITK's map (4, 4) from its frame (after the registration's transform) to a shot's camera
    frame (source at the origin, the isocentre at (0, 0, -D)): the gantry's rotation by
    ``-theta`` about z through ``c``, the shift putting ``c`` at (0, D, 0), and the rotation by
    -90 deg about x (SiddonJacobsRayCastInterpolateImageFunction::ComputeInverseTransform)."""
    G = np.eye(4)
    G[:3, :3] = _rot(2, -theta)
    G[:3, 3] = c - G[:3, :3] @ c
    S = np.eye(4)
    S[:3, 3] = np.array([0.0, D, 0.0]) - c
    C = np.eye(4)
    C[:3, :3] = _rot(0, -np.pi / 2)
    return C @ S @ G


def itk_geometry(shots, start: np.ndarray, targets_ct: np.ndarray, pixels: int = PIXELS):
    """The two ``FluoroShot`` s (ref) in ITK's model (:class:`ItkGeometry`), the isocentre
    placed by the start's (ref <- ct, 4 x 4) view of ``targets_ct`` (N, 3)."""
    from robot.transforms import transform_points

    src = [s.T_ref_carm()[:3, 3] for s in shots]
    p = transform_points(start, targets_ct).mean(axis=0)
    n = (src[1] - src[0]) / np.linalg.norm(src[1] - src[0])
    mid = 0.5 * (src[0] + src[1])
    c_ref = p - np.dot(p - mid, n) * n  # on the plane bisecting the two sources
    a1, a2 = src[0] - c_ref, src[1] - c_ref
    D = float(np.linalg.norm(a1))
    theta = float(np.arccos(np.clip(np.dot(a1, a2) / (D * np.linalg.norm(a2)), -1.0, 1.0)))
    y = -a1 / D  # source 1 -> c: ITK's +y at theta 0
    z = np.cross(a1, a2) / np.linalg.norm(np.cross(a1, a2))
    R = np.stack([np.cross(y, z), y, z])  # rows: ITK's axes in ref
    c = c_ref.copy()  # ITK's frame shares ref's origin at c (any point would do)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, c - R @ c_ref
    R_C, sid, pp, pix = [], [], [], []
    for s, th in zip(shots, (0.0, theta), strict=True):
        K_C = camera_of(c, D, th) @ M @ s.T_ref_carm()  # C-arm frame -> ITK's camera
        assert np.linalg.norm(K_C[:3, 3]) < 1e-6 * D, "the sources are not ITK's"
        R_C.append(K_C[:3, :3])
        sid.append(s.carm.sid_mm)
        pp.append(s.carm.principal_at(pixels))
        pix.append(s.carm.detector_mm / pixels)
    return ItkGeometry(
        M, c, D, (0.0, theta), np.array(R_C), tuple(sid), tuple(pp), tuple(pix), pixels
    )


def volume_frame(affine: np.ndarray, shape: tuple) -> tuple[np.ndarray, np.ndarray, bool]:
    """``T_ct_W`` (4, 4): the Siddon-Jacobs world W (the volume's corner; ITK's x the array's
    last axis) to ct (LPS), the spacing (x, y, z) mm, and whether the array's first axis must
    be reversed (ITK's z) to make W right-handed in ct."""
    F = np.diag([-1.0, -1.0, 1.0])
    A = (F @ affine[:3, :3])[:, ::-1]  # ITK's (x, y, z) index -> ct
    o = F @ affine[:3, 3]
    spacing = np.linalg.norm(A, axis=0)
    flip = np.linalg.det(A) < 0
    if flip:
        o = o + A[:, 2] * (shape[0] - 1)
        A = A * np.array([1.0, 1.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = A / spacing
    T[:3, 3] = o - A @ np.full(3, 0.5)  # voxel centres at (index + 0.5) * spacing in W
    return T, spacing, bool(flip)


def itk_volume(mu: np.ndarray, affine: np.ndarray):
    """The CT's attenuation ``mu`` (I, J, K) as ITK's float image (origin 0, identity
    direction: the interpolator's frame) and ``T_ct_W`` (:func:`volume_frame`)."""
    import itk

    T, spacing, flip = volume_frame(affine, mu.shape)
    a = np.ascontiguousarray(mu[::-1] if flip else mu, dtype=np.float32)
    image = itk.image_from_array(a)
    image.SetSpacing(spacing.tolist())
    return image, T


def ray_lengths(geo: ItkGeometry, view: int) -> np.ndarray:
    """Each pixel's distance from the source (pixels, pixels; rows v), mm."""
    n, pix = geo.pixels, geo.pixel_mm[view]
    cu, cv = geo.principal_px[view]
    uu, vv = np.meshgrid(np.arange(n) - cu, np.arange(n) - cv)
    return np.sqrt((uu * pix) ** 2 + (vv * pix) ** 2 + geo.sid_mm[view] ** 2)


def fixed_image(line_integrals: np.ndarray, geo: ItkGeometry, view: int):
    """A shot's line integrals (h, w; rows v) binned to ``geo.pixels`` and divided by each
    ray's length, as ITK's float image (n, n, 1) on the detector in ITK's camera frame."""
    import itk

    f = line_integrals.shape[0] // geo.pixels
    binned = line_integrals.reshape(geo.pixels, f, geo.pixels, f).mean(axis=(1, 3))
    image = itk.image_from_array(
        np.ascontiguousarray((binned / ray_lengths(geo, view))[None], np.float32)
    )
    place(image, geo, view)
    return image


def place(image, geo: ItkGeometry, view: int) -> None:
    """Put ITK's ``image`` (n, n, 1) on shot ``view``'s detector in ITK's camera frame."""
    import itk

    R, pix = geo.R_C_carm[view], geo.pixel_mm[view]
    cu, cv = geo.principal_px[view]
    image.SetSpacing([pix, pix, 1.0])
    image.SetOrigin((R @ np.array([-cu * pix, -cv * pix, geo.sid_mm[view]])).tolist())
    image.SetDirection(itk.matrix_from_array(np.ascontiguousarray(R)))


def target_region(shot, geo: ItkGeometry, targets_ref: np.ndarray, pad_mm: float):
    """The fixed image's region (ITK's ImageRegion, n x n x 1 pixels) holding the targets'
    projections (``targets_ref`` (N, 3), ref) and ``pad_mm`` about them at the patient (the
    product's finest level's ``ROI_PAD_MM``)."""
    import itk

    from navigation.imaging.carm import project

    n = geo.pixels
    f = shot.carm.pixels / n
    uv = (project(shot.P_ref, targets_ref) + 0.5) / f - 0.5
    depth = np.linalg.norm(targets_ref.mean(axis=0) - shot.T_ref_carm()[:3, 3])
    pad = pad_mm * shot.carm.sid_mm / depth / (shot.carm.detector_mm / n)
    lo = np.clip(np.floor(uv.min(axis=0) - pad), 0, n - 1).astype(int)
    hi = np.clip(np.ceil(uv.max(axis=0) + pad), 0, n - 1).astype(int)
    region = itk.ImageRegion[3]()
    region.SetIndex([int(lo[0]), int(lo[1]), 0])
    region.SetSize([int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1), 1])
    return region
