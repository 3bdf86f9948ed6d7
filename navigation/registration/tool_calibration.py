"""Tool calibration as SlicerIGT and PLUS users do it: pivot calibration of a tracked pointer,
and the guide tube's tip and axis in the robot marker array's frame.

**Pivot calibration.** The pointer's tip rests in a divot while the pointer turns about it;
every tracked pose ``T_tracker_marker_i = (R_i, t_i)`` then satisfies
``R_i tip_marker + t_i = pivot_tracker``. Stacking ``[R_i, -I] [tip; pivot] = -t_i`` gives a
linear least-squares problem (numpy ``lstsq``); ``rms_mm`` is the RMS distance of the tip
positions ``R_i tip + t_i`` from the pivot. A set that does not turn enough (the rotations'
spread about their mean below 10 deg in each of two directions) leaves the tip along the
shaft undetermined and is refused, as is an RMS beyond 1.0 mm (the tip slipped).

**Guide-tube calibration.** The calibrated pointer is slid down the guide tube (or a tracked
calibration rod is inserted) while the tracker sees the pointer and the robot marker array:
each frame gives the pointer tip in the robot marker frame,
``inv(T_tracker_robot_marker) @ T_tracker_pointer @ tip``. A line fitted to those points
(SVD) is the tube axis; its direction is the pointer's insertion direction (marker toward
tip); the tube's tip is the deepest point along it (the pointer pushed flush with the tube's
end). ``T_robot_marker_guide``: origin at the tube tip, z along the axis. The roll (x) cannot
be seen by sliding a pointer down a round tube; it must agree with the robot model's guide
frame, since guidance composes the tube's relative motion with the model's tube pose. It is
taken from a design (CAD) tool transform: its x projected perpendicular to the measured axis;
without one, any perpendicular (only valid when the model's tube frame is set the same way).
Refused: fewer than 6 frames, points spanning less than 20 mm along the tube, or points more
than 0.5 mm RMS off the line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common.errors import InputError
from common.geometry import perpendicular_basis
from navigation.tolerances import TOL
from robot.transforms import invert_transform, make_transform


@dataclass(frozen=True)
class PivotCalibration:
    """A pointer's tip (marker frame), the pivot (tracker frame), the fit's RMS (mm) and the
    rotations' spread (deg, the two largest principal spreads)."""

    tip_mm: np.ndarray
    pivot_mm: np.ndarray
    rms_mm: float
    spread_deg: tuple[float, float]
    frames: int


@dataclass(frozen=True)
class TubeCalibration:
    """The guide tube in the robot marker frame: ``T_robot_marker_guide``, the fit's RMS off
    the axis (mm), the span of the samples along it (mm)."""

    T_robot_marker_guide: np.ndarray
    rms_mm: float
    span_mm: float
    frames: int


def rotation_spread_deg(R: np.ndarray) -> np.ndarray:
    """RMS spread of rotations (N, 3, 3) about their mean along the principal directions of
    their rotation vectors, deg, largest first."""
    rot = Rotation.from_matrix(R)
    rv = (rot * rot.mean().inv()).as_rotvec()
    s = np.linalg.svd(rv - rv.mean(axis=0), compute_uv=False) / np.sqrt(len(rv))
    return np.degrees(s)


def pivot_calibration(T_tracker_marker: np.ndarray, source: str = "poses") -> PivotCalibration:
    """Pivot calibration from tracked poses (N, 4, 4) of the pointer's marker.

    Raises
    ------
    InputError
        Too few frames, too little rotation, or a residual beyond 1.0 mm.
    """
    T = np.asarray(T_tracker_marker, float)
    n = len(T)
    if n < TOL.min_pivot_frames:
        raise InputError(source, "rows", f"at least {TOL.min_pivot_frames} tracked poses", str(n))
    spread = rotation_spread_deg(T[:, :3, :3])
    if spread[1] < TOL.min_pivot_spread_deg:
        raise InputError(
            source,
            "rotation",
            f"a pointer turned about its tip by >= {TOL.min_pivot_spread_deg:.0f} deg RMS in two "
            "directions",
            f"{spread[0]:.1f} and {spread[1]:.1f} deg: pivot it further",
        )
    A = np.zeros((3 * n, 6))
    A[:, :3] = T[:, :3, :3].reshape(3 * n, 3)
    A[:, 3:] = -np.tile(np.eye(3), (n, 1))
    x, *_ = np.linalg.lstsq(A, -T[:, :3, 3].reshape(-1), rcond=None)
    tip, pivot = x[:3], x[3:]
    points = np.einsum("nij,j->ni", T[:, :3, :3], tip) + T[:, :3, 3]
    rms = float(np.sqrt(np.mean(np.sum((points - pivot) ** 2, axis=1))))
    if rms > TOL.max_pivot_rms_mm:
        raise InputError(
            source,
            "residual",
            f"tip positions within {TOL.max_pivot_rms_mm} mm RMS of one pivot",
            f"{rms:.2f} mm: the tip slipped in the divot; record again",
        )
    return PivotCalibration(tip, pivot, rms, (float(spread[0]), float(spread[1])), n)


def tube_calibration(
    tip_marker_mm: np.ndarray,
    T_tracker_pointer: np.ndarray,
    T_tracker_robot_marker: np.ndarray,
    source: str = "poses",
    x_reference: np.ndarray | None = None,
) -> TubeCalibration:
    """The guide tube's tip and axis in the robot marker frame from the pointer slid down it.

    Parameters
    ----------
    tip_marker_mm : (3,) ndarray
        The pointer's tip in its marker frame (pivot calibration), mm.
    T_tracker_pointer, T_tracker_robot_marker : (N, 4, 4) ndarray
        Simultaneous tracked poses of the pointer and the robot marker array.
    x_reference : (3,) ndarray, optional
        The design tube frame's x axis in the robot marker frame: sets the roll.

    Raises
    ------
    InputError
        Too few frames, too short a span along the tube, or points off a line.
    """
    Tp = np.asarray(T_tracker_pointer, float)
    Tr = np.asarray(T_tracker_robot_marker, float)
    n = len(Tp)
    if n < TOL.min_tube_frames or len(Tr) != n:
        raise InputError(
            source, "frames", f"at least {TOL.min_tube_frames} frames seeing both tools", str(n)
        )
    T_rm_tracker = invert_transform(Tr)
    tip_tracker = np.einsum("nij,j->ni", Tp[:, :3, :3], tip_marker_mm) + Tp[:, :3, 3]
    pts = np.einsum("nij,nj->ni", T_rm_tracker[:, :3, :3], tip_tracker) + T_rm_tracker[:, :3, 3]
    centre = pts.mean(axis=0)
    _, _, Vt = np.linalg.svd(pts - centre)
    axis = Vt[0]
    # Insertion direction: the pointer's shaft, marker toward tip, seen in the robot frame.
    shaft = np.einsum("nij,nj->ni", T_rm_tracker[:, :3, :3], tip_tracker - Tp[:, :3, 3])
    if axis @ shaft.mean(axis=0) < 0:
        axis = -axis
    along = (pts - centre) @ axis
    span = float(np.ptp(along))
    off = (pts - centre) - along[:, None] * axis
    rms = float(np.sqrt(np.mean(np.sum(off**2, axis=1))))
    if span < TOL.min_tube_span_mm:
        raise InputError(
            source,
            "span",
            f"samples spanning >= {TOL.min_tube_span_mm:.0f} mm along the tube",
            f"{span:.1f} mm: slide the pointer further",
        )
    if rms > TOL.max_tube_rms_mm:
        raise InputError(
            source,
            "residual",
            f"samples within {TOL.max_tube_rms_mm} mm RMS of a line",
            f"{rms:.2f} mm: the pointer was not in the tube, or the tube moved",
        )
    tip = centre + along.max() * axis
    x, y = perpendicular_basis(axis)
    if x_reference is not None:
        x = np.asarray(x_reference, float) - (np.asarray(x_reference, float) @ axis) * axis
        if np.linalg.norm(x) < 0.5:
            raise InputError(source, "design", "a design x axis across the tube", "along it")
        x /= np.linalg.norm(x)
        y = np.cross(axis, x)
    T = make_transform(np.column_stack([x, y, axis]), tip)
    return TubeCalibration(T, rms, span, n)


def tube_check_error(
    tip_marker_mm: np.ndarray,
    T_tracker_pointer: np.ndarray,
    T_tracker_robot_marker: np.ndarray,
    T_robot_marker_guide: np.ndarray,
) -> float:
    """How far a quick re-check disagrees with the tube calibration (mm): the pointer slid
    down the tube again, each sample's distance from the calibrated axis, and the deepest
    sample's distance from the calibrated tip along it; the worst of them."""
    Tp = np.asarray(T_tracker_pointer, float)
    T_rm_tracker = invert_transform(np.asarray(T_tracker_robot_marker, float))
    tip_tracker = np.einsum("nij,j->ni", Tp[:, :3, :3], tip_marker_mm) + Tp[:, :3, 3]
    pts = np.einsum("nij,nj->ni", T_rm_tracker[:, :3, :3], tip_tracker) + T_rm_tracker[:, :3, 3]
    rel = pts - T_robot_marker_guide[:3, 3]
    axis = T_robot_marker_guide[:3, 2]
    along = rel @ axis
    off = np.linalg.norm(rel - along[:, None] * axis, axis=1)
    return float(max(off.max(), abs(along.max())))
