"""A tracked C-arm's calibration (issue 35): its intrinsics and where its source and detector
sit in the frame of the marker array fixed to it, from shots of a bead phantom.

The phantom (``carm-phantom/1``) holds radio-opaque beads in two planes at known positions in
the C-arm marker's frame (it is mounted on the detector housing beside the marker). In each
shot the beads are found (scikit-image: a white top-hat takes out the plates' background, the
beads' regions are labelled and their attenuation-weighted centroids taken), identified with
the beads they show (the shot's nominal ``P``, from the C-arm's design, predicts where each
falls; an optimal assignment, refined through a DLT until it no longer changes), then the
projection is estimated by the normalised DLT (Hartley and Zisserman 2004, alg. 7.1), taken
apart into ``K [R | t]`` (an RQ decomposition) and refined by Levenberg-Marquardt (scipy's
``least_squares``) over every shot's bead centres at once: one focal length (square pixels,
no skew), the principal point, and ``T_carm_marker`` (six parameters).

The C-arm frame is :mod:`navigation.imaging.carm`'s: origin at the source, z along the principal ray
toward the detector, x along the image's u, y along v. Projections fix only the focal length
in pixels ``f = SID / pixel``: the pixel size is the detector's (its specification, in each
shot's ``pixel_mm``), the SID follows from it.

A shot's ``P`` in the patient reference frame then comes from the calibration and the tracked
poses of the C-arm marker and the reference at the moment of the shot
(:func:`tracked_projection`): the tracker's error enters ``P`` as it would.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares, linear_sum_assignment
from scipy.spatial.transform import Rotation

from common.errors import InputError
from navigation.imaging.carm import decompose, project
from navigation.tolerances import TOL
from robot.transforms import invert_transform, make_transform


@dataclass(frozen=True)
class BeadPhantom:
    """Beads (N, 3) in the C-arm marker's frame (mm), their diameters (N,) and names."""

    centres_marker: np.ndarray
    diameters_mm: np.ndarray
    names: tuple[str, ...]


@dataclass(frozen=True)
class CalibrationShot:
    """A shot of the phantom as calibration reads it: line integrals (h, w), the C-arm's
    nominal ``P`` (3, 4) from the marker's frame to pixels (its design; used only to identify
    the beads), the detector's pixel size (mm) and the shot's name (for messages)."""

    line_integrals: np.ndarray
    P_nominal: np.ndarray
    pixel_mm: float
    name: str


@dataclass(frozen=True)
class CArmCalibration:
    """The calibrated C-arm: focal length (px), principal point (2,) px, the detector's pixel
    (mm) and size (px a side), ``T_carm_marker`` (4, 4: marker to the C-arm frame), and the
    fit's reprojection RMS and largest residual (px) over ``beads`` beads in ``shots`` shots."""

    focal_px: float
    principal_px: np.ndarray
    pixel_mm: float
    size_px: int
    T_carm_marker: np.ndarray
    rms_px: float
    max_px: float
    beads: int
    shots: int

    @property
    def sid_mm(self) -> float:
        """Source to detector along the principal ray (mm)."""
        return self.focal_px * self.pixel_mm

    def intrinsics(self) -> np.ndarray:
        """K (3, 3)."""
        u0, v0 = self.principal_px
        return np.array([[self.focal_px, 0.0, u0], [0.0, self.focal_px, v0], [0.0, 0.0, 1.0]])

    def P_marker(self) -> np.ndarray:
        """``P`` (3, 4) from the marker's frame to pixels."""
        return self.intrinsics() @ self.T_carm_marker[:3]

    def source_marker(self) -> np.ndarray:
        """The source (3,) in the marker's frame (mm)."""
        return invert_transform(self.T_carm_marker)[:3, 3]

    def detector_marker(self) -> np.ndarray:
        """The principal point on the detector (3,) in the marker's frame (mm)."""
        T = invert_transform(self.T_carm_marker)
        return T[:3, 3] + self.sid_mm * T[:3, 2]


def tracked_projection(
    cal: CArmCalibration, T_tracker_marker: np.ndarray, T_tracker_ref: np.ndarray
) -> np.ndarray:
    """``P`` (3, 4) from the patient reference to pixels, from the calibration and the
    tracked poses (4, 4) of the C-arm's marker and the reference at the moment of the shot:
    ``K T_carm_marker inv(T_tracker_marker) T_tracker_ref``."""
    return cal.P_marker() @ invert_transform(T_tracker_marker) @ T_tracker_ref


def detect_beads(
    line_integrals: np.ndarray, max_diameter_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Bead centres (M, 2) (u, v px) and equivalent diameters (M,) px in a shot's line
    integrals (h, w): bright blobs narrower than ``max_diameter_px``.

    The plates' smooth background is taken out by a white top-hat (a disc wider than the
    largest bead); the threshold is ten times the noise's robust spread (the median absolute
    deviation of the top-hat); each region's centre is its attenuation-weighted centroid,
    over the region grown by a pixel (a bead's edge counted whole)."""
    from skimage import measure, morphology

    radius = int(np.ceil(max_diameter_px))
    hat = morphology.white_tophat(line_integrals.astype(np.float64), morphology.disk(radius))
    noise = 1.4826 * float(np.median(np.abs(hat - np.median(hat))))
    level = max(10.0 * noise, 0.05 * float(hat.max()))
    labels = morphology.dilation(measure.label(hat > level), morphology.disk(1))
    centres, diameters = [], []
    for region in measure.regionprops(labels, intensity_image=hat):
        if region.area < 3 or region.equivalent_diameter_area > max_diameter_px + 2.0:
            continue
        r, c = region.centroid_weighted
        centres.append((c, r))
        diameters.append(region.equivalent_diameter_area)
    return np.array(centres, float).reshape(-1, 2), np.array(diameters, float)


def identify(
    detected: np.ndarray, predicted: np.ndarray, gate_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which detected blob (M, 2) shows which bead (predicted at (N, 2) px): an optimal
    one-to-one assignment by distance, pairs further apart than ``gate_px`` dropped. Returns
    the bead indices and the blob indices matched."""
    if len(detected) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    cost = np.linalg.norm(predicted[:, None, :] - detected[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(np.minimum(cost, 10.0 * gate_px))
    keep = cost[rows, cols] < gate_px
    return rows[keep], cols[keep]


def dlt(points: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The projection ``P`` (3, 4) taking points (N >= 6, 3) to pixels (N, 2), by the
    normalised direct linear transform (Hartley and Zisserman, alg. 7.1)."""

    def normaliser(x: np.ndarray) -> np.ndarray:
        c = x.mean(axis=0)
        s = np.sqrt(x.shape[1]) / np.mean(np.linalg.norm(x - c, axis=1))
        T = np.eye(x.shape[1] + 1)
        T[:-1, :-1] *= s
        T[:-1, -1] = -s * c
        return T

    T3, T2 = normaliser(points), normaliser(uv)
    X = np.c_[points, np.ones(len(points))] @ T3.T
    x = np.c_[uv, np.ones(len(uv))] @ T2.T
    rows = []
    for Xi, (u, v, _) in zip(X, x, strict=True):
        rows.append(np.r_[np.zeros(4), -Xi, v * Xi])
        rows.append(np.r_[Xi, np.zeros(4), -u * Xi])
    P = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 4)
    return np.linalg.inv(T2) @ P @ T3


def _params(f: float, pp: np.ndarray, T: np.ndarray) -> np.ndarray:
    return np.r_[f, pp, Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]]


def _unpack(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    return x[0], x[1:3], make_transform(Rotation.from_rotvec(x[3:6]).as_matrix(), x[6:9])


def _project(x: np.ndarray, points: np.ndarray) -> np.ndarray:
    f, pp, T = _unpack(x)
    p = points @ T[:3, :3].T + T[:3, 3]
    return f * p[:, :2] / p[:, 2:3] + pp


def _find(shot: CalibrationShot, phantom: BeadPhantom) -> tuple[np.ndarray, np.ndarray]:
    """Every bead's centre (N, 2) in a shot, and the blobs left over: identified from the
    nominal ``P``, then from the DLT of what was identified, until nothing changes."""
    P = shot.P_nominal
    depth = phantom.centres_marker @ P[2, :3] + P[2, 3]
    scale = np.linalg.norm(P[2, :3])  # depth in mm once P is scaled to a unit third row
    f_px = np.linalg.norm(P[0, :3]) / scale
    size_px = f_px * phantom.diameters_mm / (depth / scale)
    detected, _ = detect_beads(shot.line_integrals, float(size_px.max()) * 1.5)
    predicted = project(P, phantom.centres_marker)
    spacing = np.linalg.norm(predicted[:, None] - predicted[None], axis=2)
    np.fill_diagonal(spacing, np.inf)
    gate = 0.4 * float(spacing.min())
    if len(detected):  # first the shadows' centroid onto the beads' (the source's offset)
        predicted = predicted + detected.mean(axis=0) - predicted.mean(axis=0)
    seen = (np.zeros(0, int), np.zeros(0, int))
    for _ in range(10):
        beads, blobs = identify(detected, predicted, gate)
        if len(beads) < 6:
            break
        if len(beads) == len(seen[0]) and np.array_equal(beads, seen[0]):
            break
        seen = (beads, blobs)
        predicted = project(
            dlt(phantom.centres_marker[beads], detected[blobs]), phantom.centres_marker
        )
    beads, blobs = seen
    if len(beads) < len(phantom.names):
        missing = sorted(set(range(len(phantom.names))) - set(beads.tolist()))
        names = ", ".join(phantom.names[i] for i in missing[:5])
        raise InputError(
            shot.name,
            "beads",
            f"all {len(phantom.names)} of the phantom's beads in view",
            f"{len(missing)} not found ({names}{', ...' if len(missing) > 5 else ''})",
        )
    centres = np.empty((len(phantom.names), 2))
    centres[beads] = detected[blobs]
    return centres, np.delete(detected, blobs, axis=0)


def calibrate_carm(shots: list[CalibrationShot], phantom: BeadPhantom) -> CArmCalibration:
    """The C-arm's calibration from shots (same size and pixel) of the bead phantom.

    Raises
    ------
    InputError
        A shot in which not every bead is found (hidden, out of view, another phantom), shots
        of different detectors, or a fit that fails :func:`check_calibration`.
    """
    for s in shots:
        h, w = s.line_integrals.shape
        if h != w:
            raise InputError(s.name, "size_px", "a square detector's shot", f"{w} x {h}")
    sizes = {(s.line_integrals.shape, s.pixel_mm) for s in shots}
    if len(sizes) != 1:
        raise InputError("--shots", "size_px", "shots of one detector (one size, one pixel)")
    (_, w), pixel_mm = sizes.pop()
    found = [_find(s, phantom)[0] for s in shots]
    X = phantom.centres_marker
    K, T = decompose(dlt(np.vstack([X] * len(shots)), np.vstack(found)))
    x0 = _params(0.5 * (K[0, 0] + K[1, 1]), K[:2, 2], T)
    observed = np.vstack(found)

    def residuals(x: np.ndarray) -> np.ndarray:
        return (np.vstack([_project(x, X)] * len(shots)) - observed).ravel()

    fit = least_squares(residuals, x0, method="lm", x_scale="jac")
    f, pp, T = _unpack(fit.x)
    r = np.linalg.norm(fit.fun.reshape(-1, 2), axis=1)
    cal = CArmCalibration(
        float(f),
        pp,
        float(pixel_mm),
        int(w),
        T,
        float(np.sqrt(np.mean(r**2))),
        float(r.max()),
        len(X),
        len(shots),
    )
    check_calibration(cal, shots[0].P_nominal, "--shots")
    _check_each_bead(r, shots, phantom)
    return cal


def _check_each_bead(residual_px: np.ndarray, shots: list, phantom: BeadPhantom) -> None:
    """Refuse a fit in which one bead's shadow (``residual_px`` (shots x beads,), px) lies
    further than ``TOL.max_carm_bead_px`` from where the fit puts it: the blob taken for it is
    something else (the bead hidden, another blob in its place), which the RMS over every bead
    would hide (one bead 4 px off among 290 moves the RMS by 0.2 px)."""
    worst = int(np.argmax(residual_px))
    k, j = divmod(worst, len(phantom.names))
    if not residual_px[worst] <= TOL.max_carm_bead_px:
        raise InputError(
            shots[k].name,
            f"bead {phantom.names[j]}",
            f"its shadow within {TOL.max_carm_bead_px:g} px of where the fit puts it",
            f"{residual_px[worst]:.1f} px (a blob that is not the bead: hidden, or another in "
            "its place)",
        )


def check_calibration(cal: CArmCalibration, P_nominal: np.ndarray, source: str) -> None:
    """Refuse a calibration whose reprojection RMS exceeds ``TOL.max_carm_rms_px`` (beads
    mis-identified, a phantom that moved between shots, another phantom's file), whose
    principal point lies off the detector, or whose SID is further from the design's (the
    nominal ``P``'s) than ``TOL.max_carm_sid_change``."""
    if not cal.rms_px <= TOL.max_carm_rms_px:
        raise InputError(
            source,
            "beads",
            f"a reprojection RMS of at most {TOL.max_carm_rms_px:g} px",
            f"{cal.rms_px:.2f} px (largest {cal.max_px:.1f} px: the phantom moved, or another one)",
        )
    if np.any(cal.principal_px < 0) or np.any(cal.principal_px > cal.size_px - 1):
        raise InputError(
            source, "principal point", "a point on the detector", str(np.round(cal.principal_px))
        )
    K_nominal, _ = decompose(P_nominal)
    change = abs(cal.focal_px / K_nominal[0, 0] - 1.0)
    if not change <= TOL.max_carm_sid_change:
        raise InputError(
            source,
            "sid_mm",
            f"within {100 * TOL.max_carm_sid_change:g} % of the C-arm's design",
            f"{100 * change:.1f} % off ({cal.sid_mm:.0f} mm)",
        )
