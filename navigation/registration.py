"""Paired-point registration of image space (``ct``) to patient space (``ref``), with the
accuracy a surgeon needs to see before trusting it.

- The fit: reflection-safe least squares (:mod:`navigation.rigid`); FRE and per-fiducial
  residuals. FRE does not measure accuracy (Fitzpatrick, West & Maurer 1998).
- Leave-one-out: each fiducial's error when the others alone register; a fiducial whose
  leave-one-out error is far beyond what the localisation error explains is flagged.
- Predicted TRE at every target (Fitzpatrick, West & Maurer 1998, DESIGN section 8):
  ``<TRE^2(r)> = <FLE^2>/N (1 + 1/3 sum_k d_k^2 / f_k^2)``, with ``d_k`` the target's distance
  from principal axis k of the fiducials and ``f_k`` the RMS distance of the fiducials from it.
- Refusal: fewer than 3 fiducials, duplicate or nearly collinear fiducials, unmatched names, a
  mirrored point set, or a predicted TRE beyond the threshold.
- Optional surface refinement with open3d's point-to-plane ICP from tracked surface points.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navigation.rigid import rigid_fit
from robot.errors import InputError, SpineNavError
from robot.files import write_json

FORMAT = "registration/1"
COLLINEARITY_RATIO = 0.05
DUPLICATE_MM = 0.5
OUTLIER_FACTOR = 3.0


class RegistrationError(SpineNavError):
    """A registration that must not be used."""


def fle_to_fre_expected(fle_mm: float, n: int) -> float:
    """Expected RMS FRE for a localisation error (``<FRE^2> = (1 - 2/N) <FLE^2>``)."""
    return float(fle_mm * np.sqrt(max(1.0 - 2.0 / n, 0.0)))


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
    targets : dict of str to float
        Predicted TRE (mm) per target name.
    fle_mm : float
    warnings : list of str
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

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "T_moving_fixed": self.T_moving_fixed.tolist(),
            "fre_mm": self.fre_mm,
            "fle_mm": self.fle_mm,
            "fiducials": [
                {
                    "name": n,
                    "residual_mm": float(r),
                    "leave_one_out_mm": float(e),
                    "outlier": n in self.outliers,
                }
                for n, r, e in zip(self.names, self.residuals_mm, self.loo_errors_mm, strict=True)
            ],
            "targets": [{"name": n, "predicted_tre_mm": t} for n, t in self.targets.items()],
            "warnings": self.warnings,
        }


def _check_points(points: np.ndarray, source: str) -> None:
    if len(points) < 3:
        raise InputError(source, "points", "at least 3 fiducials", str(len(points)))
    if not np.all(np.isfinite(points)):
        raise InputError(source, "points", "finite coordinates", "NaN or inf")
    d = np.linalg.norm(points[:, None] - points[None], axis=2) + np.eye(len(points)) * 1e9
    i, j = np.unravel_index(np.argmin(d), d.shape)
    if d[i, j] < DUPLICATE_MM:
        raise InputError(
            source,
            "points",
            f"distinct fiducials (> {DUPLICATE_MM} mm apart)",
            f"points {min(i, j) + 1} and {max(i, j) + 1} {d[i, j]:.3g} mm apart",
        )
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if s[1] < COLLINEARITY_RATIO * s[0]:
        raise InputError(
            source,
            "points",
            "fiducials spread in two directions at least",
            f"nearly collinear (spread ratio {s[1] / s[0]:.3f})",
        )


def register(
    fixed: dict[str, np.ndarray],
    moving: dict[str, np.ndarray],
    fle_mm: float,
    targets: dict[str, np.ndarray] | None = None,
    max_tre_mm: float = 2.0,
    source: tuple[str, str] = ("fixed", "moving"),
) -> Registration:
    """Register named fiducials: fixed (ct) to moving (ref).

    Raises
    ------
    InputError
        Unmatched names, fewer than 3 common fiducials, duplicates, collinear points.
    RegistrationError
        A mirrored point set or a predicted TRE beyond ``max_tre_mm``.
    """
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
    fit = rigid_fit(a, b)
    if fit.reflection_better:
        raise RegistrationError(
            f"the point sets are mirror images of each other (FRE {fit.rms_mm:.2f} mm without "
            "reflection): check left/right or the coordinate system (LPS vs RAS)"
        )
    n = len(names)
    loo = np.zeros(n)
    if n >= 4:
        for k in range(n):
            keep = np.arange(n) != k
            T = rigid_fit(a[keep], b[keep]).T
            loo[k] = np.linalg.norm(T[:3, :3] @ a[k] + T[:3, 3] - b[k])
    expected = predicted_tre(a, a, fle_mm) + fle_mm  # leave-one-out error of a good fiducial
    outliers = [names[k] for k in range(n) if n >= 4 and loo[k] > OUTLIER_FACTOR * expected[k]]
    warnings = []
    if outliers:
        warnings.append(
            f"fiducial(s) {', '.join(outliers)} disagree with the others "
            "(leave-one-out error beyond 3x the expected): re-localise them"
        )
    if fit.rms_mm > 3.0 * fle_to_fre_expected(fle_mm, n) + 0.5:
        warnings.append(f"FRE {fit.rms_mm:.2f} mm is large for a localisation error of {fle_mm} mm")
    tre = {}
    for name, p in (targets or {}).items():
        tre[name] = float(predicted_tre(a, np.asarray(p, float)[None], fle_mm)[0])
    worst = max(tre.items(), key=lambda kv: kv[1], default=None)
    if worst is not None and worst[1] > max_tre_mm:
        raise RegistrationError(
            f"predicted TRE {worst[1]:.2f} mm at {worst[0]} exceeds {max_tre_mm} mm: add or "
            "spread fiducials around the targets"
        )
    return Registration(
        fit.T, fit.rms_mm, names, fit.residuals_mm, loo, outliers, tre, fle_mm, warnings
    )


def save_registration(reg: Registration, path: str | Path) -> Path:
    return write_json(path, reg.to_dict())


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
