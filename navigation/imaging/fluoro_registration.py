"""2D/3D registration: the CT to the patient reference from C-arm shots of known pose (a tracked
C-arm: each shot's ``P`` maps the reference frame to pixels), as Mazor's Renaissance registers
(issue 22).

Intensity-based: DRRs of the CT (:func:`navigation.imaging.carm.render_drr`) under a candidate
``T_ref_ct`` are compared with the shots by gradient correlation (Penney et al. 1998: the mean
of the normalised cross-correlations of the x and y image gradients, robust to the shots'
window and to structures of constant intensity), within where the CT's region of interest
projects. Multi-resolution (32, 64, then 128 pixels a side, the CT's voxels merged 4, 2 and 1
a side to match; the coarse levels render a volume cut wider than the region compared),
Powell's local optimiser (scipy) over the six pose parameters from a coarse start (within
~15 mm and ~10 deg: a given start that is refused is tried again from the best starts of a
coarse grid about it, :func:`_restarts`, then from its optimum turned about the pedicles' axis,
:func:`_turned`). Each level's DRR is rendered only on the pixels
compared (:class:`navigation.imaging.fluoro_similarity.ComparedShot`). Refused, never returned
(:func:`check_fluoro_result`): a result that moves the targets further from the given start
than ``TOL.max_fluoro_change_mm`` (the optimum at a neighbouring vertebra, which looks alike);
whose similarity at the joint optimum is under the
floor ``TOL.min_fluoro_similarity``, over the shots or in any one; and, each shot registered
alone from it (:func:`view_agreement`: the tracked C-arm's pose error absorbed), one whose
shots' own optima explain them under ``TOL.min_fluoro_view_similarity`` or lie further than
``TOL.max_fluoro_view_disagreement_mm`` from it. An optimum the images accept is then refused
when the tracked C-arm's stated error budget, propagated through the shots' geometry to the
targets (:mod:`navigation.imaging.fluoro_uncertainty`), predicts more than
``TOL.max_tre_mm`` (``--max-tre-mm``) there at ``TOL.fluoro_predicted_tre_quantile``: the error
the shots share, which no image shows.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import minimize

from navigation.imaging.carm import CArm, carm_of_projection
from navigation.imaging.fluoro_acceptance import FluoroRegistrationError as FluoroRegistrationError
from navigation.imaging.fluoro_acceptance import FluoroResult as FluoroResult
from navigation.imaging.fluoro_acceptance import check_fluoro_result as check_fluoro_result
from navigation.imaging.fluoro_similarity import (
    ComparedShot,
    beams_in_ct,
    crop_attenuation,
    laid_out,
    merged_volume,
    render_level,
    view_agreement,
)
from navigation.imaging.fluoro_similarity import gradient_correlation as gradient_correlation
from navigation.imaging.fluoro_start import mask_of
from navigation.imaging.fluoro_uncertainty import TrackerBudget, check_independent_shots
from navigation.tolerances import TOL
from robot.transforms import invert_transform, make_transform, pose_to_matrix, transform_points

_merged = merged_volume  # its older name, kept for its callers

# The schedule: (pixels a side, Powell's xtol (mm, deg), ftol (relative)) by level; the last
# level restarts Powell's directions at the finest. The coarse levels need only bring the pose
# within the next level's reach (~1 mm): at ftol 1e-6 they ran to the 600-evaluation cap on
# their flat optimum, half the time of a registration (~50 s); with these (and GUARD_MM), and
# each DRR rendered on the pixels compared, a registration on bench_fluoro_independent's shots
# takes a median 3.5 s of CPU (docs/results.md; 21.6 s before, the same optima).
LEVELS = ((32, 0.05, 1e-3), (64, 0.05, 1e-3), (128, 0.03, 1e-4), (128, 0.01, 1e-5))
# The region compared about the targets, by level: the coarse levels see the whole vertebra
# and its neighbours' edges (the outline, which a 5.6 mm pixel still shows), the finest the
# pedicles and the body around the screws.
ROI_PAD_MM = {32: 45.0, 64: 45.0, 128: 25.0}
# The volume rendered at a level is cut wider than the region compared, by this much (mm): the
# cut's edge (soft tissue ends there, a step no shot has) stays outside the comparison for any
# pose the level's optimiser reaches. Without it a start ~10 mm off across the patient stayed
# there (the edge moving into the region cost more than the bone's match gained): 4 of 47
# benchmark trials ended 11.5 mm off, refused.
GUARD_MM = {32: 25.0, 64: 25.0, 128: 0.0}
# The CT's voxels merged by level (blocks of f^3, their mean): a coarse level's pixel is
# 5.6 mm at the patient (32 px) or 2.8 mm (64), which a 0.8 mm volume oversamples 4-7 times;
# the merged volume renders the same image (the detector averages it anyway) in a fraction of
# the samples.
MERGE_BY_PX = {32: 4, 64: 2, 128: 1}
# A given start the levels do not capture from (12-14 mm off on the tuning trials of
# benchmarks/bench_fluoro_independent, group 0: lost to 5-39 mm, refused) is retried, once it
# is refused, from the ``RESTARTS`` best distinct translations of a grid about it (+/-
# ``RESTART_MM``, ``RESTART_STEP_MM`` apart) scored at the coarsest level: on group 0 the
# grid's best lay 2.0-3.2 mm from the truth (starts 2-19 mm off), scoring 0.80-0.83 against
# 0.64-0.74 for the next. Every attempt passes the same acceptance; the far-optimum bound is
# still measured from the given start.
RESTART_MM = 12.0
RESTART_STEP_MM = 4.0
RESTARTS = 2
# The grid refused too (its starts are translations), the given start's optimum is tried again
# turned about the pedicles' axis by each of these (deg): an optimum at the right place turned
# about the axis its AP view hardly sees (docs/results.md, s4-35's trial 8).
TURN_DEG = (5.0, -5.0)
PEDICLE_AXIS_CT = np.array([1.0, 0.0, 0.0])  # the patient's left-right (ct, LPS)


@dataclass(frozen=True)
class FluoroShot:
    """A shot as registration uses it: line integrals (h, w), ``P`` (3, 4) from ref to pixels,
    and its C-arm. Only the detector is taken from the ``carm`` given (pixels a side, pixel
    size): its intrinsics (SID, principal point) and pose are ``P``'s
    (:func:`navigation.imaging.carm.carm_of_projection`), so a calibrated C-arm's shot renders as
    its
    ``P`` says, whatever SID its file or its caller states.

    Raises
    ------
    InputError
        ``P``'s intrinsics are not a flat detector's (skew, non-square pixels, the principal
        point off the detector, no positive focal length).
    """

    line_integrals: np.ndarray
    P_ref: np.ndarray
    carm: CArm
    name: str = "shot"
    _T_ref_carm: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        carm, T = carm_of_projection(self.P_ref, self.carm.pixels, self.carm.pixel_mm, self.name)
        object.__setattr__(self, "carm", carm)  # frozen: set once, from P
        object.__setattr__(self, "_T_ref_carm", T)

    def T_ref_carm(self) -> np.ndarray:
        """The C-arm's pose in ref from ``P = K [R | t]``."""
        return self._T_ref_carm.copy()


def _downsampled(image: np.ndarray, n: int) -> np.ndarray:
    """The shot at ``n`` pixels a side (mean of blocks: what a coarser detector would see)."""
    import cv2

    return cv2.resize(image.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)


def register_fluoro(
    hu: np.ndarray,
    affine: np.ndarray,
    shots: list[FluoroShot],
    T_ref_ct_start: np.ndarray | None,
    targets_ct: np.ndarray,
    views: list[str] | None = None,
    budget: TrackerBudget | None = None,
    max_tre_mm: float = TOL.max_tre_mm,
) -> FluoroResult:
    """``T_ref_ct`` that makes the CT's DRRs match the shots, from a start within ~15 mm and
    ~10 deg (the given start first; refused, from the best starts of a coarse grid about it:
    :func:`_restarts`), or (``T_ref_ct_start`` None) from one searched for about the pose the
    shots' ``views`` imply (:mod:`navigation.imaging.fluoro_start`).

    Parameters
    ----------
    hu, affine : the CT (HU) and its voxel -> RAS affine.
    shots : two or more shots of known pose (ref frame).
    T_ref_ct_start : (4, 4) the coarse start (e.g. from the table's position, or fiducials),
        or None: searched for.
    targets_ct : (N, 3) where registration matters (the planned entries and tips, ct mm).
    views : each shot's view name (``ap``, ``lateral``, ``oblique:DEG``), for the search.
    budget : the tracked C-arm marker's stated error (None: ``TOL``'s default), propagated to
        the targets (:func:`_with_predicted_tre`).

    Raises
    ------
    FluoroRegistrationError
        The acceptance (:func:`check_fluoro_result`) refuses the optimum from every start
        tried (the given start's refusal, carrying its result); or, when
        the start is searched for, no shot names its view, or two distinct optima score alike
        (a neighbouring level: :func:`navigation.imaging.fluoro_start.check_unique_optimum`);
        or the accepted optimum's predicted TRE from ``budget`` exceeds its bound.
    InputError
        A shot given twice (its ``P`` another's: one tracking error, not two).
    """
    check_independent_shots([s.P_ref for s in shots], [s.name for s in shots])
    problem = _Problem(hu, affine, shots, targets_ct, T_ref_ct_start)
    found = _registered(problem, T_ref_ct_start, views, targets_ct)
    budget = budget or TrackerBudget()
    return _with_predicted_tre(found, hu, affine, shots, targets_ct, budget, max_tre_mm)


def _registered(problem: _Problem, given, views, targets_ct: np.ndarray) -> FluoroResult:
    """The image-side registration: from the searched start (``given`` None), or from the
    given one, then the grid's (:func:`_restarts`), then its refused optimum turned
    (:func:`_turned`); the first accepted, or the given start's refusal."""
    if given is None:
        problem.start = _nominal_start(problem.shots, views, targets_ct)
        x = _searched_x(problem.per_shot_at, problem.centre, problem.start, targets_ct)
        problem.start = problem.pose(x)
        return _attempt(problem, np.zeros(6), targets_ct)
    try:
        return _attempt(problem, np.zeros(6), targets_ct)
    except FluoroRegistrationError as e:
        refused = e
    grid = [np.r_[t, 0.0, 0.0, 0.0] for t in (_restarts(problem) if RESTARTS > 0 else [])]
    tries = [(x0, 0.0) for x0 in grid]
    tried = 0
    for k in range(len(grid) + len(TURN_DEG)):
        if k == len(grid):  # the grid refused too: the given start's optimum turned
            tries += _turned(problem, refused.result, targets_ct)
        if k >= len(tries):
            break
        x0, deg = tries[k]
        tried += 1
        try:
            found = _attempt(problem, x0, targets_ct)
        except FluoroRegistrationError:
            continue
        return replace(found, restart_mm=float(np.linalg.norm(x0[:3])), restart_deg=deg)
    if not tried:
        raise refused
    turned = f", {tried - len(grid)} its optimum turned about the pedicles' axis"
    raise FluoroRegistrationError(
        f"{refused} (and from {tried} other starts: {len(grid)} on a +/-{RESTART_MM:g} mm grid "
        f"about it{turned if tried > len(grid) else ''})",
        refused.result,
    )


def _turned(problem: _Problem, refused: FluoroResult | None, targets_ct) -> list[tuple]:
    """The given start's refused optimum turned by each of ``TURN_DEG`` about the pedicles'
    axis (the CT's left-right, through the targets' centre): [(parameters (6,), deg), ...];
    none when it lies further than a start can be off (another level: not this one turned)."""
    from navigation.imaging.fluoro_start import turned_about

    if refused is None or not TURN_DEG:
        return []
    T0, T = problem.start, refused.T_ref_ct
    moved = np.linalg.norm(
        transform_points(T, targets_ct) - transform_points(T0, targets_ct), axis=1
    )
    if not moved.max() <= TOL.max_fluoro_change_mm:
        return []
    C = make_transform(np.eye(3), problem.centre)
    delta = invert_transform(C) @ invert_transform(T0) @ T @ C
    return [(turned_about(delta, PEDICLE_AXIS_CT, a), a) for a in TURN_DEG]


def _with_predicted_tre(found, hu, affine, shots, targets_ct, budget, bound) -> FluoroResult:
    """``found`` with its predicted TRE at the targets from the tracked C-arm's error
    ``budget`` (:func:`navigation.imaging.fluoro_uncertainty.shots_predicted_tre_mm`, over the
    bone the finest level compares); refused over ``bound`` (mm)."""
    from navigation.imaging.fluoro_uncertainty import predicted_tre_refusal, shots_predicted_tre_mm

    value = shots_predicted_tre_mm(
        found.T_ref_ct, hu, affine, shots, targets_ct, ROI_PAD_MM[128], budget
    )
    found = replace(found, predicted_tre_mm=value)
    reason = predicted_tre_refusal(value, budget, bound, len(shots))
    if reason:
        raise FluoroRegistrationError(reason, found)
    return found


def _restarts(problem: _Problem) -> list[np.ndarray]:
    """The starts (translations from the given one, mm) tried when the given one is refused:
    the coarsest level's best distinct translations on a grid about it, the given start and its
    nearest grid points left out (:func:`navigation.imaging.fluoro_start.grid_seeds`)."""
    from navigation.imaging.fluoro_start import grid_seeds

    n = LEVELS[0][0]

    def score(x: np.ndarray) -> float:  # the region compared moves with the pose
        return float(problem.per_shot_at(n, x)(x).mean())

    return grid_seeds(score, RESTART_MM, RESTART_STEP_MM, RESTARTS, away_mm=RESTART_STEP_MM)


class _Problem:
    """One registration's state: the CT cut and merged for each level (its region compared,
    and the wider volume rendered), the shots at each level's size (made once: the start's
    search asks for a level's score thousands of times), the start and the pose's parameters
    about the targets' centre, the evaluations counted."""

    def __init__(self, hu, affine, shots, targets_ct, start) -> None:
        sizes = {n for n, _, _ in LEVELS}
        self.rois = {n: _level_volume(hu, affine, targets_ct, ROI_PAD_MM[n], n) for n in sizes}
        self.crops = {
            n: _level_volume(hu, affine, targets_ct, ROI_PAD_MM[n] + GUARD_MM[n], n)
            if GUARD_MM[n] > 0
            else self.rois[n]
            for n in sizes
        }
        self.observed = {n: [_downsampled(s.line_integrals, n) for s in shots] for n in sizes}
        self.shots, self.T_ref_carm = shots, [s.T_ref_carm() for s in shots]
        self.centre = np.asarray(targets_ct, float).mean(axis=0)
        self.start, self.evaluations = start, 0

    def pose(self, x: np.ndarray) -> np.ndarray:
        """``T_ref_ct`` at the parameters ``x`` (mm, deg): a pose about the targets' centre,
        applied in ct before the start."""
        C = make_transform(np.eye(3), self.centre)
        delta = pose_to_matrix(np.concatenate([x[:3], np.radians(x[3:])]))
        return self.start @ C @ delta @ invert_transform(C)

    def per_shot_at(self, n: int, x_mask: np.ndarray):
        """Each shot's gradient correlation at ``n`` pixels, within where the region of
        interest projects at the pose ``x_mask``: ``per_shot(x, which=None, T=None)``, the
        similarity at the parameters ``x`` (or the pose ``T``); ``which``: that shot's alone
        (shape (1,))."""
        T_mask = self.pose(x_mask)
        compared = [
            ComparedShot.of(
                observed, mask_of(render_level(self.rois[n], s.carm, T_mask, T_rc, n), n)
            )
            for observed, s, T_rc in zip(self.observed[n], self.shots, self.T_ref_carm, strict=True)
        ]
        volume = self.crops[n]

        def per_shot(x: np.ndarray, which: int | None = None, T: np.ndarray | None = None):
            self.evaluations += 1
            T = self.pose(x) if T is None else T
            ks = range(len(self.shots)) if which is None else [which]
            return np.array(
                [
                    compared[k](
                        render_level(
                            volume, self.shots[k].carm, T, self.T_ref_carm[k], n, compared[k]
                        )
                    )
                    for k in ks
                ]
            )

        return per_shot


def _level_volume(hu, affine, targets_ct, pad_mm: float, n: int) -> tuple:
    """The CT cut to the targets' box padded by ``pad_mm``, merged for the level of ``n``
    pixels, laid out for the projector."""
    return laid_out(
        *merged_volume(*crop_attenuation(hu, affine, targets_ct, pad_mm), MERGE_BY_PX[n])
    )


def _multiresolution(problem: _Problem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Powell's method level after level (:data:`LEVELS`) from the parameters ``x``: the
    optimum's parameters and each shot's similarity there."""
    for n, xtol, ftol in LEVELS:
        per_shot = problem.per_shot_at(n, x)
        x = minimize(
            lambda x, f=per_shot: -float(f(x).mean()),
            x,
            method="Powell",
            options={"xtol": xtol, "ftol": ftol, "maxfev": 600},
        ).x
    return x, per_shot(x)


def _attempt(problem: _Problem, x0: np.ndarray, targets_ct: np.ndarray) -> FluoroResult:
    """The registration from the parameters ``x0``, accepted (:func:`check_fluoro_result`) or
    refused; each shot registered alone only when the joint optimum passes the first checks."""
    x, shot_similarity = _multiresolution(problem, x0)
    T = problem.pose(x)
    found = FluoroResult(
        T,
        float(shot_similarity.mean()),
        problem.evaluations,
        tuple(float(v) for v in shot_similarity),
        problem.start,
        beams_ct=beams_in_ct(T, problem.T_ref_carm),
    )
    moved = float(
        np.max(
            np.linalg.norm(
                transform_points(T, targets_ct) - transform_points(problem.start, targets_ct),
                axis=1,
            )
        )
    )
    if moved <= TOL.max_fluoro_change_mm and found.similarity >= TOL.min_fluoro_similarity:
        per_shot = problem.per_shot_at(LEVELS[-1][0], x)
        sims, apart = view_agreement(per_shot, T, problem.T_ref_carm, targets_ct)
        found = replace(
            found, evaluations=problem.evaluations, view_similarity=sims, view_disagreement_mm=apart
        )
    check_fluoro_result(found, moved)
    return found


def _nominal_start(shots, views, targets_ct) -> np.ndarray:
    """The pose the shots' views imply, or a refusal naming what is missing."""
    from navigation.imaging.fluoro_start import view_implied_start

    try:
        return view_implied_start(shots, views or [""] * len(shots), targets_ct)
    except ValueError as e:
        raise FluoroRegistrationError(f"2D/3D registration without --init: {e}") from None


def _searched_x(per_shot_at, centre, nominal, targets_ct) -> np.ndarray:
    """The coarsest level's global optimum about ``nominal`` (parameters, mm and deg), refused
    when another distinct optimum scores alike (:mod:`navigation.imaging.fluoro_start`)."""
    from navigation.imaging.fluoro_start import check_unique_optimum, global_search

    n = LEVELS[0][0]

    def score(x: np.ndarray) -> float:  # the region compared moves with the pose
        return float(per_shot_at(n, x)(x).mean())

    optima = global_search(score, centre, nominal, targets_ct)
    try:
        check_unique_optimum(optima)
    except ValueError as e:
        raise FluoroRegistrationError(f"2D/3D registration without --init: {e}") from None
    return optima[0][1]
