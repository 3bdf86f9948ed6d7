"""Optical tracking from the two camera images: blobs -> 3D markers -> rigid bodies.

1. Blob detection (OpenCV): Otsu threshold, connected components, an intensity-weighted
   centroid for the sub-pixel centre; blobs that are not round (partly covered markers,
   streaks) are rejected, since their centroid is not the sphere's.
2. Undistortion (``cv2.undistortPoints``) and stereo matching on the epipolar constraint: the
   assignment (scipy's Hungarian method) that minimises the symmetric epipolar distance, pairs
   beyond the tolerance dropped.
3. Triangulation (``cv2.triangulatePoints``) in the tracker frame, with the reprojection error.
4. Identification of each rigid body by its distance signature (every inter-marker distance
   within tolerance), at least 3 markers; a body with two matches on different markers is
   ambiguous and is not tracked: it is never guessed.
5. Pose by the reflection-safe least-squares fit, with per-marker residuals.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from common.errors import InputError, SpineNavError
from navigation.registration.rigid import rigid_fit
from navigation.registration.stereo import StereoRig

MIN_AREA_PX = 6
MAX_AREA_PX = 20000
MIN_ROUNDNESS = 0.8
EPIPOLAR_TOLERANCE_PX = 2.0
DISTANCE_TOLERANCE_MM = 1.0


class TrackingError(SpineNavError):
    """A body the next step needs is not tracked in this frame (occluded, ambiguous): nothing
    may be commanded from it."""


def detect_blobs(image: np.ndarray, source: str = "image") -> np.ndarray:
    """Sub-pixel centres (N, 2) of round bright blobs in a grayscale image.

    Raises
    ------
    InputError
        Not a 2D image, or NaN pixels.
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise InputError(source, "pixels", "a non-empty 2D grayscale image", f"shape {img.shape}")
    if img.dtype.kind == "f":
        if not np.all(np.isfinite(img)):
            raise InputError(source, "pixels", "finite values", "NaN or inf pixels")
        img = np.clip(img, 0, 255).astype(np.uint8)
    img = img.astype(np.uint8)
    if int(img.max()) - int(img.min()) < 20:
        return np.zeros((0, 2))  # an empty (uniform) image holds no markers
    _, binary = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    background = float(np.median(img[::8, ::8]))  # subsampled: the full median costs 11 ms
    centres = []
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if not MIN_AREA_PX <= area <= MAX_AREA_PX:
            continue
        x0, y0 = max(x - 2, 0), max(y - 2, 0)
        patch = img[y0 : y + h + 2, x0 : x + w + 2].astype(float) - background
        mask = labels[y0 : y + h + 2, x0 : x + w + 2] == k
        mask = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        weight = np.where(mask, np.maximum(patch, 0.0), 0.0)
        total = weight.sum()
        if total <= 0:
            continue
        yy, xx = np.mgrid[0 : patch.shape[0], 0 : patch.shape[1]]
        cx, cy = (weight * xx).sum() / total, (weight * yy).sum() / total
        cov = np.cov(np.vstack([xx.ravel(), yy.ravel()]), aweights=weight.ravel())
        ev = np.linalg.eigvalsh(cov)
        if ev[0] <= 0 or np.sqrt(ev[0] / ev[1]) < MIN_ROUNDNESS:
            continue
        centres.append([x0 + cx, y0 + cy])
    return np.array(centres).reshape(-1, 2)


def match_stereo(
    rig: StereoRig,
    left_px: np.ndarray,
    right_px: np.ndarray,
    tolerance_px: float = EPIPOLAR_TOLERANCE_PX,
) -> list[tuple[int, int]]:
    """Pairs (i_left, j_right) of ideal pixels that satisfy the epipolar constraint."""
    if len(left_px) == 0 or len(right_px) == 0:
        return []
    F = rig.fundamental()
    xl = np.column_stack([left_px, np.ones(len(left_px))])
    xr = np.column_stack([right_px, np.ones(len(right_px))])
    lines_r = xl @ F.T  # epipolar lines in the right image, one per left point
    lines_l = xr @ F  # in the left image, one per right point
    d_r = np.abs(xr @ lines_r.T).T / np.linalg.norm(lines_r[:, :2], axis=1)[:, None]
    d_l = np.abs(xl @ lines_l.T) / np.linalg.norm(lines_l[:, :2], axis=1)[None, :]
    cost = 0.5 * (d_r + d_l)
    rows, cols = linear_sum_assignment(np.where(cost < tolerance_px, cost, 1e6))
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if cost[i, j] < tolerance_px]


def triangulate(
    rig: StereoRig, left_px: np.ndarray, right_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N, 3) in the tracker frame from matched ideal pixels, and the RMS
    reprojection error (px) of each."""
    if len(left_px) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    X = cv2.triangulatePoints(
        rig.left.projection(),
        rig.right.projection(),
        np.asarray(left_px, float).T,
        np.asarray(right_px, float).T,
    )
    pts = (X[:3] / X[3]).T
    errs = []
    for cam, px in ((rig.left, left_px), (rig.right, right_px)):
        h = np.column_stack([pts, np.ones(len(pts))]) @ cam.projection().T
        errs.append(np.linalg.norm(h[:, :2] / h[:, 2:] - px, axis=1))
    return pts, np.sqrt(0.5 * (errs[0] ** 2 + errs[1] ** 2))


@dataclass(frozen=True)
class TrackedBody:
    """A rigid body found in a frame.

    Attributes
    ----------
    T_tracker_body : (4, 4) ndarray
    markers : tuple of int
        Geometry markers seen (>= 3).
    residuals_mm : (K,) ndarray
        Per-marker fit residuals.
    rms_mm : float
    """

    T_tracker_body: np.ndarray
    markers: tuple[int, ...]
    residuals_mm: np.ndarray
    rms_mm: float


@dataclass
class FrameResult:
    """Everything one tracking frame found."""

    points_tracker: np.ndarray
    bodies: dict[str, TrackedBody] = field(default_factory=dict)
    not_tracked: dict[str, str] = field(default_factory=dict)
    blobs: tuple[int, int] = (0, 0)


def check_geometries(
    geometries: dict[str, np.ndarray], tolerance_mm: float = DISTANCE_TOLERANCE_MM
) -> None:
    """Refuse bodies that cannot be told apart (same distance signature)."""
    sigs = {}
    for name, g in geometries.items():
        g = np.asarray(g, float)
        if len(g) < 3:
            raise InputError(name, "markers_mm", "at least 3 markers", str(len(g)))
        sigs[name] = np.sort(
            [np.linalg.norm(g[i] - g[j]) for i, j in itertools.combinations(range(len(g)), 2)]
        )
    for a, b in itertools.combinations(sigs, 2):
        if sigs[a].shape == sigs[b].shape and np.all(np.abs(sigs[a] - sigs[b]) < tolerance_mm):
            raise InputError(
                f"{a}, {b}",
                "markers_mm",
                "bodies with different geometries",
                "the same distance signature (they cannot be told apart)",
            )


def _assignments(model: np.ndarray, D: np.ndarray, tol: float, markers: tuple[int, ...]):
    """Every assignment of the given model markers to distinct observed points whose pairwise
    distances all match."""
    dm = np.linalg.norm(model[:, None] - model[None], axis=2)
    n = D.shape[0]
    out = []

    def extend(chosen: list[int]) -> None:
        k = len(chosen)
        if k == len(markers):
            out.append(tuple(chosen))
            return
        for p in range(n):
            if p in chosen:
                continue
            if all(abs(D[p, chosen[i]] - dm[markers[k], markers[i]]) < tol for i in range(k)):
                extend([*chosen, p])

    extend([])
    return out


def identify(
    points: np.ndarray,
    geometries: dict[str, np.ndarray],
    tolerance_mm: float = DISTANCE_TOLERANCE_MM,
) -> tuple[dict[str, TrackedBody], dict[str, str]]:
    """Find each rigid body among triangulated points by its distance signature."""
    check_geometries(geometries, tolerance_mm)
    D = np.linalg.norm(points[:, None] - points[None], axis=2) if len(points) else np.zeros((0, 0))
    used: set[int] = set()
    bodies, missing = {}, {}
    for name, model in sorted(geometries.items(), key=lambda kv: -len(kv[1])):
        model = np.asarray(model, float)
        found = None
        for size in range(len(model), 2, -1):
            candidates = []
            for subset in itertools.combinations(range(len(model)), size):
                for a in _assignments(model, D, tolerance_mm, subset):
                    if used.intersection(a):
                        continue
                    fit = rigid_fit(model[list(subset)], points[list(a)])
                    candidates.append((fit.rms_mm, subset, a, fit))
            if candidates:
                candidates.sort(key=lambda c: c[0])
                distinct = {frozenset(c[2]) for c in candidates if c[0] < tolerance_mm}
                if len(distinct) > 1:
                    missing[name] = (
                        f"ambiguous: {len(distinct)} sets of {size} markers match its geometry"
                    )
                    found = "ambiguous"
                else:
                    found = candidates[0]
                break
        if found is None:
            missing[name] = "not tracked: fewer than 3 of its markers were seen"
        elif found != "ambiguous":
            _, subset, a, fit = found
            used.update(a)
            bodies[name] = TrackedBody(fit.T, tuple(subset), fit.residuals_mm, fit.rms_mm)
    return bodies, missing


def track_frame(
    rig: StereoRig, left: np.ndarray, right: np.ndarray, geometries: dict[str, np.ndarray]
) -> FrameResult:
    """One tracking frame: both images to tracked bodies (see the module docstring)."""
    bl = detect_blobs(left, "left image")
    br = detect_blobs(right, "right image")
    ul, ur = rig.left.undistort(bl), rig.right.undistort(br)
    pairs = match_stereo(rig, ul, ur)
    pts, _ = triangulate(rig, ul[[i for i, _ in pairs]], ur[[j for _, j in pairs]])
    if len(pts):
        pts = pts[(rig.left.depth(pts) > 0) & (rig.right.depth(pts) > 0)]
    bodies, missing = identify(pts, geometries)
    return FrameResult(pts, bodies, missing, (len(bl), len(br)))
