"""A post-operative C-arm shot as the post-operative check reads it
(:mod:`navigation.imaging.postop`):
its line integrals beside the pre-operative CT's DRR at its pose (the anatomy without the
screws), the metal that is left when the anatomy is taken away, and the shot's pose made to
agree with its anatomy. A shot's quantum noise is estimated from the shot itself
(:func:`photons_of`): the metal image is taken off its noise floor, the metal mask lies over
six times the noise, and the fits' misfit counts only what the noise does not explain.

A tracked C-arm's shot comes into the CT through the registration, whose error (a few tenths
of a mm, more at the edge of a long field) puts the shot's anatomy a little beside where the
DRR does; the screws would be measured that far off the bone. The check therefore aligns each
shot to its CT first: the shift of the shot's anatomy against the DRR that maximises their
gradient correlation (a grid at a quarter resolution over every shift the check accepts, then
Powell at full resolution; the pixels where the plan's screws may lie left out, then those the
aligned residual shows as metal; the mask stays with the shot while the DRR moves, so the
masked metal cannot pull the shift to zero), applied to ``P`` as a shift of the detector in
its plane (``P' = S P``: the same rays, the pixels relabelled, so the DRR
shifted is exactly the DRR at ``P'``). Refused: a shift beyond ``TOL.postop_max_shift_mm`` (at
the isocentre: another pose, or the registration is not this patient's) and an aligned shot
whose gradient correlation with its anatomy (Penney 1998, metal left out) stays under
``TOL.postop_min_similarity`` (a CT in another orientation, another CT).

The shot is compared with its CT only in the planned screws' neighbourhood (issue 35, s9:
within ``TOL.postop_band_mm`` of where they and their heads project, :func:`screws_band`), and
the DRR is fitted to it with a smooth background beside its scale (a quadratic in the pixel
coordinates): far from the screws, and smoothly across the field, a patient's shot sees tissue
beyond the CT's field (the torso across a lateral, the next levels), which on a shot the
product did not render put the similarity at 0.44 (AP) and 0.88 (lateral) and refused it.
Metal wider than the top-hat's square (a screw's head) is masked from the residual itself
(``WIDE_METAL``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from common.errors import InputError
from navigation.imaging.carm import (
    CArm,
    Shot,
    camera_centre,
    carm_of_projection,
    project,
    render_drr,
)
from navigation.imaging.fluoro_registration import gradient_correlation
from navigation.imaging.fluoro_similarity import ComparedShot
from navigation.tolerances import TOL

ANY_METAL = 0.1  # line integral: ~0.8 mm of titanium, far above the shots' noise (~0.02)
IN_MATTER = 0.05  # line integral of the CT's DRR: a ray through matter, not air beside it
WIDE_METAL = 0.5  # line integral: ~4 mm of titanium (MU_TITANIUM_PER_MM 0.13)


@dataclass(frozen=True)
class PostopShot:
    """A shot as the check uses it: its line integrals (h, w), the pre-operative CT's DRR at the
    same pose (h, w), ``P`` (3, 4) from ct to pixels scaled so that its third row gives depth
    (mm), the focal length (pixels), the shot's name, the pixels at the top of its window
    (h, w, bool: their metal unknown), and the shift applied to align it (pixels, (2,))."""

    line_integrals: np.ndarray
    anatomy: np.ndarray
    P: np.ndarray
    focal_px: float
    name: str
    saturated: np.ndarray
    shift_px: np.ndarray = field(default_factory=lambda: np.zeros(2))
    # The quanta a pixel's unattenuated ray carries, as the shot's own noise says
    # (:func:`photons_of`): a pixel's noise SD is ``sqrt(exp(L) / photons)``. inf: no noise.
    photons: float = np.inf
    # The metal image and its residual once computed (:func:`with_metal`), with the arrays they
    # came from: a shot replaced with other images does not reuse them.
    metal_memo: tuple | None = field(default=None, repr=False, compare=False)
    # Where the shot is compared with its CT (h, w, bool; None: the whole field): the planned
    # screws' neighbourhood (:func:`screws_band`), set by :func:`aligned`.
    region: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def source(self) -> np.ndarray:
        """The X-ray source (3,), ct."""
        return camera_centre(self.P)

    @property
    def beam(self) -> np.ndarray:
        """The central ray's direction (3,), ct (unit)."""
        return self.P[2, :3]

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit directions (N, 3, ct) of the rays from the source through pixel centres (N, 2)."""
        h = np.column_stack([pixels, np.ones(len(pixels))])
        d = np.linalg.solve(self.P[:, :3], h.T).T
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def px_per_mm(self, point_ct: np.ndarray) -> float:
        """Magnification (pixels per mm at the patient) at a point (3,) ct."""
        depth = float(self.P[2, :3] @ point_ct + self.P[2, 3])
        return self.focal_px / depth


def postop_shot(
    line_integrals: np.ndarray,
    mu: np.ndarray,
    affine: np.ndarray,
    P_ct: np.ndarray,
    carm: CArm,
    name: str,
    saturated: np.ndarray | None = None,
) -> PostopShot:
    """A shot (line integrals, ``P_ct`` (3, 4) from ct, its C-arm's detector) with the
    pre-operative CT's DRR at its pose (``mu``: :func:`navigation.imaging.carm.attenuation`,
    ``affine``: voxel -> RAS). The intrinsics are ``P``'s
    (:func:`navigation.imaging.carm.carm_of_projection`); ``carm`` gives only the detector (pixels
    a side, pixel size)."""
    P = np.asarray(P_ct, float)
    P = P / np.linalg.norm(P[2, :3])
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    carm, T_ct_carm = carm_of_projection(P, carm.pixels, carm.pixel_mm, name)
    anatomy = render_drr(mu, affine, Shot(carm, P, T_ct_carm, name))
    line = np.asarray(line_integrals, float)
    sat = np.zeros(line.shape, bool) if saturated is None else np.asarray(saturated, bool)
    n = photons_of(line, (anatomy > IN_MATTER) & ~sat)
    return PostopShot(line, anatomy, P, carm.sid_mm / carm.pixel_mm, name, sat, photons=n)


# Immerkaer (1996)'s noise operator: on white noise of SD s its output has SD 6 s, and it
# cancels the image's planes and ramps (no maintained library: scikit-image's estimate_sigma
# needs PyWavelets, not a dependency, and assumes one SD over the image).
IMMERKAER = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])
CHI2_1_MEDIAN = 0.4549  # the median of a chi-square variable of one degree of freedom


def photons_of(line_integrals: np.ndarray, mask: np.ndarray) -> float:
    """The shot's quanta per unattenuated pixel (Poisson: a pixel's variance in line integral
    ``exp(L) / photons``), from its noise within ``mask`` (h, w, bool): the median over the
    pixels of the noise operator's square over ``36 exp(L)``, which edges and metal (a
    minority) do not move; inf when the shot shows no noise."""
    c = ndimage.convolve(np.asarray(line_integrals, float), IMMERKAER, mode="nearest")
    inner = ndimage.binary_erosion(mask, iterations=1)
    if not inner.any():
        return float(np.inf)
    ratio = float(np.median(c[inner] ** 2 / (36.0 * np.exp(line_integrals[inner]))))
    return float(CHI2_1_MEDIAN / ratio) if ratio > 0 else float(np.inf)


def noise_variance(shot: PostopShot, pixels: np.ndarray) -> np.ndarray:
    """Each pixel's quantum-noise variance (N,) in line integral at pixel centres (N, 2)."""
    L = shot.line_integrals[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
    return np.exp(L) / shot.photons


def _fitted_anatomy(shot: PostopShot) -> np.ndarray:
    """The shot's anatomy (h, w): the CT's DRR scaled, on the smooth background fitted with it
    (:func:`_anatomy_fit`)."""
    scaled, background = _anatomy_fit(shot)
    return scaled + background


def _anatomy_fit(shot: PostopShot) -> tuple[np.ndarray, np.ndarray]:
    """The CT's DRR fitted to the shot on what is not metal, in the shot's region: its scale
    (a real fluoroscope's line integrals are the DRR's only to a scale) and a smooth background
    beside it, a quadratic in the pixel coordinates (an offset, and the tissue the CT does not
    hold: the torso beyond its field, which a lateral's rays cross along a chord that grows
    smoothly towards the belly). Returns the scaled DRR (h, w) and the background (h, w)."""
    line, drr = shot.line_integrals, shot.anatomy
    inside = _unsaturated_matter(shot)
    h, w = line.shape
    v, u = np.mgrid[0:h, 0:w]
    x, y = (u - 0.5 * w) / (0.5 * w), (v - 0.5 * h) / (0.5 * h)
    smooth = [np.ones((h, w)), x, y, x * x, x * y, y * y]
    keep = inside.copy()
    for _ in range(3):  # least squares on the pixels that fit: metal stands out and is dropped
        A = np.column_stack([drr[keep], *(b[keep] for b in smooth)])
        coef, *_ = np.linalg.lstsq(A, line[keep], rcond=None)
        background = sum(c * b for c, b in zip(coef[1:], smooth, strict=True))
        resid = line - (coef[0] * drr + background)
        keep = inside & (np.abs(resid) < 3.0 * 1.4826 * np.median(np.abs(resid[keep])) + 1e-3)
    return coef[0] * drr, background


def metal_image(shot: PostopShot, element_px: int) -> np.ndarray:
    """The shot's metal (h, w): the shot less its anatomy, then the white top-hat over an
    ``element_px`` square (what the subtraction leaves of the anatomy's broad shapes)."""
    return _metal_and_residual(shot, element_px)[0]


def _metal_and_residual(shot: PostopShot, element_px: int) -> tuple[np.ndarray, np.ndarray]:
    """The shot's metal image (:func:`metal_image`) and the residual it is taken from (the
    shot less its fitted anatomy, h, w): one anatomy fit for both, or the memo's."""
    memo = shot.metal_memo
    if (
        memo is not None
        and memo[0] == element_px
        and all(a is b for a, b in zip(memo[1:5], _metal_inputs(shot), strict=True))
    ):
        return memo[5], memo[6]
    resid = shot.line_integrals - _fitted_anatomy(shot)
    metal = ndimage.white_tophat(resid, size=(element_px, element_px))
    # Less its floor: the top-hat takes away the opening, which over noise is the noise's lower
    # envelope, so noise alone leaves ~2.5 SD everywhere (0.12 in line integral through a
    # torso), an offset no screw's chords explain (s8's rows: a third of the fits' misfit).
    # The median over the anatomy, the whole field's: metal is a small part of it (not of the
    # screws' band, where it moved the floor and a screw 1 mm, s9's group 2).
    inside = _unsaturated_matter(shot, whole_field=True)
    return (metal - float(np.median(metal[inside])) if inside.any() else metal), resid


def _unsaturated_matter(shot: PostopShot, whole_field: bool = False) -> np.ndarray:
    """(h, w) bool: the pixels whose ray crosses matter in the CT and that are not burnt out,
    within the shot's region (where it is compared with its CT) or over the whole field."""
    return _matter(shot, whole_field) & ~shot.saturated


def _matter(shot: PostopShot, whole_field: bool = False) -> np.ndarray:
    """(h, w) bool: the pixels whose ray crosses matter in the CT, within the shot's region
    (or over the whole field)."""
    inside = shot.anatomy > IN_MATTER
    return inside if whole_field or shot.region is None else inside & shot.region


def _metal_inputs(shot: PostopShot) -> tuple:
    return shot.line_integrals, shot.anatomy, shot.saturated, shot.region


def with_metal(shot: PostopShot, element_px: int) -> PostopShot:
    """The shot carrying its metal image (computed once: the similarity check and the fits
    both read it)."""
    metal, resid = _metal_and_residual(shot, element_px)
    return replace(shot, metal_memo=(element_px, *_metal_inputs(shot), metal, resid))


def _metal_mask(shot: PostopShot, element_px: int) -> np.ndarray:
    # A 5 x 5 median first, over six times the noise where the anatomy is: a shot's quantum
    # noise through a torso (SD 0.05-0.1 in line integral) puts pixels over ANY_METAL all over
    # the field, and a mask with holes wherever the shot is brighter than its DRR pulled the
    # alignment 3.5 px (1.2 mm) in s8's rows (bench_postop_independent's own shots, seeds
    # [35, 10, 0]); a screw's shadow (over 10 pixels wide) keeps its core, the dilation its edge.
    inside = _unsaturated_matter(shot)
    typical = float(np.median(shot.line_integrals[inside])) if inside.any() else 0.0
    floor = max(ANY_METAL, 6.0 * float(np.sqrt(np.exp(typical) / shot.photons)))
    metal_px, residual = _metal_and_residual(shot, element_px)
    metal = ndimage.median_filter(metal_px, size=5) > floor
    # And metal wider than the top-hat's square (a screw's head, which the top-hat hollows):
    # where the shot exceeds its anatomy by more than ~4 mm of titanium, which no bone's
    # mismatch reaches.
    metal |= ndimage.median_filter(residual, size=5) > WIDE_METAL
    return ndimage.binary_dilation(metal, iterations=3) | shot.saturated


def segment_distance(pixels: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (N,) of pixel centres (N, 2) from the segment a-b (pixels)."""
    ab = b - a
    t = np.clip(((pixels - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(pixels - (a + t[:, None] * ab), axis=1)


def near_segment(shape: tuple[int, int], a: np.ndarray, b: np.ndarray, reach: float) -> np.ndarray:
    """The pixels (h, w, bool) whose centres lie within ``reach`` (pixels) of the segment a-b
    (pixel coordinates (u, v)): a projected screw's surroundings, computed in its box only."""
    h, w = shape
    out = np.zeros((h, w), bool)
    lo = np.floor(np.minimum(a, b) - reach).astype(int).clip(0, [w - 1, h - 1])
    hi = np.ceil(np.maximum(a, b) + reach).astype(int).clip(0, [w - 1, h - 1])
    if np.any(hi <= lo):
        return out
    vv, uu = np.mgrid[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
    pix = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
    out[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1] = (segment_distance(pix, a, b) <= reach).reshape(
        uu.shape
    )
    return out


def footprint(shot: PostopShot, screws: list[tuple], beyond_mm: float | None = None) -> np.ndarray:
    """The pixels (h, w, bool) where the planned screws' metal may lie: within
    ``TOL.postop_search_mm`` (at the patient, or ``beyond_mm``) of where each projects, its
    shank (its radius) and its head (the head's region behind the entry:
    :func:`navigation.imaging.screw_heads.head_cylinder`) (``screws``: (name, entry (3,),
    tip (3,), diameter_mm, length_mm), ct)."""
    from navigation.imaging.screw_heads import head_cylinder

    beyond = TOL.postop_search_mm if beyond_mm is None else beyond_mm
    near = np.zeros(shot.line_integrals.shape, bool)
    for _, a3, b3, diameter, _ in screws:
        back, _, head_radius = head_cylinder(a3, b3)
        for p, q, radius in ((a3, b3, diameter / 2), (back, a3, head_radius)):
            a, b = project(shot.P, np.array([p, q]))
            reach = (radius + beyond) * shot.px_per_mm(0.5 * (p + q))
            near |= near_segment(near.shape, a, b, reach)
    return near


def screws_band(shot: PostopShot, screws: list[tuple]) -> np.ndarray:
    """The planned screws' neighbourhood (h, w, bool), where the shot is compared with its CT:
    within ``TOL.postop_band_mm`` (at the patient) of where each screw and its head project
    (rows as :func:`footprint` takes). Far from them the shot may see tissue beyond the CT's
    field (the torso across, the next levels), which the CT's DRR cannot show."""
    return footprint(shot, screws, TOL.postop_band_mm)


def anatomy_similarity(shot: PostopShot, element_px: int) -> float:
    """The gradient correlation of the shot with its CT's DRR in matter, the metal (dilated)
    and saturated pixels replaced by the anatomy's own values, both at a quarter of the
    detector's resolution (mean of 4 x 4 blocks, as 2D/3D registration compares them: a
    shot's quantum noise, 0.03 in line integral through thick bone, would dominate the full
    resolution's gradients)."""
    scaled, background = _anatomy_fit(shot)
    seen = np.where(_metal_mask(shot, element_px), scaled, shot.line_integrals - background)
    inside = _quarter(_matter(shot).astype(np.float64)) > 0.99
    return gradient_correlation(_quarter(seen), _quarter(scaled), inside)


def _quarter(image: np.ndarray) -> np.ndarray:
    """The image at a quarter of its resolution (mean of 4 x 4 blocks)."""
    import cv2

    h, w = image.shape
    size = (max(w // 4, 8), max(h // 4, 8))
    return cv2.resize(image.astype(np.float32), size, interpolation=cv2.INTER_AREA)


def _shifted(image: np.ndarray, shift: np.ndarray, order: int = 1) -> np.ndarray:
    """The image moved by ``shift`` = (du, dv) pixels."""
    return ndimage.shift(image, (shift[1], shift[0]), order=order, mode="nearest")


def aligned(shot: PostopShot, element_px: int, screws: list[tuple], source: str) -> PostopShot:
    """The shot with its pose made to agree with its anatomy (see the module), checked; the
    shift is judged in mm where the planned ``screws`` are (rows as :func:`footprint` takes).

    Raises
    ------
    InputError
        A shift beyond ``TOL.postop_max_shift_mm`` at the isocentre, or a similarity under
        ``TOL.postop_min_similarity`` once aligned.
    """
    from scipy.optimize import minimize

    centre = np.mean([p for row in screws for p in row[1:3]], axis=0)
    reach = (TOL.postop_max_shift_mm + 1.0) * shot.px_per_mm(centre)
    shot = replace(shot, region=screws_band(shot, screws))
    inside = _matter(shot)
    # First without wherever the plan's screws may be (the metal is not yet known: a misaligned
    # anatomy would itself look like metal in the residual): a grid at a quarter resolution
    # over every shift a check accepts, then Powell at full resolution.
    keep = inside & ~footprint(shot, screws) & ~shot.saturated
    q = [_quarter(x) for x in (shot.line_integrals, shot.anatomy)]
    q_keep = _quarter(keep.astype(np.float64)) > 0.99
    steps = np.arange(-np.ceil(reach / 4), np.ceil(reach / 4) + 1)
    grid = [(du, dv) for du in steps for dv in steps if np.hypot(du, dv) <= reach / 4 + 1]
    # The shot's side of each comparison computed once per mask (ComparedShot: the same sums
    # in the same order as gradient_correlation, the moved anatomy's only over the mask's box).
    q_seen = ComparedShot.of(q[0], q_keep)
    best = max(grid, key=lambda d: q_seen(_shifted(q[1], np.asarray(d, float))))
    shift = 4.0 * np.array(best, float)
    # Then without the metal the shot shows at that shift.
    for mask in (keep, None):
        if mask is None:
            trial = replace(shot, anatomy=_shifted(shot.anatomy, shift))
            mask = inside & ~_metal_mask(trial, element_px)
        seen = ComparedShot.of(shot.line_integrals, mask)
        res = minimize(
            lambda d, c=seen: -c(_shifted(shot.anatomy, np.asarray(d, float))),
            shift,
            method="Powell",
            options={"xtol": 0.02, "ftol": 1e-6},
        )
        shift = np.asarray(res.x, float)
    S = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]], [0.0, 0.0, 1.0]])
    out = replace(
        shot, P=S @ shot.P, anatomy=_shifted(shot.anatomy, shift, order=3), shift_px=shift
    )
    total = shift
    mm = float(np.linalg.norm(total)) / shot.px_per_mm(centre)
    if not mm <= TOL.postop_max_shift_mm:
        raise InputError(
            source,
            "P",
            f"a shot within {TOL.postop_max_shift_mm:g} mm of where its pose and the "
            "registration put it",
            f"its anatomy {mm:.1f} mm away (another pose or patient, a CT in another orientation)",
        )
    out = with_metal(out, element_px)
    similarity = anatomy_similarity(out, element_px)
    if not similarity >= TOL.postop_min_similarity:
        raise InputError(
            source,
            "image",
            f"a shot of its CT (similarity >= {TOL.postop_min_similarity:g} once aligned)",
            f"{similarity:.2f}: a CT in another orientation, or another patient's",
        )
    return out
