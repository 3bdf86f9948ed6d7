"""The 2D/3D registration's peer (issue 35, item 5): ITK's two-projection registration
(``itk-twoprojectionregistration``: J. Wu, "ITK-based implementation of two-projection 2D/3D
registration method with an application in patient setup for external beam radiotherapy",
Insight Journal 2010, http://hdl.handle.net/10380/3245) on the very AP and lateral shots, CT,
starts and truth of :mod:`benchmarks.bench_fluoro_independent` (its ``independent`` shots: the
seeds ``[35, GROUP, trial]``, group 1 the reported trials), set up as the module's example
``TwoProjection2D3DRegistration`` does (Euler3DTransform about the isocentre, a Siddon-Jacobs
ray-cast interpolator per shot, normalized correlation with the mean subtracted, Powell with
the example's settings): nothing here is tuned.

ITK's model and what the product's geometry becomes in it (checked by
``tests/test_itk_twoprojection_peer.py``: ITK's DRR at the true pose against the product's):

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

What cannot be expressed: nothing of the geometry (each shot's ``P`` is taken whole); ITK has
no 3D region of interest (the product renders the CT about the targets) and no acceptance.
Per trial: TRE at L3's pedicles (the larger isthmus centre's error, as
``bench_fluoro_independent._trial``), wall and CPU s, Powell's stop, beside the product's row of
the same trial (``docs/measured/fluoro_independent_rows_s4-35.jsonl``; not re-run).

    nice python -m benchmarks.bench_itk_twoprojection TRIALS [GROUP [OUT [FIRST [PADS [WORKERS]]]]]
    python -m benchmarks.bench_itk_twoprojection rows OUT.jsonl [GROUP]
    python -m benchmarks.bench_itk_twoprojection check TRIAL [GROUP]
    python -m benchmarks.bench_itk_twoprojection truths TRIALS [GROUP [FIRST]]

``PADS``: ``whole`` (the whole images, the example's) and/or mm (ITK's metric on each shot's
region about the start's targets), comma-separated; ``WORKERS`` forked processes share a scene.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import numpy as np

PRODUCT_ROWS = "docs/measured/fluoro_independent_rows_s4-35.jsonl"
PIXELS = 128  # the shots binned to the product's finest level
# The module's example's optimiser (TwoProjection2D3DRegistration.cxx), as it is.
POWELL = {"iterations": 10, "line_iterations": 4, "step": 4.0, "step_tol": 0.02, "value_tol": 1e-3}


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
    _place(image, geo, view)
    return image


def _place(image, geo: ItkGeometry, view: int) -> None:
    import itk

    R, pix = geo.R_C_carm[view], geo.pixel_mm[view]
    cu, cv = geo.principal_px[view]
    image.SetSpacing([pix, pix, 1.0])
    image.SetOrigin((R @ np.array([-cu * pix, -cv * pix, geo.sid_mm[view]])).tolist())
    image.SetDirection(itk.matrix_from_array(np.ascontiguousarray(R)))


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
    _place(ref, geo, view)
    resample = itk.ResampleImageFilter[ImageType, ImageType].New()
    resample.SetInput(volume)
    resample.SetInterpolator(interp)
    resample.SetDefaultPixelValue(0.0)
    resample.UseReferenceImageOn()
    resample.SetReferenceImage(ref)
    resample.Update()
    return itk.array_from_image(resample.GetOutput())[0].copy()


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


def metric_at(volume, T_ct_W, fixed, geo: ItkGeometry, T_ref_ct: np.ndarray, regions=None):
    """ITK's metric (-NCC with the mean subtracted, the two shots' mean; lower is better) of
    the ``fixed`` images (two :func:`fixed_image` s, or ``regions`` of them) at ``T_ref_ct``
    (ref <- ct, 4 x 4)."""
    import itk

    ImageType = type(volume)
    transform = euler_of(geo.M @ T_ref_ct @ T_ct_W, geo.c)
    metric = itk.NormalizedCorrelationTwoImageToOneImageMetric[ImageType, ImageType].New()
    metric.ComputeGradientOff()
    metric.SetSubtractMean(True)
    metric.SetTransform(transform)
    metric.SetInterpolator1(interpolator(volume, geo, 0, transform))
    metric.SetInterpolator2(interpolator(volume, geo, 1, transform))
    metric.SetFixedImage1(fixed[0])
    metric.SetFixedImage2(fixed[1])
    metric.SetMovingImage(volume)
    regions = regions or [f.GetBufferedRegion() for f in fixed]
    metric.SetFixedImageRegion1(regions[0])
    metric.SetFixedImageRegion2(regions[1])
    metric.Initialize()
    return float(metric.GetValue(transform.GetParameters()))


def register_itk(volume, T_ct_W, fixed, geo: ItkGeometry, start: np.ndarray, regions=None):
    """ITK's two-projection registration of ``fixed`` (two :func:`fixed_image` s) from
    ``start`` (ref <- ct, 4 x 4), the example's set-up (the whole images, or ``regions`` of
    them): ``T_ref_ct`` found, the metric (-NCC, the two shots' mean) there, Powell's
    iterations and stop, wall and CPU s."""
    import itk

    ImageType = type(volume)
    transform = euler_of(geo.M @ start @ T_ct_W, geo.c)
    metric = itk.NormalizedCorrelationTwoImageToOneImageMetric[ImageType, ImageType].New()
    metric.ComputeGradientOff()
    metric.SetSubtractMean(True)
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
    reg = itk.TwoProjectionImageRegistrationMethod[ImageType, ImageType].New()
    reg.SetMetric(metric)
    reg.SetOptimizer(optimizer)
    reg.SetTransform(transform)
    reg.SetInterpolator1(interpolator(volume, geo, 0, transform))
    reg.SetInterpolator2(interpolator(volume, geo, 1, transform))
    reg.SetFixedImage1(fixed[0])
    reg.SetFixedImage2(fixed[1])
    reg.SetMovingImage(volume)
    regions = regions or [f.GetBufferedRegion() for f in fixed]
    reg.SetFixedImageRegion1(regions[0])
    reg.SetFixedImageRegion2(regions[1])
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


def pedicle_tre(scene, T_ref_ct: np.ndarray) -> float:
    """The larger of L3's two isthmus centres' errors (mm) at ``T_ref_ct``, as
    ``bench_fluoro_independent._trial`` measures it."""
    from robot.transforms import transform_points

    err = transform_points(T_ref_ct, scene.pedicles_ct) - transform_points(
        scene.T_ref_ct, scene.pedicles_ct
    )
    return float(np.linalg.norm(err, axis=1).max())


def trial_inputs(scene, group: int, trial: int):
    """A trial's independent shots and start, drawn as ``bench_fluoro_independent.run`` draws
    them (:func:`benchmarks.bench_fluoro_independent.trial_inputs`), and the start's
    distances (mm, deg)."""
    from benchmarks.bench_fluoro_independent import trial_inputs as drawn

    shots, start, mm, deg, _ = drawn(scene, group, trial)
    return shots["independent"], start, mm, deg


def product_rows(path: str = PRODUCT_ROWS) -> dict:
    """The product's committed rows of its independent shots, by trial."""
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.startswith("{")]
    return {r["trial"]: r for r in rows if r["kind"] == "independent"}


def run_trial(scene, volume, T_ct_W, group: int, trial: int, product: dict, pad_mm=None) -> dict:
    """ITK's registration of one trial beside the product's committed row: on the whole
    images (``pad_mm`` None, the example's), or on the region about the start's targets."""
    from robot.transforms import transform_points

    shots, start, mm, deg = trial_inputs(scene, group, trial)
    mine = product.get(trial)
    if mine is not None and abs(mine["start_mm"] - mm) > 1e-9:
        raise SystemExit(f"{PRODUCT_ROWS}: trial {trial}'s start_mm is not group {group}'s")
    geo = itk_geometry(shots, start, scene.targets_ct)
    fixed = [fixed_image(s.line_integrals, geo, i) for i, s in enumerate(shots)]
    regions = None
    if pad_mm is not None:
        targets_ref = transform_points(start, scene.targets_ct)
        regions = [target_region(s, geo, targets_ref, pad_mm) for s in shots]
    res = register_itk(volume, T_ct_W, fixed, geo, start, regions)
    row = {"trial": trial, "group": group, "region_pad_mm": pad_mm}
    row |= {"start_mm": mm, "start_deg": deg}
    row |= {
        "start_pedicle_mm": pedicle_tre(scene, start),
        "itk_tre_mm": pedicle_tre(scene, res["T_ref_ct"]),
    }
    row |= {k: res[k] for k in ("metric", "iterations", "stop", "seconds", "cpu_seconds")}
    row["itk_converged"] = converged(row)
    if mine is not None:
        row |= {"product_tre_mm": mine["tre_mm"], "product_accepted": mine["accepted"]}
        row |= {"product_seconds": mine["seconds"], "product_cpu_seconds": mine["cpu_seconds"]}
    return row


_FORKED: dict = {}  # what run()'s forked workers share (the scene, the volume)


def _forked_trial(job: tuple) -> dict:
    trial, pad_mm = job
    f = _FORKED
    return run_trial(f["scene"], f["volume"], f["T_ct_W"], f["group"], trial, f["product"], pad_mm)


def run(
    trials: int = 5,
    group: int = 1,
    out: str | None = None,
    first: int = 0,
    pads: tuple = (None,),
    workers: int = 1,
    rows: str = PRODUCT_ROWS,
):
    """ITK on trials ``first .. first + trials - 1`` of ``group``, for each of ``pads`` (None:
    the whole images; mm: the region about the targets), ``workers`` forked processes sharing
    one scene; each row to stderr as it ends (and appended to ``out``, JSON lines); the
    tables at the end."""
    import multiprocessing

    from benchmarks.independent_scene import build_scene
    from navigation.imaging.carm import attenuation

    load_itk()
    scene = build_scene()
    volume, T_ct_W = itk_volume(attenuation(scene.ct.hu), scene.ct.affine)
    _FORKED.update(scene=scene, volume=volume, T_ct_W=T_ct_W, group=group)
    _FORKED["product"] = product_rows(rows)
    jobs = [(t, p) for p in pads for t in range(first, first + trials)]
    done = []
    with multiprocessing.get_context("fork").Pool(workers) as pool:
        for row in pool.imap_unordered(_forked_trial, jobs):
            done.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
            if out:
                with open(out, "a") as f:
                    f.write(json.dumps(row) + "\n")
    for p in pads:
        report(
            sorted((r for r in done if r["region_pad_mm"] == p), key=lambda r: r["trial"]), group
        )
    return done


def check(trial: int = 0, group: int = 1) -> dict:
    """The mapping checked on a trial's scene: ITK's DRR at the true pose against the
    product's DRR of the same CT and recorded C-arm (correlation, median ratio), and each
    against the trial's independent shot; ITK's metric at the truth and at the start."""
    from benchmarks.independent_scene import build_scene
    from navigation.imaging.carm import Shot, attenuation, projection, render_drr
    from robot.transforms import invert_transform

    itk = load_itk()
    scene = build_scene()
    mu = attenuation(scene.ct.hu)
    volume, T_ct_W = itk_volume(mu, scene.ct.affine)
    shots, start, _, _ = trial_inputs(scene, group, trial)
    geo = itk_geometry(shots, start, scene.targets_ct)
    fixed = [fixed_image(s.line_integrals, geo, v) for v, s in enumerate(shots)]
    out = {"trial": trial, "D_mm": geo.D, "theta_deg": np.degrees(geo.theta).tolist()}
    for v, shot in enumerate(shots):
        T_ct_carm = invert_transform(scene.T_ref_ct) @ shot.T_ref_carm()
        drr = Shot(shot.carm, projection(shot.carm, T_ct_carm), T_ct_carm, "check")
        ours = render_drr(mu, scene.ct.affine, drr, pixels=geo.pixels) / ray_lengths(geo, v)
        theirs = itk_drr(volume, T_ct_W, geo, v, scene.T_ref_ct)
        seen = itk.array_from_image(fixed[v])[0]
        inside = ours > 1e-4
        out[f"view{v}"] = {
            "corr_itk_product_drr": float(np.corrcoef(ours.ravel(), theirs.ravel())[0, 1]),
            "median_ratio_itk_product": float(np.median(theirs[inside] / ours[inside])),
            "corr_itk_drr_shot": float(np.corrcoef(theirs.ravel(), seen.ravel())[0, 1]),
            "corr_product_drr_shot": float(np.corrcoef(ours.ravel(), seen.ravel())[0, 1]),
        }
    out["metric_truth"] = metric_at(volume, T_ct_W, fixed, geo, scene.T_ref_ct)
    out["metric_start"] = metric_at(volume, T_ct_W, fixed, geo, start)
    print(json.dumps(out, indent=1))
    return out


def truths(trials: int, group: int = 1, first: int = 0, pads: tuple = (None, 25.0)) -> list:
    """ITK's metric at each trial's truth and start (printed, JSON lines), for each of
    ``pads``: beside a run's row (its metric at the pose ITK found), whether the truth scores
    better than what ITK found."""
    from benchmarks.independent_scene import build_scene
    from navigation.imaging.carm import attenuation
    from robot.transforms import transform_points

    load_itk()
    scene = build_scene()
    volume, T_ct_W = itk_volume(attenuation(scene.ct.hu), scene.ct.affine)
    out = []
    for trial in range(first, first + trials):
        shots, start, _, _ = trial_inputs(scene, group, trial)
        geo = itk_geometry(shots, start, scene.targets_ct)
        fixed = [fixed_image(s.line_integrals, geo, v) for v, s in enumerate(shots)]
        for pad in pads:
            regions = None
            if pad is not None:
                targets_ref = transform_points(start, scene.targets_ct)
                regions = [target_region(s, geo, targets_ref, pad) for s in shots]
            row = {"trial": trial, "region_pad_mm": pad}
            row["metric_truth"] = metric_at(volume, T_ct_W, fixed, geo, scene.T_ref_ct, regions)
            row["metric_start"] = metric_at(volume, T_ct_W, fixed, geo, start, regions)
            out.append(row)
            print(json.dumps(row), flush=True)
    return out


def from_rows(path: str, group: int = 1) -> list[dict]:
    """The table of rows a run wrote (JSON lines: its ``out`` or its stderr)."""
    with open(path) as f:
        done = [json.loads(line) for line in f if line.startswith("{")]
    report(done, group)
    return done


def converged(row: dict) -> bool:
    """Powell stopped by its tolerances, not by the example's iteration cap."""
    return "Maximum number of iterations" not in row["stop"]


def _trial_line(r: dict) -> tuple[str, str, str, str]:
    """A trial's line of the table: its start, the product's row, ITK's."""
    ours = "-"
    if "product_tre_mm" in r:
        verdict = "accepted" if r["product_accepted"] else "refused"
        ours = f"{r['product_tre_mm']:.2f} mm {verdict}, {r['product_seconds']:.0f} s / "
        ours += f"{r['product_cpu_seconds']:.0f} s CPU"
    peer = f"ITK {r['itk_tre_mm']:.2f} mm, {r['seconds']:.0f} s / {r['cpu_seconds']:.0f} s CPU, "
    peer += f"{r['iterations']} it" + ("" if converged(r) else " (the iteration cap)")
    start = f"trial {r['trial']}: start {r['start_mm']:.1f} mm / {r['start_deg']:.1f} deg"
    return (f"{start} ({r['start_pedicle_mm']:.1f} mm at the pedicles)", ours, peer, "")


def report(rows: list[dict], group: int) -> None:
    """The table: each trial's line, then success, median TRE and time, product beside ITK."""
    from benchmarks.common import print_table

    table = [_trial_line(r) for r in rows]
    tre = np.array([r["itk_tre_mm"] for r in rows])
    mine = [r for r in rows if "product_tre_mm" in r]
    ptre = np.array([r["product_tre_mm"] for r in mine])
    ok = [r["product_accepted"] and r["product_tre_mm"] <= 1.0 for r in mine]
    table.append(
        (
            "success (product: accepted and TRE <= 1 mm; ITK, which refuses nothing: TRE <= 1 mm)",
            f"{sum(ok)} of {len(mine)}" if mine else "-",
            f"ITK {int(np.sum(tre <= 1.0))} of {len(rows)}",
            "",
        )
    )
    table.append(
        (
            "TRE at L3's pedicles, median (mm); time, median (s): wall; CPU",
            f"{np.median(ptre):.2f}; {np.median([r['product_seconds'] for r in mine]):.0f}; "
            f"{np.median([r['product_cpu_seconds'] for r in mine]):.0f}"
            if mine
            else "-",
            f"ITK {np.median(tre):.2f}; {np.median([r['seconds'] for r in rows]):.0f}; "
            f"{np.median([r['cpu_seconds'] for r in rows]):.0f}",
            "",
        )
    )
    print_table(
        f"ITK's two-projection registration beside the product's (issue 35): seeds "
        f"[35, {group}, k], the independent shots, "
        + (
            "the whole images"
            if rows[0].get("region_pad_mm") is None
            else "the region about the targets"
        ),
        table,
    )


if __name__ == "__main__":
    a = sys.argv[1:]
    if a and a[0] == "check":  # check TRIAL [GROUP]
        check(int(a[1]) if len(a) > 1 else 0, int(a[2]) if len(a) > 2 else 1)
        sys.exit(0)
    if a and a[0] == "truths":  # truths TRIALS [GROUP [FIRST]]
        truths(int(a[1]), int(a[2]) if len(a) > 2 else 1, int(a[3]) if len(a) > 3 else 0)
        sys.exit(0)
    if a and a[0] == "rows":  # rows ROWS.jsonl [GROUP]
        from_rows(a[1], int(a[2]) if len(a) > 2 else 1)
        sys.exit(0)
    run(  # TRIALS [GROUP [OUT [FIRST [PADS [WORKERS]]]]]; PADS: whole,25 (comma-separated)
        int(a[0]) if a else 5,
        int(a[1]) if len(a) > 1 else 1,
        a[2] if len(a) > 2 else None,
        int(a[3]) if len(a) > 3 else 0,
        tuple(None if p == "whole" else float(p) for p in a[4].split(","))
        if len(a) > 4
        else (None,),
        int(a[5]) if len(a) > 5 else 1,
    )
