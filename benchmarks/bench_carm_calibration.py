"""C-arm calibration benchmark (issue 35): simulated C-arms as built (source and detector off
their design against the marker), each calibrated from three shots of the bead phantom as
machined (its beads 0.05 mm RMS off their drawing); beside it, OpenCV's ``calibrateCamera`` on
the very bead centres (the peer: its own optimiser, no code shared). Then the error of ``P``
at the patient: the pedicles of a lumbar span about the isocentre in tracked AP and lateral
shots, reprojected (mm at the patient) and triangulated from the two views (mm), for the
C-arm's design, its calibration with exact tracking, and its calibration through the
tracker (each pose re-fitted from its markers as seen, 10 frames averaged)."""

from __future__ import annotations

import time

import numpy as np

from benchmarks.common import print_table

UNITS = 10  # C-arms, seeds 3500-3509 (nothing was tuned on them)
SHOTS = 3


def opencv_calibration(found: list[np.ndarray], X: np.ndarray, K0: np.ndarray, n: int) -> tuple:
    """OpenCV's calibrateCamera on the bead centres ``found`` (per shot (B, 2) px) of the beads
    ``X`` (B, 3) mm in the marker, from the design's ``K0``, an ``n`` x ``n`` detector, no
    distortion: ``(rms px, K, rvecs, tvecs)``. The check that shares no code with
    ``navigation.imaging.carm_calibration`` (the tests use it too)."""
    import cv2

    flags = (
        cv2.CALIB_USE_INTRINSIC_GUESS
        | cv2.CALIB_FIX_ASPECT_RATIO
        | cv2.CALIB_ZERO_TANGENT_DIST
        | cv2.CALIB_FIX_K1
        | cv2.CALIB_FIX_K2
        | cv2.CALIB_FIX_K3
    )
    rms, K, _, rvecs, tvecs = cv2.calibrateCamera(
        [X.astype(np.float32)] * len(found),
        [f.astype(np.float32) for f in found],
        (n, n),
        K0.copy(),
        np.zeros(5),
        flags=flags,
    )
    return rms, K, rvecs, tvecs


def _opencv(found: list[np.ndarray], X: np.ndarray, K0: np.ndarray, n: int) -> tuple:
    """OpenCV's calibration on the bead centres: (rms px, K, source (3,) in the marker,
    seconds)."""
    import cv2

    t0 = time.perf_counter()
    rms, K, rvecs, tvecs = opencv_calibration(found, X, K0, n)
    seconds = time.perf_counter() - t0
    R = cv2.Rodrigues(rvecs[0])[0]
    return rms, K, -R.T @ tvecs[0].ravel(), seconds


def _pedicles() -> np.ndarray:
    """Pedicle-like points of a lumbar span about the isocentre (ct = ref here, mm): both
    sides (+/-20 mm) of five levels 35 mm apart, at two depths."""
    return np.array(
        [[x, y, z] for x in (-20.0, 20.0) for y in (0.0, 25.0) for z in np.arange(-70, 71, 35)]
    )


def _at_patient(P_list, P_true_list, points, carm) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection error (mm at the patient: px x pixel x SOD / SID) over both shots, and the
    triangulation error (mm) of the points from the two recorded P against the truth."""
    import cv2

    from navigation.imaging.carm import project

    scale = carm.pixel_mm * 600.0 / carm.sid_mm
    reproj = np.concatenate(
        [
            np.linalg.norm(project(P, points) - project(Pt, points), axis=1) * scale
            for P, Pt in zip(P_list, P_true_list, strict=True)
        ]
    )
    uv = [project(Pt, points).T.astype(np.float64) for Pt in P_true_list]
    X = cv2.triangulatePoints(P_list[0], P_list[1], uv[0], uv[1])
    X = (X[:3] / X[3]).T
    return reproj, np.linalg.norm(X - points, axis=1)


def _calibrate_unit(rng, phantom, design, K0, rec: dict):
    """One as-built C-arm unit calibrated from ``SHOTS`` shots of an as-machined bead phantom,
    beside OpenCV's calibration of the same bead centres; the figures appended to ``rec``."""
    from navigation.imaging.carm_calibration import CalibrationShot, _find, calibrate_carm
    from phantoms.carm_phantom import as_built_carm, as_machined, phantom_shot
    from robot.transforms import invert_transform

    unit, made = as_built_carm(rng), as_machined(phantom, rng)
    shots = [
        CalibrationShot(phantom_shot(unit, made, rng), design.P_marker(), unit.pixel_mm, "s")
        for _ in range(SHOTS)
    ]
    t0 = time.perf_counter()
    cal = calibrate_carm(shots, phantom)
    rec["t"].append(time.perf_counter() - t0)
    found = [_find(s, phantom)[0] for s in shots]
    cv_rms, K, cv_source, cv_s = _opencv(found, phantom.centres_marker, K0, unit.pixels)
    true_source = invert_transform(unit.T_carm_marker)[:3, 3]
    rec["rms"].append(cal.rms_px)
    rec["cv_rms"].append(cv_rms)
    rec["cv_t"].append(cv_s)
    rec["sid"].append(abs(cal.sid_mm - unit.sid_mm))
    rec["pp"].append(float(np.linalg.norm(cal.principal_px - unit.principal_px)))
    rec["src"].append(float(np.linalg.norm(cal.source_marker() - true_source)))
    rec["cv_f"].append(abs(K[0, 0] / cal.focal_px - 1.0))
    rec["cv_pp"].append(float(np.linalg.norm(K[:2, 2] - cal.principal_px)))
    rec["cv_src"].append(float(np.linalg.norm(cv_source - cal.source_marker())))
    return unit, cal


def _unit_at_patient(unit_seed, rng, unit, cal, design, points, errors: dict) -> None:
    """An AP and a lateral of the unit, recorded from the design, from its calibration with the
    exact marker pose and with the tracked one: each one's error at the pedicles, appended."""
    from navigation.imaging.carm import CArm, shot_at
    from phantoms.carm_phantom import TrackedCArm, tracked_projections
    from phantoms.error_sources import ErrorSources, TrackerErrorModel
    from phantoms.surgical_scene import tracker_over_patient
    from robot.transforms import invert_transform

    tracker = TrackerErrorModel.sample(np.random.default_rng(unit_seed + 1), ErrorSources())
    room = TrackedCArm(unit, cal, tracker, tracker_over_patient())  # ref = ct here
    true_carm = CArm(sid_mm=unit.sid_mm)
    recorded: dict[str, list] = {k: [] for k in errors}
    truth = []
    for view in ("ap", "lateral"):
        T_ref_carm = shot_at(true_carm, view, np.zeros(3)).T_ct_carm
        T_marker_ref = invert_transform(unit.T_carm_marker) @ invert_transform(T_ref_carm)
        P_tracked, P_true = tracked_projections(room, T_ref_carm, rng)
        truth.append(P_true)
        recorded["design"].append(design.P_marker() @ T_marker_ref)
        recorded["exact"].append(cal.P_marker() @ T_marker_ref)
        recorded["tracked"].append(P_tracked)
    for name, Ps in recorded.items():
        reproj, tri = _at_patient(Ps, truth, points, true_carm)
        errors[name][0].append(reproj)
        errors[name][1].append(tri)


def run() -> dict[str, float]:
    from navigation.imaging.carm_calibration import decompose
    from phantoms.carm_phantom import bead_phantom, nominal_carm

    phantom, design = bead_phantom(), nominal_carm()
    K0, _ = decompose(design.P_marker())
    points = _pedicles()
    rec: dict[str, list] = {k: [] for k in ("rms", "cv_rms", "sid", "pp", "src", "t", "cv_t")}
    rec |= {k: [] for k in ("cv_f", "cv_pp", "cv_src")}
    errors: dict[str, tuple[list, list]] = {k: ([], []) for k in ("design", "exact", "tracked")}
    for unit_seed in range(3500, 3500 + UNITS):
        rng = np.random.default_rng(unit_seed)
        unit, cal = _calibrate_unit(rng, phantom, design, K0, rec)
        _unit_at_patient(unit_seed, rng, unit, cal, design, points, errors)
    return _report(rec, errors)


def _report(rec: dict, errors: dict) -> dict[str, float]:
    def stats(values) -> str:
        v = np.asarray(values, float)
        return f"median {np.median(v):.3f}, max {v.max():.3f}"

    rows = [
        ("reprojection RMS (px)", stats(rec["rms"]), f"OpenCV {stats(rec['cv_rms'])}", "<= 0.5"),
        ("SID error (mm)", stats(rec["sid"]), "", ""),
        ("principal point error (px)", stats(rec["pp"]), "", ""),
        ("source error in the marker (mm)", stats(rec["src"]), "", ""),
        (
            "OpenCV against ours: focal (relative), principal point (px), source (mm)",
            f"{np.max(rec['cv_f']):.1e}, {np.max(rec['cv_pp']):.2f}, {np.max(rec['cv_src']):.2f}",
            "largest over the units",
            "agree",
        ),
        (
            f"calibration time, {SHOTS} shots (s)",
            f"{np.median(rec['t']):.2f}",
            f"OpenCV's fit alone {np.median(rec['cv_t']):.3f} s",
            "",
        ),
    ]
    out = {"rms_px": float(np.median(rec["rms"])), "rms_max_px": float(np.max(rec["rms"]))}
    for name, label in (
        ("design", "the design's P (uncalibrated)"),
        ("exact", "calibrated, poses exact"),
        ("tracked", "calibrated, through the tracker"),
    ):
        reproj, tri = (np.concatenate(x) for x in errors[name])
        rows.append(
            (
                f"P at the pedicles, {label} (mm)",
                f"reprojected median {np.median(reproj):.3f}, p95 {np.percentile(reproj, 95):.3f}",
                f"triangulated median {np.median(tri):.3f}, max {tri.max():.3f}",
                "",
            )
        )
        out[f"{name}_reproj_p95_mm"] = float(np.percentile(reproj, 95))
        out[f"{name}_tri_median_mm"] = float(np.median(tri))
    print_table(
        f"C-arm calibration ({UNITS} simulated units, {SHOTS} shots of 145 beads each)", rows
    )
    return out


if __name__ == "__main__":
    run()
