"""A cone-beam C-arm: its geometry (intrinsics and pose as a 3x4 projection) and the
digitally reconstructed radiograph (DRR) it would take of a CT, screws as metal.

Geometry (issue 22; docs/design.md section 6, ``carm-shot/1``): the source is ``sod_mm`` from
the isocentre, the flat detector ``sid_mm`` from the source, square, ``detector_mm`` across
in ``pixels`` x ``pixels``. The C-arm frame has its origin at the source, z along the central
ray toward the detector, x along the image's u (right), y along v (down); a point X (ct, LPS)
projects to ``(u, v) = (P @ [X, 1])[:2] / (P @ [X, 1])[2]``, origin at the top-left pixel's
centre. A shot read from a file is rendered with the intrinsics its ``P`` holds
(:func:`carm_of_projection`: a calibrated C-arm's principal point and SID), never with a SID
stated beside it. Views, for a prone patient: ``ap`` (the beam anterior to posterior, the
patient's left on the image's right, cranial up), ``lateral`` (the beam from the patient's
left, posterior on the image's right, cranial up), ``oblique:DEG`` (the AP view turned DEG
about the cranial axis: ``oblique:90`` is the lateral).

The DRR: attenuation ``mu = mu_water (1 + HU / 1000)`` (0 below air), line integrals through
the CT by Joseph's method, as RTK's forward projector computes them
(:mod:`navigation.imaging.drr_kernel`, which says why it is compiled here rather than RTK called);
each screw (a titanium cylinder, in place of the bone it was driven into) adds its exact
chord, found in closed form per ray, times titanium's attenuation less the bone's along its
axis. ``benchmarks/bench_diffdrr.py`` times it beside RTK and DiffDRR and compares the images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from common.errors import InputError
from navigation.tolerances import TOL
from robot.transforms import invert_transform, make_transform

MU_WATER_PER_MM = 0.02  # ~70 keV effective energy
MU_TITANIUM_PER_MM = 0.13
VIEWS = ("ap", "lateral", "oblique:DEG")


@dataclass(frozen=True)
class CArm:
    """A C-arm's fixed geometry (mm) and detector: ``principal_px`` (u, v) is where its
    central ray meets the detector, in pixels at ``pixels`` a side (None: the centre)."""

    sid_mm: float = 1000.0
    sod_mm: float = 600.0
    detector_mm: float = 300.0
    pixels: int = 512
    principal_px: tuple[float, float] | None = None

    @property
    def pixel_mm(self) -> float:
        return self.detector_mm / self.pixels

    def principal_at(self, n: int) -> tuple[float, float]:
        """The principal point (u, v) in pixels of the same detector read out at ``n`` a side
        (pixel centres: ``(c + 0.5) n / pixels - 0.5``)."""
        if self.principal_px is None:
            return (n - 1) / 2.0, (n - 1) / 2.0
        u, v = (np.asarray(self.principal_px, float) + 0.5) * (n / self.pixels) - 0.5
        return float(u), float(v)

    def intrinsics(self) -> np.ndarray:
        """K (3, 3): focal length in pixels, the principal point."""
        f = self.sid_mm / self.pixel_mm
        u, v = self.principal_at(self.pixels)
        return np.array([[f, 0.0, u], [0.0, f, v], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Shot:
    """One C-arm pose: ``P`` (3, 4) from ct to pixels, the source in ct, the view's name."""

    carm: CArm
    P: np.ndarray
    T_ct_carm: np.ndarray
    view: str

    @property
    def source_ct(self) -> np.ndarray:
        return self.T_ct_carm[:3, 3]


def view_rotation(view: str) -> np.ndarray:
    """``R_ct_carm`` (3, 3) of a named view (columns: the image's u, v and the beam, in ct)."""
    if view == "ap":
        deg = 0.0
    elif view == "lateral":
        deg = 90.0
    elif view.startswith("oblique:"):
        try:
            deg = float(view.split(":", 1)[1])
        except ValueError:
            deg = float("nan")
        if not np.isfinite(deg) or abs(deg) > 90.0:
            raise InputError("--view", "value", "oblique:DEG with DEG in -90..90", repr(view))
    else:
        raise InputError("--view", "value", f"one of {', '.join(VIEWS)}", repr(view))
    u_ap = np.array([1.0, 0.0, 0.0])  # the patient's left: the image's right
    v_ap = np.array([0.0, 0.0, -1.0])  # caudal: the image's down
    a = np.radians(deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    u, v = Rz @ u_ap, Rz @ v_ap
    return np.column_stack([u, v, np.cross(u, v)])


def shot_at(carm: CArm, view: str, isocentre_ct: np.ndarray) -> Shot:
    """The C-arm posed for ``view`` about ``isocentre_ct`` (ct, mm)."""
    R = view_rotation(view)
    source = np.asarray(isocentre_ct, float) - carm.sod_mm * R[:, 2]
    T_ct_carm = make_transform(R, source)
    return Shot(carm, projection(carm, T_ct_carm), T_ct_carm, view)


def projection(carm: CArm, T_ct_carm: np.ndarray) -> np.ndarray:
    """``P = K [R | t]`` (3, 4) from ct to pixels for a C-arm at ``T_ct_carm``."""
    R, s = T_ct_carm[:3, :3], T_ct_carm[:3, 3]
    return carm.intrinsics() @ np.hstack([R.T, (-R.T @ s)[:, None]])


def decompose(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``K`` (3, 3, positive diagonal, ``K[2, 2] = 1``) and ``T_carm_frame`` (4, 4) with
    ``P ~ K [R | t]`` (scipy's RQ decomposition; ``P``'s sign chosen so that ``det R = +1``
    and the points ahead of the source have positive depth)."""
    from scipy.linalg import rq

    P = np.asarray(P, float)
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K, R = rq(P[:, :3])
    S = np.diag(np.sign(np.diag(K)))  # S S = I: K S keeps P, its diagonal made positive
    K, R = K @ S, S @ R
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], make_transform(R, t)


def carm_of_projection(
    P: np.ndarray, pixels: int, pixel_mm: float, source: str
) -> tuple[CArm, np.ndarray]:
    """The C-arm a shot's ``P`` (3, 4) describes on its square detector (``pixels`` a side of
    ``pixel_mm``): its intrinsics (SID = focal length x pixel, the principal point) and
    ``T_frame_carm`` (4, 4). The shot's file needs no other geometry: ``P`` is the truth.

    Raises
    ------
    InputError
        ``K`` is not a C-arm's (:func:`check_intrinsics`).
    """
    K, T_carm_frame = decompose(P)
    check_intrinsics(K, (pixels, pixels), source)
    f = 0.5 * (K[0, 0] + K[1, 1])
    carm = CArm(
        sid_mm=f * pixel_mm,
        detector_mm=pixel_mm * pixels,
        pixels=int(pixels),
        principal_px=(float(K[0, 2]), float(K[1, 2])),
    )
    return carm, invert_transform(T_carm_frame)


def camera_centre(P: np.ndarray) -> np.ndarray:
    """The projection's centre (3,): the null vector of ``P``."""
    _, _, Vt = np.linalg.svd(P)
    c = Vt[-1]
    return c[:3] / c[3] if abs(c[3]) > 1e-12 else np.full(3, np.inf)


def check_intrinsics(K: np.ndarray, size_px: tuple[int, int], source: str) -> None:
    """Refuse a projection whose intrinsics ``K`` (3, 3, from :func:`decompose`) are not a flat
    detector's as the projector renders it: a focal length that is not positive, a skew over
    ``TOL.max_projection_skew`` of it, pixels whose aspect is off 1 by more than
    ``TOL.max_pixel_aspect`` (each misplaces the image's edge by up to ``size`` x that), or a
    principal point off the detector (``size_px``: w, h)."""
    fu, fv, skew = float(K[0, 0]), float(K[1, 1]), float(K[0, 1])
    if not (fu > 0 and fv > 0 and np.isfinite(K).all()):
        raise InputError(source, "P", "a projection with a positive focal length", "none")
    if abs(skew) > TOL.max_projection_skew * fu:
        raise InputError(
            source,
            "P",
            f"no skew (at most {TOL.max_projection_skew:g} of the focal length)",
            f"{skew / fu:.2g}",
        )
    if abs(fu / fv - 1.0) > TOL.max_pixel_aspect:
        raise InputError(
            source,
            "P",
            f"square pixels (focal lengths within {TOL.max_pixel_aspect:g})",
            f"{fu:.1f} and {fv:.1f} px",
        )
    w, h = size_px
    if not (0.0 <= K[0, 2] <= w - 1 and 0.0 <= K[1, 2] <= h - 1):
        raise InputError(
            source,
            "P",
            "a principal point on the detector",
            f"({K[0, 2]:.1f}, {K[1, 2]:.1f}) px on {w} x {h}",
        )


def project(P: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of points (N, 3) through ``P``."""
    h = np.asarray(points, float) @ P[:, :3].T + P[:, 3]
    return h[:, :2] / h[:, 2:3]


def check_views(beams: list[np.ndarray], source: str) -> None:
    """Refuse shots that cannot locate anything in 3D: fewer than two, or no two beams (each
    shot's central ray, (3,) unit) at least ``TOL.min_fluoro_view_deg`` apart."""
    if len(beams) < 2:
        raise InputError(source, "shots", "two or more shots of different views", "one")
    widest = max(
        float(np.degrees(np.arccos(np.clip(abs(a @ b), 0.0, 1.0))))
        for i, a in enumerate(beams)
        for b in beams[i + 1 :]
    )
    if widest < TOL.min_fluoro_view_deg:
        raise InputError(
            source,
            "views",
            f"shots at least {TOL.min_fluoro_view_deg:g} deg apart (AP and lateral)",
            f"{widest:.0f} deg",
        )


def check_in_view(P: np.ndarray, points: np.ndarray, pixels: int, source: str) -> None:
    """Refuse a shot whose field does not hold the points (N, 3) it is to show (the planned
    screws' ends where the start puts them, in ``P``'s frame): a shot of another level, or
    another patient's plan. A point behind the source is out of view."""
    points = np.asarray(points, float)
    ahead = points @ P[2, :3] + P[2, 3] > 0  # in front of the source
    uv = project(P, points)
    inside = ahead & np.all((uv >= 0.0) & (uv <= pixels - 1), axis=1)
    if not inside.all():
        raise InputError(
            source,
            "field",
            "a shot that shows the planned screws",
            f"{int(np.sum(~inside))} of {len(inside)} screw ends outside it (another level?)",
        )


def check_exposure(line_integrals: np.ndarray, saturated: np.ndarray, source: str) -> None:
    """Refuse a shot that shows nothing: over-exposed or empty (no pixel reaches
    ``TOL.min_shot_attenuation`` of line integral: the beam met no patient) or burnt out (more
    than ``TOL.max_shot_saturated`` of its pixels at the top of its window)."""
    seen = float(np.mean(line_integrals > TOL.min_shot_attenuation))
    if seen < 0.01:
        raise InputError(
            source, "image", "a shot through the patient", "empty or over-exposed (no attenuation)"
        )
    burnt = float(np.mean(saturated))
    if burnt > TOL.max_shot_saturated:
        raise InputError(
            source,
            "image",
            f"at most {100 * TOL.max_shot_saturated:g} % of pixels saturated",
            f"{100 * burnt:.0f} % (under-exposed, or windowed to nothing)",
        )


def attenuation(hu: np.ndarray) -> np.ndarray:
    """Linear attenuation (1/mm, float32) of a CT in HU."""
    return (MU_WATER_PER_MM * np.clip(1.0 + hu.astype(np.float32) / 1000.0, 0.0, None)).astype(
        np.float32
    )


def cylinder_chords(
    source: np.ndarray, dirs: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float
) -> np.ndarray:
    """Length (N,) of each ray's path inside the capped cylinder from ``a`` to ``b`` (mm):
    the infinite cylinder's quadratic, clipped to the slab between the caps."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    w = axis / length
    o = source - a
    d_perp = dirs - np.outer(dirs @ w, w)
    o_perp = o - (o @ w) * w
    A = np.einsum("ij,ij->i", d_perp, d_perp)
    B = 2.0 * d_perp @ o_perp
    C = o_perp @ o_perp - radius**2
    disc = B**2 - 4.0 * A * C
    hit = (disc > 0.0) & (A > 1e-12)
    root = np.sqrt(np.where(hit, disc, 0.0))
    safe_A = np.where(hit, A, 1.0)
    t_in, t_out = (-B - root) / (2 * safe_A), (-B + root) / (2 * safe_A)
    # The caps: the axial coordinate o.w + t d.w within [0, length].
    dw = dirs @ w
    ow = o @ w
    with np.errstate(divide="ignore", invalid="ignore"):
        c1, c2 = (0.0 - ow) / dw, (length - ow) / dw
    parallel = np.abs(dw) < 1e-12
    c_lo = np.where(parallel, -np.inf, np.minimum(c1, c2))
    c_hi = np.where(parallel, np.inf, np.maximum(c1, c2))
    inside_axially = ~parallel | ((ow >= 0) & (ow <= length))
    lo_t, hi_t = np.maximum(t_in, c_lo), np.minimum(t_out, c_hi)
    return np.where(hit & inside_axially, np.clip(hi_t - lo_t, 0.0, None), 0.0)


def _crop_to_matter(mu: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The CT cut to the box of what attenuates more than air (a view, and its affine): the
    rays' samples in air add nothing. The box from the mask's projections on each axis (the
    box ``ndimage.find_objects`` gives, at a tenth of its cost on a CT)."""
    matter = mu > 0.1 * MU_WATER_PER_MM
    in_plane = matter.any(axis=2)  # (I, J)
    extents = (in_plane.any(axis=1), in_plane.any(axis=0), matter.any(axis=(0, 1)))
    if not extents[0].any():
        return mu, affine
    # One voxel of air kept around it: the projector's sum stops at the volume's last slice.
    sl = []
    for e in extents:
        hit = np.flatnonzero(e)
        sl.append(slice(max(0, hit[0] - 1), min(e.size, hit[-1] + 2)))
    shifted = affine.copy()
    shifted[:3, 3] = affine[:3, :3] @ np.array([x.start for x in sl]) + affine[:3, 3]
    return mu[tuple(sl)], shifted


def ray_directions(shot: Shot, n: int) -> np.ndarray:
    """Unit directions (n * n, 3), ct, of the rays from the source to each pixel's centre at
    ``n`` pixels a side over the shot's detector (rows are v)."""
    pix = shot.carm.detector_mm / n
    cu, cv = shot.carm.principal_at(n)
    uu, vv = np.meshgrid((np.arange(n) - cu) * pix, (np.arange(n) - cv) * pix)
    det = np.stack([uu, vv, np.full_like(uu, shot.carm.sid_mm)], -1).reshape(-1, 3)
    dirs = det @ shot.T_ct_carm[:3, :3].T
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def drr_of_slabs(
    slabs: tuple,
    M: np.ndarray,
    m0: np.ndarray,
    shot: Shot,
    n: int,
    threads: int = 2,
    spans: np.ndarray | None = None,
) -> np.ndarray:
    """Line integrals (n, n) through a volume laid out by
    :func:`navigation.imaging.drr_kernel.slab_volumes` (``ijk = M x + m0`` from ct), along the rays
    of ``shot`` (no screws); ``spans`` (n, 2): only each row's span of columns
    (:func:`navigation.imaging.drr_kernel.row_spans`; zero elsewhere), None: every pixel."""
    import numba

    from navigation.imaging.drr_kernel import AXES, joseph_project, row_spans

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    source = M @ shot.source_ct + m0 + 1.0  # the slabs' zero border shifts the indices by one
    RM, pix = M @ shot.T_ct_carm[:3, :3], shot.carm.detector_mm / n
    cu, cv = shot.carm.principal_at(n)
    sid = float(shot.carm.sid_mm)
    spans = row_spans(None, int(n)) if spans is None else spans
    return joseph_project(slabs, AXES, source, RM, sid, pix, int(n), cu, cv, spans)


def render_drr(
    mu: np.ndarray,
    affine: np.ndarray,
    shot: Shot,
    screws: list[tuple[np.ndarray, np.ndarray, float]] = (),
    pixels: int | None = None,
    threads: int = 2,
    crop: bool = True,
) -> np.ndarray:
    """Line integrals (pixels, pixels) of attenuation through the CT along each ray of the
    shot (Joseph's projector, :mod:`navigation.imaging.drr_kernel`), with the screws' chords.

    Parameters
    ----------
    mu : (I, J, K) float32 ndarray
        Attenuation (1/mm) on the CT's voxels (:func:`attenuation`).
    affine : (4, 4) ndarray
        The CT's voxel -> RAS affine (NIfTI).
    shot : Shot
    screws : list of (entry (3,), tip (3,), diameter_mm)
        Titanium screws, ct.
    pixels : int, optional
        Render at this size instead of the detector's (the same field of view: 128 for
        registration).
    threads, crop
        Threads, and whether the CT is first cut to what attenuates more than air (the
        benchmark's peer turns both off).
    """
    from navigation.imaging.drr_kernel import slab_volumes

    n = pixels or shot.carm.pixels
    if crop:
        mu, affine = _crop_to_matter(mu, affine)
    mu = np.asarray(mu, np.float32)
    # Voxel indices from ct (LPS): ijk = inv(A) @ RAS, RAS = (-x, -y, z).
    A_inv = np.linalg.inv(affine)
    M, m0 = A_inv[:3, :3] @ np.diag([-1.0, -1.0, 1.0]), A_inv[:3, 3]
    out = drr_of_slabs(slab_volumes(mu), M, m0, shot, n, threads)
    if len(screws):
        # Each screw takes the place of the bone it was driven into: its titanium less the
        # CT's attenuation along its axis (the mean of 16 samples).
        source, dirs = shot.source_ct, ray_directions(shot, n)
        for entry, tip, diameter in screws:
            axis_ijk = np.linspace(entry, tip, 16) @ M.T + m0
            bone = ndimage.map_coordinates(mu, axis_ijk.T, order=1, mode="constant", cval=0.0)
            chords = cylinder_chords(source, dirs, entry, tip, diameter / 2.0)
            out += (MU_TITANIUM_PER_MM - float(bone.mean())) * chords.reshape(n, n)
    return out


def fluoroscope(line_integrals: np.ndarray, photons: float, rng: np.random.Generator) -> np.ndarray:
    """The line integrals a detector measures (quantum noise): ``photons`` per pixel unattenuated,
    Poisson counts, ``-log(counts / photons)`` (0 photons: noiseless)."""
    if photons <= 0:
        return line_integrals
    counts = rng.poisson(photons * np.exp(-line_integrals))
    return -np.log(np.maximum(counts, 0.5) / photons)


def display_window(line_integrals: np.ndarray) -> tuple[float, float]:
    """The fluoroscope's automatic window: from the 1st to the 99.8th percentile of what lies
    in matter (line integral above 0.05), so bone and metal show bright on grey tissue."""
    inside = line_integrals[line_integrals > 0.05]
    if inside.size < 16:
        return 0.0, 1.0
    lo, hi = np.percentile(inside, [1.0, 99.8])
    return float(lo), float(max(hi, lo + 1e-3))
