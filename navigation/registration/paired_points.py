"""Paired-point registration of image space (``ct``) to patient space (``ref``), with the
accuracy a surgeon needs to see before trusting it.

- The fit: reflection-safe least squares (:mod:`navigation.registration.rigid`); FRE and
per-fiducial
  residuals. FRE does not measure accuracy (Fitzpatrick, West & Maurer 1998).
- Leave-one-out: each fiducial's error when the others alone register; a fiducial whose
  leave-one-out error is far beyond what the localisation error explains is flagged.
- Predicted TRE at every target (Fitzpatrick, West & Maurer 1998, docs/design.md section 8):
  ``<TRE^2(r)> = <FLE^2>/N (1 + 1/3 sum_k d_k^2 / f_k^2)``, with ``d_k`` the target's distance
  from principal axis k of the fiducials and ``f_k`` the RMS distance of the fiducials from it.
- Refusal (nothing is written; the message says what to re-do), in this order:
  1. fewer than 3 fiducials, duplicates, nearly collinear fiducials, unmatched names;
  2. **swapped names**: the inter-point distances of the two sets (which no rigid motion
     changes) disagree beyond 5 FLE + 0.2 mm and exchanging two names makes them agree: the
     pair is named;
  3. a mirrored point set (a reflection fits better than any rotation);
  4. **outliers**: a fiducial whose leave-one-out error exceeds its chi-square bound
     (p < 0.001, 3 degrees of freedom, scale from its predicted TRE and the FLE) is excluded
     and the fit redone, one at a time, when it also stands out from the others on their own
     scale (an F test of its error against the FLE the others show, which a misstated FLE
     does not change); refused when fewer than 4 would remain;
  5. **the FLE the data show** (:mod:`navigation.registration.fle`): the residuals' own FLE
  estimate and
     its chi-square range. Beyond ``TOL.max_fle_mm`` no pointer localises that badly: refused
     (fiducials moved or touched in the wrong places). A stated FLE below the range is named
     in a warning and the larger estimate is used for every bound and predicted TRE from here
     (a good set is not refused for a wrong number typed); a stated FLE above it is named and
     kept (the predictions stay on the safe side);
  6. **near-coplanar fiducials**: a set whose RMS distance from its best-fit plane is below
     twice the FRE bound cannot show a mirror (a mirrored set through that plane would still
     pass step 5), so it is refused: add fiducials off the plane;
  7. a predicted TRE beyond the threshold.
- Optional surface refinement with open3d's point-to-plane ICP from tracked surface points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.errors import InputError, SpineNavError
from common.geometry import closest_pair, line_likeness
from navigation.registration.fle import TOO_LARGE, TOO_SMALL, FleEstimate, estimate_fle, pool
from navigation.registration.rigid import RigidFit, rigid_fit
from navigation.tolerances import TOL

DEFAULT_FLE_MM = TOL.fle_mm


class RegistrationError(SpineNavError):
    """A registration that must not be used."""


def fre_bound(fle_mm: float, n: int, p: float = TOL.p_refuse) -> float:
    """The FRE that an isotropic FLE exceeds with probability ``p`` (N fiducials, mm):
    ``N FRE^2 / (FLE^2 / 3) ~ chi2(3N - 6)``."""
    from scipy.stats import chi2

    dof = max(3 * n - 6, 1)
    return float(np.sqrt(fle_mm**2 / 3.0 * chi2.ppf(1.0 - p, dof) / n))


def planarity_mm(points: np.ndarray) -> float:
    """RMS distance of points (N, 3) from their best-fit plane, mm."""
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return float(s[2] / np.sqrt(len(points))) if len(s) > 2 else 0.0


def find_swap(
    a: np.ndarray, b: np.ndarray, names: list[str], fle_mm: float
) -> tuple[str, str] | None:
    """Two names exchanged between the sets, from inter-point distances (no rigid motion
    changes them): the pair whose exchange makes the distances agree, or None."""
    tol = TOL.swap_fle_factor * fle_mm + 0.2
    da = np.linalg.norm(a[:, None] - a[None], axis=2)

    def bad(bb: np.ndarray) -> int:
        return int(np.sum(np.abs(da - np.linalg.norm(bb[:, None] - bb[None], axis=2)) > tol))

    if bad(b) == 0:
        return None
    best = None
    for i in range(len(b)):
        for j in range(i + 1, len(b)):
            swapped = b.copy()
            swapped[[i, j]] = swapped[[j, i]]
            if bad(swapped) == 0:
                best = (names[i], names[j])
    return best


def predicted_tre(fiducials: np.ndarray, targets: np.ndarray, fle_mm: float) -> np.ndarray:
    """RMS target registration error predicted at targets (M, 3), same frame as fiducials."""
    f = np.asarray(fiducials, dtype=float)
    c = f.mean(axis=0)
    _, _, Vt = np.linalg.svd(f - c)
    n = len(f)
    fc = (f - c) @ Vt.T  # coordinates along the principal axes
    tc = (np.atleast_2d(targets) - c) @ Vt.T
    total = np.zeros(len(tc))
    for k in range(3):
        others = [j for j in range(3) if j != k]
        f_k2 = np.mean(np.sum(fc[:, others] ** 2, axis=1))
        d_k2 = np.sum(tc[:, others] ** 2, axis=1)
        total += d_k2 / f_k2
    return np.sqrt(fle_mm**2 / n * (1.0 + total / 3.0))


@dataclass(frozen=True)
class Registration:
    """A checked registration.

    Attributes
    ----------
    T_moving_fixed : (4, 4) ndarray
        Maps fixed-frame points (ct) into the moving frame (ref).
    fre_mm : float
    names : list of str
    residuals_mm : (N,) ndarray
    loo_errors_mm : (N,) ndarray
        Leave-one-out error of each fiducial.
    outliers : list of str
        Fiducials excluded from the fit (leave-one-out beyond their bound).
    targets : dict of str to float
        Predicted TRE (mm) per target name.
    fle_mm : float
    warnings : list of str
    fre_bound_mm : float
        The FRE the stated FLE allows (p < 0.001).
    planarity_mm : float
        RMS distance of the fiducials used from their best-fit plane.
    fle_estimate : FleEstimate or None
        The FLE the residuals of the fiducials used show (pooled with the session's earlier
        registrations when given), and the stated one's verdict.
    fle_used_mm : float
        The FLE the bounds and the predicted TREs use: the stated one, or the estimate when
        the stated one is implausibly small.
    fle_own : FleEstimate or None
        This registration's residuals alone (what a later registration of the session pools).
    """

    T_moving_fixed: np.ndarray
    fre_mm: float
    names: list[str]
    residuals_mm: np.ndarray
    loo_errors_mm: np.ndarray
    outliers: list[str]
    targets: dict[str, float]
    fle_mm: float
    warnings: list[str] = field(default_factory=list)
    fre_bound_mm: float = float("nan")
    planarity_mm: float = float("nan")
    fle_estimate: FleEstimate | None = None
    fle_used_mm: float = float("nan")
    fle_own: FleEstimate | None = None


def _check_points(points: np.ndarray, source: str) -> None:
    if len(points) < 3:
        raise InputError(source, "points", "at least 3 fiducials", str(len(points)))
    if not np.all(np.isfinite(points)):
        raise InputError(source, "points", "finite coordinates", "NaN or inf")
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    if (
        d.max() < TOL.min_fiducial_span_mm
    ):  # no set of fiducials on a spine is this small: not in mm
        raise InputError(
            source,
            "points",
            f"fiducials in mm, spread over {TOL.min_fiducial_span_mm:.0f} mm at least",
            f"all within {d.max():.3g} (metres?)",
        )
    i, j, closest = closest_pair(points)
    if closest < TOL.duplicate_fiducial_mm:
        raise InputError(
            source,
            "points",
            f"distinct fiducials (> {TOL.duplicate_fiducial_mm} mm apart)",
            f"points {i + 1} and {j + 1} {closest:.3g} mm apart",
        )
    ratio = line_likeness(points)
    if ratio < TOL.collinearity_ratio:
        raise InputError(
            source,
            "points",
            "fiducials spread in two directions at least",
            f"nearly collinear (spread ratio {ratio:.3f})",
        )


def register(
    fixed: dict[str, np.ndarray],
    moving: dict[str, np.ndarray],
    fle_mm: float,
    targets: dict[str, np.ndarray] | None = None,
    max_tre_mm: float = TOL.max_tre_mm,
    source: tuple[str, str] = ("fixed", "moving"),
    session: list[FleEstimate] | None = None,
) -> Registration:
    """Register named fiducials: fixed (ct) to moving (ref).

    ``session``: the FLE estimates of earlier registrations of this session (the same pointer
    and images, the same stated FLE), pooled with this one's residuals for the verdict on the
    stated FLE and the FLE used (more freedoms: a smaller misstatement is seen); the refusal
    beyond ``TOL.max_fle_mm`` stays on this registration's own residuals.

    Raises
    ------
    InputError
        Unmatched names, fewer than 3 common fiducials, duplicates, collinear points.
    RegistrationError
        A mirrored point set or a predicted TRE beyond ``max_tre_mm``.
    """
    names, a, b = _paired(fixed, moving, fle_mm, source)
    fit, active, excluded, loo = _without_outliers(a, b, names, fle_mm)
    n = len(active)
    warnings = []
    if excluded:
        warnings.append(
            f"fiducial(s) {', '.join(excluded)} disagree with the others (leave-one-out beyond "
            f"the p < {TOL.p_refuse} bound) and were excluded: re-localise them"
        )
    own, estimate, used = _fle_verdict(fit, n, fle_mm, session, warnings)
    limit = fre_bound(used, n)
    flat = planarity_mm(a[active])
    if flat < TOL.coplanar_factor * limit:
        raise RegistrationError(
            f"the fiducials are nearly coplanar ({flat:.2f} mm RMS from their plane, need "
            f">= {TOL.coplanar_factor * limit:.2f} mm for FLE {used:.2f} mm): a mirrored set "
            "could not be told apart; add fiducials off the plane"
        )
    tre = _target_tres(a[active], targets or {}, used, max_tre_mm)
    T = fit.T
    residuals = np.linalg.norm(a @ T[:3, :3].T + T[:3, 3] - b, axis=1)
    return Registration(
        T,
        fit.rms_mm,
        names,
        residuals,
        loo,
        excluded,
        tre,
        fle_mm,
        warnings,
        fre_bound_mm=limit,
        planarity_mm=flat,
        fle_estimate=estimate,
        fle_used_mm=used,
        fle_own=own,
    )


def _paired(
    fixed: dict[str, np.ndarray],
    moving: dict[str, np.ndarray],
    fle_mm: float,
    source: tuple[str, str],
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The fiducials paired by name: names (sorted), fixed and moving points (N, 3) mm; refused
    when the FLE is not positive, names do not match, the points are degenerate or given twice,
    two look swapped, or the sets are mirror images."""
    if not (np.isfinite(fle_mm) and fle_mm > 0):
        raise InputError("--fle-mm", "fle_mm", "a positive localisation error", str(fle_mm))
    only_fixed = sorted(set(fixed) - set(moving))
    only_moving = sorted(set(moving) - set(fixed))
    if only_fixed or only_moving:
        raise InputError(
            f"{source[0]}, {source[1]}",
            "name",
            "the same fiducial names in both files",
            f"unmatched {', '.join(only_fixed + only_moving)}",
        )
    names = sorted(fixed)
    a = np.array([fixed[n] for n in names], dtype=float)
    b = np.array([moving[n] for n in names], dtype=float)
    _check_points(a, source[0])
    _check_points(b, source[1])
    if np.allclose(a, b, rtol=0.0, atol=1e-9):  # no tracked pointer reproduces the CT exactly
        raise InputError(
            source[1],
            "points",
            f"the fiducials measured in ref (not the {source[0]} coordinates again)",
            "the same coordinates as the fixed points: the same file given twice?",
        )
    swap = find_swap(a, b, names, fle_mm)
    if swap is not None:
        raise RegistrationError(
            f"fiducials {swap[0]} and {swap[1]} look swapped (their distances to the others "
            f"match when exchanged): check their names in {source[1]} and register again"
        )
    fit = rigid_fit(a, b)
    if fit.reflection_better:
        raise RegistrationError(
            f"the point sets are mirror images of each other (FRE {fit.rms_mm:.2f} mm without "
            "reflection): check left/right or the coordinate system (LPS vs RAS)"
        )
    return names, a, b


def _without_outliers(
    a: np.ndarray, b: np.ndarray, names: list[str], fle_mm: float
) -> tuple[RigidFit, list[int], list[str], np.ndarray]:
    """The fit with outliers excluded one at a time (a fiducial whose leave-one-out error is
    beyond its bound and stands out on the others' own scale): the fit, the indices kept, the
    names excluded, every fiducial's leave-one-out error (N,) mm."""
    active = list(range(len(names)))
    excluded: list[str] = []
    loo = np.zeros(len(names))
    while True:
        fit, loo_active, bound = _leave_one_out(a[active], b[active], fle_mm)
        loo[active] = loo_active
        if len(active) < TOL.min_fiducials:
            break
        ratio = loo_active / bound
        worst = int(np.argmax(ratio))
        if ratio[worst] <= 1.0:
            break
        # One fiducial out while it also stands out on the others' own scale: exclude it.
        # All out alike: the FLE is not as stated, which the FLE verdict names.
        rest = [i for k, i in enumerate(active) if k != worst]
        rest_fit = rigid_fit(a[rest], b[rest])
        rest_fle = estimate_fle(rest_fit.residuals_mm, fle_mm)
        if not _stands_out(a[rest], a[active[worst]], loo_active[worst], rest_fle):
            break
        name = names[active[worst]]
        if len(active) - 1 < TOL.min_fiducials:
            raise RegistrationError(
                f"fiducial {name} is an outlier (leave-one-out {loo_active[worst]:.2f} mm, "
                f"bound {bound[worst]:.2f} mm) and excluding it leaves {len(active) - 1} < "
                f"{TOL.min_fiducials}: re-localise it and register again"
            )
        excluded.append(name)
        del active[worst]
    return fit, active, excluded, loo


def _fle_verdict(
    fit: RigidFit, n: int, fle_mm: float, session: list[FleEstimate] | None, warnings: list[str]
) -> tuple[FleEstimate, FleEstimate, float]:
    """The FLE the residuals show (this registration's own, and pooled with the session's), and
    the FLE every bound uses; refused beyond ``TOL.max_fle_mm``; warnings appended."""
    own = estimate_fle(fit.residuals_mm, fle_mm)
    used = fle_mm
    if n >= 4 and own.fle_mm > TOL.max_fle_mm:
        raise RegistrationError(
            f"FRE {fit.rms_mm:.2f} mm over {n} fiducials: {own.sentence()}, beyond the "
            f"{TOL.max_fle_mm:g} mm any pointer on fiducials reaches: fiducials moved or were "
            "touched in the wrong places; re-localise them"
        )
    estimate = pool([own, *session], fle_mm) if session else own
    if n >= 4 and estimate.verdict == TOO_SMALL:
        used = estimate.fle_mm
        warnings.append(
            f"{estimate.sentence()}: every bound and predicted TRE uses {used:.2f} mm; state "
            "the FLE your pointer and images have (--fle-mm)"
        )
    elif n >= 4 and estimate.verdict == TOO_LARGE:
        warnings.append(
            f"{estimate.sentence()}: the predicted TREs keep the stated FLE (on the safe side)"
        )
    return own, estimate, used


def _target_tres(
    fixed_active: np.ndarray, targets: dict[str, np.ndarray], fle_mm: float, max_tre_mm: float
) -> dict[str, float]:
    """The predicted TRE (mm) at each target (ct, mm); refused beyond ``max_tre_mm``."""
    tre = {}
    for name, p in targets.items():
        tre[name] = float(predicted_tre(fixed_active, np.asarray(p, float)[None], fle_mm)[0])
    worst_t = max(tre.items(), key=lambda kv: kv[1], default=None)
    if worst_t is not None and worst_t[1] > max_tre_mm:
        raise RegistrationError(
            f"predicted TRE {worst_t[1]:.2f} mm at {worst_t[0]} exceeds {max_tre_mm} mm: add or "
            "spread fiducials around the targets"
        )
    return tre


def _stands_out(
    rest_fixed: np.ndarray, point: np.ndarray, loo_mm: float, rest_fle: FleEstimate
) -> bool:
    """Whether a fiducial's leave-one-out error stands out from the others on their own scale.

    Its squared error over ``(TRE_rest(point)^2 + FLE^2) / 3`` is chi-square with 3 freedoms,
    the others' residual sum over ``FLE^2 / 3`` chi-square with ``3(N-1) - 6``, independent
    (least squares: the fit and its residuals): their ratio is F-distributed whatever the FLE
    (``F = loo^2 dof / (3 g SSR)``, ``g = 1 + TRE_rest(point)^2 / FLE^2``); p < TOL.p_refuse.
    """
    from scipy.stats import f as f_dist

    g = 1.0 + predicted_tre(rest_fixed, point[None], 1.0)[0] ** 2
    if rest_fle.ssr_mm2 <= 0:
        return True
    ratio = loo_mm**2 * rest_fle.dof / (3.0 * g * rest_fle.ssr_mm2)
    return bool(ratio > f_dist.ppf(1.0 - TOL.p_refuse, 3, rest_fle.dof))


def _leave_one_out(a: np.ndarray, b: np.ndarray, fle_mm: float):
    """The fit of all points, each point's leave-one-out error and its p < TOL.p_refuse bound."""
    from scipy.stats import chi2

    fit = rigid_fit(a, b)
    n = len(a)
    loo = np.zeros(n)
    bound = np.full(n, np.inf)
    if n < 4:
        return fit, loo, bound
    q = chi2.ppf(1.0 - TOL.p_refuse, 3)
    for k in range(n):
        keep = np.arange(n) != k
        T = rigid_fit(a[keep], b[keep]).T
        loo[k] = np.linalg.norm(T[:3, :3] @ a[k] + T[:3, 3] - b[k])
        # Its expected square: the others' TRE there plus the point's own FLE; per axis a third.
        expected2 = predicted_tre(a[keep], a[k][None], fle_mm)[0] ** 2 + fle_mm**2
        bound[k] = np.sqrt(expected2 / 3.0 * q)
    return fit, loo, bound


def refine_with_surface(
    T_ref_ct: np.ndarray,
    surface_points_ref: np.ndarray,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    max_distance_mm: float = 3.0,
) -> tuple[np.ndarray, float]:
    """Refine ``T_ref_ct`` with open3d point-to-plane ICP of tracked surface points onto the mesh.

    Returns
    -------
    (4, 4) ndarray, float
        The refined transform and the ICP inlier RMSE (mm).
    """
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh_vertices), o3d.utility.Vector3iVector(mesh_faces)
    )
    mesh.compute_vertex_normals()
    target = mesh.sample_points_uniformly(number_of_points=30000, use_triangle_normal=True)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(surface_points_ref))
    # ICP aligns source (ref) onto target (ct): it estimates T_ct_ref.
    result = o3d.pipelines.registration.registration_icp(
        source,
        target,
        max_distance_mm,
        np.linalg.inv(T_ref_ct),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
    )
    return np.linalg.inv(result.transformation), float(result.inlier_rmse)


def icp_acceptance(
    rmse_mm: float,
    change_mm: float,
    fle_mm: float,
    max_change_mm: float = TOL.max_icp_change_mm,
) -> bool:
    """Whether a surface refinement may replace the paired-point registration: its fit must be
    as good as a pointer on bone can be (ICP inlier RMSE within ``TOL.icp_rmse_fle_factor`` FLE
    + ``TOL.icp_rmse_floor_mm``) and it may move the vertebra by less than ``max_change_mm`` (a
    larger move means ICP slid to another surface, not that the fiducials were that wrong:
    their predicted TRE is far smaller)."""
    rmse_limit = TOL.icp_rmse_fle_factor * fle_mm + TOL.icp_rmse_floor_mm
    return bool(rmse_mm < rmse_limit and change_mm < max_change_mm)
