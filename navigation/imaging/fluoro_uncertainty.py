"""The 2D/3D registration's predicted error at the targets from the tracked C-arm's error
budget (issue 35): what the tracker's error alone can do to a registration, whatever the
images show.

Each shot's ``P`` comes from the tracked C-arm marker's pose at the moment of the shot, so the
marker's tracking error moves the C-arm the registration believes in: the pose it finds moves
the anatomy with it. The images cannot see the part of that error the shots share
(:func:`navigation.imaging.fluoro_similarity.view_agreement` sees only what they disagree
on), so a registration that passes every image check can still be over 1 mm off at the
pedicles (docs/results.md, trial 25). The budget is the user's statement of the tracker's
error, never a measurement of it.

The model (first-order propagation of covariance through an implicit least-squares
optimum, Hartley and Zisserman 2004, section 5.2; the registration's image match taken as a
reprojection match of the bone it compares):

- shot ``k``'s recorded pose is ``T_ref_carm_k E(e_k)``, ``E`` a rigid error of the marker:
  ``e_k = (tau, phi)``, a translation ``tau`` (mm) and a rotation ``phi`` (rad, a rotation
  vector) about the marker at ``marker_carm`` (the C-arm frame), each axis drawn from
  ``N(0, sigma^2)`` (the budget), independently for each shot;
- the registration finds the pose ``D(x) T_ref_ct`` (``x``: a translation and a rotation
  about the targets' centre, ref) that reprojects the bone points ``X_i`` through the recorded
  poses where the true poses put them: ``min_x sum_k,i |pi_k(x, e_k; X_i) - pi_k(0, 0; X_i)|^2``
  (pixels);
- at ``e = 0`` the optimum is ``x = 0``; to first order (the implicit function theorem)
  ``dx = -(J_x^T J_x)^-1 J_x^T J_e e``, and the targets move by ``dX_t = dt + dw x (X_t - c)``;
- the registration's own error (issue 35, item 4: group 22's false accepts): each shot's
  image match off by ``TOL.fluoro_image_sigma_mm`` per axis in its image plane
  (:func:`image_sensitivity`), through the same map; and each shot's weight in the match
  (:func:`shot_weights`): an oblique's ``TOL.fluoro_oblique_weight`` beside an AP's or a
  lateral's 1 (the product's similarity pulls less towards an oblique than its bone's
  reprojection would: with equal weights the map put 0.71 mm where the tracker's error made
  1.0 mm, the images and the optimiser 0.075 mm; ``benchmarks.fluoro_error_split``);
- the predicted TRE is a quantile of the largest target move over a seeded Monte Carlo of
  ``e`` (and the image errors) through that linear map (:func:`predicted_tre_mm`).

Pure functions on arrays; the Jacobians by central differences (a dozen parameters, a few
hundred points: cheaper to write and check than the closed form).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common.errors import InputError
from navigation.tolerances import TOL
from robot.transforms import transform_points

# The bone the registration compares at its finest level (ROI_PAD_MM[128]) stands for its
# image match; at most this many of its voxels, evenly strided (the map converges long
# before: 500 and 4000 points agree to 1 % on bench_fluoro_independent's scene).
MAX_POINTS = 1500
DRAWS = 4000  # Monte Carlo draws of the budget through the linear map (seeded)
STEP = 1e-4  # central differences (mm, rad)
MAX_SIGMA = 5.0  # the largest tracking error stated (mm, deg per axis)


@dataclass(frozen=True)
class TrackerBudget:
    """The tracked C-arm marker's pose error a user states: per axis RMS, ``sigma_mm`` (mm)
    and ``sigma_deg`` (deg, about the marker), independent for each shot."""

    sigma_mm: float = TOL.carm_tracking_sigma_mm
    sigma_deg: float = TOL.carm_tracking_sigma_deg

    def describe(self) -> str:
        return f"{self.sigma_mm:g} mm / {self.sigma_deg:g} deg per axis at the C-arm marker"


def tracker_budget(sigma_mm: float, sigma_deg: float, source: str) -> TrackerBudget:
    """A budget a user states, or an InputError naming ``source``: each figure finite, not
    negative and at most ``MAX_SIGMA`` (mm, deg: beyond, no tracker to navigate with)."""
    for value, unit in ((sigma_mm, "mm"), (sigma_deg, "deg")):
        if not 0.0 <= value <= MAX_SIGMA:
            raise InputError(
                source, "value", f"a tracking error of 0-{MAX_SIGMA:g} {unit} per axis", str(value)
            )
    return TrackerBudget(float(sigma_mm), float(sigma_deg))


def bone_points_ct(
    hu: np.ndarray, affine: np.ndarray, targets_ct: np.ndarray, pad_mm: float
) -> np.ndarray:
    """The CT's bone voxels (HU over ``TOL.ct_bone_hu``) within the targets' box padded by
    ``pad_mm``: (M, 3) ct (LPS) mm, at most :data:`MAX_POINTS`, evenly strided; the targets
    themselves when the box holds no bone."""
    A_inv = np.linalg.inv(affine)
    flip = np.array([-1.0, -1.0, 1.0])  # ct (LPS) <-> the affine's RAS
    ijk = (np.asarray(targets_ct, float) * flip) @ A_inv[:3, :3].T + A_inv[:3, 3]
    pad = pad_mm / float(np.mean(np.linalg.norm(affine[:3, :3], axis=0)))
    lo = np.clip(np.floor(ijk.min(axis=0) - pad), 0, None).astype(int)
    hi = np.minimum(np.ceil(ijk.max(axis=0) + pad).astype(int) + 1, hu.shape)
    sub = hu[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    idx = np.argwhere(sub > TOL.ct_bone_hu)
    if len(idx) == 0:
        return np.asarray(targets_ct, float).copy()
    idx = idx[:: max(1, int(np.ceil(len(idx) / MAX_POINTS)))] + lo
    return (idx @ affine[:3, :3].T + affine[:3, 3]) * flip


def _rigid(w: np.ndarray, t: np.ndarray, about: np.ndarray) -> np.ndarray:
    """(4, 4): turn by the rotation vector ``w`` (rad) about the point ``about``, then move
    by ``t`` (mm)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(w).as_matrix()
    T[:3, 3] = about - T[:3, :3] @ about + t
    return T


def _pixels(K: np.ndarray, T_carm_ref: np.ndarray, points_ref: np.ndarray) -> np.ndarray:
    """(M, 2) the points' pixels through ``K [R | t]``."""
    h = (points_ref @ T_carm_ref[:3, :3].T + T_carm_ref[:3, 3]) @ K.T
    return h[:, :2] / h[:, 2:3]


def target_sensitivity(
    K: list[np.ndarray],
    T_ref_carm: list[np.ndarray],
    marker_carm: list[np.ndarray],
    points_ref: np.ndarray,
    targets_ref: np.ndarray,
    weights: list[float] | None = None,
) -> np.ndarray:
    """The first-order map from the shots' marker errors to the targets' registration error.

    Parameters
    ----------
    K : each shot's intrinsics (3, 3).
    T_ref_carm : each shot's C-arm pose (4, 4), ref <- C-arm, as recorded.
    marker_carm : each shot's marker position (3,), C-arm frame (mm): the rotations' pivot.
    points_ref : (M, 3) the bone the registration compares, ref mm (M >= 3, not collinear).
    targets_ref : (N, 3) where the error matters, ref mm.
    weights : each shot's weight in the match (None: 1 each; :func:`shot_weights`).

    Returns
    -------
    (3N, 6S) ndarray: the targets' moves (ref mm, target after target) per the shots' errors
    (shot after shot: translation mm (3) then rotation vector rad (3), C-arm frame).
    """
    c = targets_ref.mean(axis=0)
    shots = list(zip(K, T_ref_carm, marker_carm, _roots(weights, len(K)), strict=True))

    def residual(x: np.ndarray, e: np.ndarray) -> np.ndarray:
        moved = transform_points(_rigid(x[3:], x[:3], c), points_ref)
        out = []
        for k, (Kk, T, m, r) in enumerate(shots):
            E = _rigid(e[6 * k + 3 : 6 * k + 6], e[6 * k : 6 * k + 3], np.asarray(m, float))
            recorded = np.linalg.inv(T @ E)
            seen = _pixels(Kk, recorded, moved) - _pixels(Kk, np.linalg.inv(T), points_ref)
            out.append(r * seen)
        return np.concatenate(out).ravel()

    x0, e0 = np.zeros(6), np.zeros(6 * len(shots))
    Jx = _jacobian(lambda x: residual(x, e0), x0)
    Je = _jacobian(lambda e: residual(x0, e), e0)
    return _at_targets(-np.linalg.lstsq(Jx, Je, rcond=None)[0], targets_ref, c)


def _roots(weights: list[float] | None, n: int) -> np.ndarray:
    """(n,) the square roots of the shots' weights (the residuals' scale): 1 when None."""
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    if w.shape != (n,) or not np.all(w > 0.0):
        raise ValueError(f"one positive weight per shot expected, got {weights!r}")
    return np.sqrt(w)


def shot_weights(T_ref_ct: np.ndarray, T_ref_carm: list[np.ndarray]) -> list[float]:
    """Each shot's weight in the registration's match, by its kind at the pose ``T_ref_ct``
    (:func:`navigation.imaging.fluoro_similarity.oblique_views`): 1 for an AP or a lateral,
    ``TOL.fluoro_oblique_weight`` for an oblique (its similarity's optimum is flatter: it
    pulls the joint optimum less than its bone's reprojection would)."""
    from navigation.imaging.fluoro_similarity import beams_in_ct, oblique_views

    oblique = oblique_views(beams_in_ct(T_ref_ct, T_ref_carm), TOL.fluoro_oblique_deg)
    return [TOL.fluoro_oblique_weight if o else 1.0 for o in oblique]


def _at_targets(dx: np.ndarray, targets_ref: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(3N, P): the targets' moves per error from the optimum's move per error ``dx`` (6, P:
    translation mm, rotation vector rad about ``c``): ``dX = dt + dw x (X - c)``."""
    rows = [dx[:3] + np.cross(dx[3:].T, a).T for a in targets_ref - c]
    return np.vstack(rows)


def image_sensitivity(
    K: list[np.ndarray],
    T_ref_carm: list[np.ndarray],
    points_ref: np.ndarray,
    targets_ref: np.ndarray,
    weights: list[float] | None = None,
) -> np.ndarray:
    """The first-order map from each shot's image-match error to the targets' registration
    error: the registration's own error, the tracker's apart.

    Each shot's match of its image is taken as off by a shift ``s_k`` (2,) of its image, the
    bone's place as that shot's similarity sees it, stated in mm at the targets' centre (its
    pixels there: ``s_k f / z``, ``f`` the focal length in pixels, ``z`` the centre's depth
    from the source) along the detector's u and v, independently for each shot: what the
    DRR's difference from the real projector (scatter, beam hardening, blur, the CT's own
    noise) and the optimiser's stop leave in each view. The registration's least-squares
    reprojection match (:func:`target_sensitivity`) then moves by
    ``dx = (J_x^T J_x)^-1 J_x^T J_s s``.

    Parameters
    ----------
    K, T_ref_carm : each shot's intrinsics (3, 3) and C-arm pose (4, 4), ref <- C-arm.
    points_ref : (M, 3) the bone the registration compares, ref mm.
    targets_ref : (N, 3) where the error matters, ref mm.
    weights : each shot's weight in the match (None: 1 each; :func:`shot_weights`).

    Returns
    -------
    (3N, 2S) ndarray: the targets' moves (ref mm) per mm of each shot's image shift at the
    targets' centre (shot after shot: u then v).
    """
    c = targets_ref.mean(axis=0)
    roots = _roots(weights, len(K))
    views = [(Kk, np.linalg.inv(T)) for Kk, T in zip(K, T_ref_carm, strict=True)]

    def residual(x: np.ndarray) -> np.ndarray:
        moved = transform_points(_rigid(x[3:], x[:3], c), points_ref)
        return np.concatenate(
            [
                r * (_pixels(Kk, T, moved) - _pixels(Kk, T, points_ref))
                for (Kk, T), r in zip(views, roots, strict=True)
            ]
        ).ravel()

    Jx = _jacobian(residual, np.zeros(6))
    m, S = len(points_ref), len(views)
    Js = np.zeros((2 * m * S, 2 * S))
    for k, (Kk, T) in enumerate(views):
        per_mm = Kk[0, 0] / float(T[2, :3] @ c + T[2, 3])  # pixels per mm at the centre
        for axis in range(2):  # the shot's pixels (u, v) of its points, interleaved
            Js[2 * m * k + axis : 2 * m * (k + 1) : 2, 2 * k + axis] = roots[k] * per_mm
    return _at_targets(np.linalg.lstsq(Jx, Js, rcond=None)[0], targets_ref, c)


def _jacobian(f, x0: np.ndarray) -> np.ndarray:
    """Central differences of ``f`` at ``x0`` (its rows by ``x0``'s entries)."""
    cols = []
    for j in range(len(x0)):
        d = np.zeros_like(x0)
        d[j] = STEP
        cols.append((f(x0 + d) - f(x0 - d)) / (2.0 * STEP))
    return np.stack(cols, axis=1)


def predicted_tre_mm(
    sensitivity: np.ndarray,
    budget: TrackerBudget,
    quantile: float = TOL.fluoro_predicted_tre_quantile,
    seed: int = 0,
    image: np.ndarray | None = None,
    image_sigma_mm: float = TOL.fluoro_image_sigma_mm,
) -> float:
    """The ``quantile`` of the largest target error (mm) over :data:`DRAWS` seeded draws of
    the shots' marker errors (``budget``, per axis, independent) through ``sensitivity``
    (:func:`target_sensitivity`, (3N, 6S)), plus, with ``image`` (:func:`image_sensitivity`,
    (3N, 2S)), each shot's image-match error (``image_sigma_mm`` per axis at the targets'
    centre, independent; drawn after the marker errors, so ``image_sigma_mm`` 0 gives the
    tracker's figure alone)."""
    n_targets, n_params = sensitivity.shape[0] // 3, sensitivity.shape[1]
    sigma = np.tile(
        np.r_[np.full(3, budget.sigma_mm), np.full(3, np.radians(budget.sigma_deg))],
        n_params // 6,
    )
    rng = np.random.default_rng(seed)
    moves = (rng.normal(size=(DRAWS, n_params)) * sigma) @ sensitivity.T
    if image is not None:
        moves = moves + (rng.normal(size=(DRAWS, image.shape[1])) * image_sigma_mm) @ image.T
    moves = moves.reshape(DRAWS, n_targets, 3)
    return float(np.quantile(np.linalg.norm(moves, axis=2).max(axis=1), quantile))


def shots_predicted_tre_mm(
    T_ref_ct: np.ndarray,
    hu: np.ndarray,
    affine: np.ndarray,
    shots: list,
    targets_ct: np.ndarray,
    pad_mm: float,
    budget: TrackerBudget,
) -> float:
    """The predicted TRE (mm, :func:`predicted_tre_mm`) of a registration ``T_ref_ct`` (4, 4)
    on ``shots`` (``FluoroShot``: each ``P``'s intrinsics and C-arm pose; the marker taken on
    the detector, on the principal ray at the SID: the design's place, its lever arm to the
    patient), the bone of the CT (``hu``, ``affine``) within ``pad_mm`` of the targets
    compared, the error measured at ``targets_ct`` (N, 3)."""
    points = transform_points(T_ref_ct, bone_points_ct(hu, affine, targets_ct, pad_mm))
    K, T = [s.carm.intrinsics() for s in shots], [s.T_ref_carm() for s in shots]
    targets_ref = transform_points(T_ref_ct, targets_ct)
    markers = [np.array([0.0, 0.0, s.carm.sid_mm]) for s in shots]
    w = shot_weights(T_ref_ct, T)
    A = target_sensitivity(K, T, markers, points, targets_ref, w)
    return predicted_tre_mm(A, budget, image=image_sensitivity(K, T, points, targets_ref, w))


def predicted_tre_refusal(
    value_mm: float, budget: TrackerBudget, bound: float = TOL.max_tre_mm, shots: int = 2
) -> str | None:
    """The one-line reason a registration whose predicted TRE ``value_mm`` (mm, the
    ``TOL.fluoro_predicted_tre_quantile`` value) exceeds ``bound`` (mm; default
    ``TOL.max_tre_mm``, as paired points) is refused; None when within it. The remedy names the
    next shot to add to the ``shots`` given (a third: an oblique between the AP and the
    lateral, 1.01 mm at 95 % under the default budget and the images' error; a fourth: its
    mirror, 0.89 mm: ``python -m benchmarks.fluoro_error_split predict 0.3:0.14``)."""
    if value_mm <= bound:
        return None
    q = 100.0 * TOL.fluoro_predicted_tre_quantile
    nth = {2: "second", 3: "third", 4: "fourth"}.get(shots + 1, f"{shots + 1}th")
    view = {3: ", oblique:45", 4: ", oblique:-45"}.get(shots + 1, "")
    return (
        f"2D/3D registration: the tracked C-arm's error budget ({budget.describe()}), with "
        f"the images' own match error ({TOL.fluoro_image_sigma_mm:g} mm a shot), predicts "
        f"{value_mm:.2f} mm at the targets ({q:g} % value) for these {shots} shots, over the "
        f"limit {bound:g} mm (--max-tre-mm), an error the images cannot see: add a {nth} shot "
        f"from another angle{view} (the shots' errors average), or state a better tracker's "
        "error"
    )


def check_independent_shots(P_ref: list[np.ndarray], names: list[str]) -> None:
    """Refuse a shot given twice (its ``P`` (3, 4) equal to another's up to scale, to 1e-9):
    the same exposure, or a copy of it. Its C-arm's tracking error is one draw, which the
    prediction (:func:`predicted_tre_mm`: independent errors per shot) would count as two and
    average away; two real exposures never share ``P`` (the tracker's own noise differs)."""
    unit = [np.asarray(P, float) / np.linalg.norm(P) for P in P_ref]
    unit = [u * np.sign(u[2, 3] if u[2, 3] else 1.0) for u in unit]
    for i, a in enumerate(unit):
        for j in range(i):
            if np.allclose(a, unit[j], rtol=0.0, atol=1e-9):
                raise InputError(
                    names[i],
                    "P",
                    "a shot of its own exposure (each tracked once)",
                    f"the same P as {names[j]} (a shot given twice?)",
                )
