"""Simulated tool calibrations, done the way a user does them and through the tracker's error
model: the pointer pivoted in a divot, then slid down the guide tube.

The world's true tool transforms are used here only to simulate what the tracker sees; the
demo and the study then guide with the calibrated ``T_robot_marker_guide``, error included.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from common.geometry import perpendicular_basis
from navigation.registration.tool_calibration import (
    PivotCalibration,
    TubeCalibration,
    pivot_calibration,
    tube_calibration,
)
from phantoms.error_sources import ErrorSources, TrackerErrorModel
from phantoms.markers import REF_MARKERS_MM, ROBOT_MARKERS_MM
from robot.transforms import invert_transform, make_transform

# A passive pointer: four spheres in its marker frame, the tip 160 mm down the shaft (-y).
POINTER_MARKERS_MM = np.array(
    [[0.0, 0.0, 0.0], [-25.0, 35.0, 0.0], [20.0, 65.0, 0.0], [0.0, 100.0, 0.0]]
)
POINTER_TIP_MM = np.array([0.0, -160.0, 0.0])


def _pointer_pose(R: np.ndarray, tip_tracker: np.ndarray) -> np.ndarray:
    return make_transform(R, tip_tracker - R @ POINTER_TIP_MM)


def pivot_poses(
    tracker: TrackerErrorModel,
    rng: np.random.Generator,
    pivot_tracker: np.ndarray,
    sources: ErrorSources | None = None,
) -> np.ndarray:
    """The pointer's tracked poses ``T_tracker_pointer`` (N, 4, 4) as it is pivoted about a
    divot at ``pivot_tracker`` (within 30 deg of pointing its shaft away from the camera)."""
    s = sources or ErrorSources()
    shaft_down = Rotation.from_rotvec([np.pi / 2, 0.0, 0.0])  # marker -y toward the camera's +z
    poses = []
    for _ in range(s.tool_pivot_frames):
        tilt = Rotation.from_rotvec(np.append(rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.4, 0.4)))
        R = (tilt * shaft_down).as_matrix()
        poses.append(tracker.pose(_pointer_pose(R, pivot_tracker), POINTER_MARKERS_MM, rng, 1))
    return np.array(poses)


def simulate_pivot(
    tracker: TrackerErrorModel,
    rng: np.random.Generator,
    pivot_tracker: np.ndarray,
    sources: ErrorSources | None = None,
) -> PivotCalibration:
    """The pointer pivoted about a divot (:func:`pivot_poses`), then pivot-calibrated."""
    return pivot_calibration(pivot_poses(tracker, rng, pivot_tracker, sources), "simulated pivot")


def tube_poses(
    tracker: TrackerErrorModel,
    rng: np.random.Generator,
    T_tracker_robot_marker: np.ndarray,
    T_robot_marker_guide_true: np.ndarray,
    sources: ErrorSources | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The tracked poses of the pointer and of the robot marker array (each (N, 4, 4)) as the
    pointer is slid down the real tube to its tip, turned about its shaft."""
    s = sources or ErrorSources()
    T_tracker_guide = T_tracker_robot_marker @ T_robot_marker_guide_true
    axis = T_tracker_guide[:3, 2]
    shaft = -POINTER_TIP_MM / np.linalg.norm(POINTER_TIP_MM)  # marker frame, tip -> marker
    robot_markers = np.array(ROBOT_MARKERS_MM)
    pointers, robots = [], []
    for depth in np.linspace(-40.0, 0.0, s.tool_tube_frames):
        roll = rng.uniform(0, 2 * np.pi)
        u, v = perpendicular_basis(axis)
        # The pointer's tip -> marker direction runs back up the tube: -axis.
        R_align, _ = Rotation.align_vectors(
            [-axis, np.cos(roll) * u + np.sin(roll) * v], [shaft, [1.0, 0.0, 0.0]]
        )
        tip = T_tracker_guide[:3, 3] + depth * axis
        T_pointer = _pointer_pose(R_align.as_matrix(), tip)
        pointers.append(tracker.pose(T_pointer, POINTER_MARKERS_MM, rng, s.frames))
        robots.append(tracker.pose(T_tracker_robot_marker, robot_markers, rng, s.frames))
    return np.array(pointers), np.array(robots)


def simulate_tube(
    tracker: TrackerErrorModel,
    rng: np.random.Generator,
    T_tracker_robot_marker: np.ndarray,
    T_robot_marker_guide_true: np.ndarray,
    tip_estimate_mm: np.ndarray,
    sources: ErrorSources | None = None,
) -> TubeCalibration:
    """The pointer slid down the real tube (:func:`tube_poses`), then the tube calibrated with
    the pointer's estimated tip."""
    pointers, robots = tube_poses(
        tracker, rng, T_tracker_robot_marker, T_robot_marker_guide_true, sources
    )
    return tube_calibration(
        tip_estimate_mm,
        pointers,
        robots,
        "simulated tube",
        x_reference=T_robot_marker_guide_true[:3, 0],  # the design's roll (CAD)
    )


def calibrate_tools(
    tracker: TrackerErrorModel,
    rng: np.random.Generator,
    T_tracker_robot_marker: np.ndarray,
    T_robot_marker_guide_true: np.ndarray,
    sources: ErrorSources | None = None,
) -> tuple[PivotCalibration, TubeCalibration]:
    """Pivot-calibrate the pointer in a divot beside the robot, then calibrate the tube."""
    divot = T_tracker_robot_marker[:3, 3] + rng.uniform(-60.0, 60.0, 3)
    pivot = simulate_pivot(tracker, rng, divot, sources)
    tube = simulate_tube(
        tracker, rng, T_tracker_robot_marker, T_robot_marker_guide_true, pivot.tip_mm, sources
    )
    return pivot, tube


def touched_points(
    tracker: TrackerErrorModel,
    rng: np.random.Generator,
    T_tracker_ref: np.ndarray,
    points_ref: np.ndarray,
    pointer_tip_mm: np.ndarray,
    sources: ErrorSources | None = None,
) -> np.ndarray:
    """Points (ref frame, mm) as a user localises them with the tracked pointer: its tip seated
    in each (within ``pointer_touch_mm`` RMS of the centre), the shaft tilted by hand toward
    the camera, the pointer and the reference array both seen through the tracker's error
    model (``frames`` averaged), the tip where the pivot calibration put it
    (``pointer_tip_mm``, its bias included).

    Parameters
    ----------
    points_ref : (N, 3) ndarray
        The true points (divot centres) in the reference array's frame.

    Returns
    -------
    (N, 3) ndarray
        The localised points in ref.
    """
    s = sources or ErrorSources()
    shaft_down = Rotation.from_rotvec([np.pi / 2, 0.0, 0.0])
    ref_markers = np.array(REF_MARKERS_MM)
    out = []
    for p in np.asarray(points_ref, float):
        seat = rng.normal(0.0, s.pointer_touch_mm / np.sqrt(3.0), 3)
        tip_tracker = T_tracker_ref[:3, :3] @ (p + seat) + T_tracker_ref[:3, 3]
        tilt = Rotation.from_rotvec(np.append(rng.uniform(-0.4, 0.4, 2), rng.uniform(-0.4, 0.4)))
        T_pointer = _pointer_pose((tilt * shaft_down).as_matrix(), tip_tracker)
        seen_pointer = tracker.pose(T_pointer, POINTER_MARKERS_MM, rng, s.frames)
        seen_ref = tracker.pose(T_tracker_ref, ref_markers, rng, s.frames)
        T = invert_transform(seen_ref) @ seen_pointer
        out.append(T[:3, :3] @ pointer_tip_mm + T[:3, 3])
    return np.array(out)
