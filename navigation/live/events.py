"""The live session's events and state, as immutable values (:mod:`navigation.live.watchdog` steps
them): the scene navigated with (:class:`LiveScene`), a tracker :class:`Frame`, a watchdog
:class:`Tick`, a :class:`Connection` change, a :class:`Reregistration`, the state between
events (:class:`Watch`, with a check-point :class:`Touch`) and what one event gives
(:class:`Step`). ct frame, mm, s."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from navigation.screws import Trajectory
from navigation.tolerances import TOL

TOOLS = ("Reference", "Stylus", "RobotMarker")
STATES = ("OK", "NO_TRACKER", "NO_REFERENCE", "STALE", "REFERENCE_MOVED", "OFF_PLAN")
# Slicer's world is RAS; the product's ct is LPS: x and y negated (docs/design.md section 5b).
F_RAS_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
DECIMALS = 4  # numbers in the status: 0.1 um, 1e-4 deg
IDENTITY_UNSTATED = "identity matrix, no status"  # what :func:`tool_reading` says of it


@dataclass(frozen=True)
class LiveScene:
    """What the session navigates with (ct frame, mm).

    Attributes
    ----------
    T_ref_ct : (4, 4) ndarray
        The registration (ct into the reference array's frame).
    trajectories : tuple of Trajectory
        The plan; ``selected`` indexes the one the tube is guided to.
    tip_stylus : (3,) ndarray or None
        The pointer's calibrated tip in its marker frame.
    T_robot_marker_guide : (4, 4) ndarray or None
        The guide tube in the robot marker array's frame (its roll fixed by the robot).
    check_points_ref : mapping of str to (3,) ndarray
        Bone-fixed points where registration saw them, ref frame.
    """

    T_ref_ct: np.ndarray
    trajectories: tuple[Trajectory, ...]
    selected: int = 0
    tip_stylus: np.ndarray | None = None
    T_robot_marker_guide: np.ndarray | None = None
    check_points_ref: Mapping[str, np.ndarray] = field(default_factory=dict)
    standoff_mm: float = TOL.standoff_mm

    @property
    def trajectory(self) -> Trajectory:
        return self.trajectories[self.selected]


@dataclass(frozen=True)
class Frame:
    """A tracker frame processed at ``time_s``: ``T_tracker_tool`` per tool it updated (None:
    the tracker reports the tool not seen; ``said`` holds what it said, e.g. ``MISSING``).

    ``arrival_s`` is when its bytes arrived (session clock; ``time_s`` when not given): a pose's
    age counts from it, so a frame processed late is never shown as current. ``tracker_s`` is
    the tracker's own time stamp of the frame (its clock, s)."""

    time_s: float
    readings: Mapping[str, np.ndarray | None]
    arrival_s: float | None = None
    said: Mapping[str, str] = field(default_factory=dict)
    tracker_s: float | None = None


@dataclass(frozen=True)
class Tick:
    """The watchdog's clock: no frame, time passes. ``data_s``: when the tracker connection
    last carried a well-formed message of any type (IMAGE, STATUS...): the tracker is alive."""

    time_s: float
    data_s: float | None = None


@dataclass(frozen=True)
class Connection:
    """The tracker connection opened or closed."""

    time_s: float
    connected: bool


@dataclass(frozen=True)
class Reregistration:
    """A new registration was loaded (the scene changes): the REFERENCE_MOVED latch clears."""

    time_s: float


@dataclass(frozen=True)
class Touch:
    """The pointer near a check point since ``start_s``: its recent samples (time, tip in
    ref), and whether the touch was measured already."""

    point: str
    start_s: float
    samples: tuple[tuple[float, np.ndarray], ...] = ()
    reported: bool = False


@dataclass(frozen=True)
class Watch:
    """The session's state between events (immutable; :func:`step` returns the next)."""

    connected: bool = False
    connected_s: float | None = None
    frames: int = 0
    last_data_s: float | None = None
    poses: Mapping[str, np.ndarray] = field(default_factory=dict)
    seen_s: Mapping[str, float] = field(default_factory=dict)
    said: Mapping[str, str] = field(default_factory=dict)
    arrival_s: float | None = None
    tracker_s: float | None = None
    moved: Mapping | None = None
    touch: Touch | None = None
    state: str = "NO_TRACKER"
    tools: Mapping[str, str] = field(default_factory=dict)
    tube: tuple[tuple[float, np.ndarray], ...] = ()
    corrected_s: float | None = None
    corrected_tip: np.ndarray | None = None
    # The tube seen on the plan (state OK) since the last correction: the robot reached it.
    reached: bool = False


@dataclass(frozen=True)
class Step:
    """What one event gives: the next state, the status, the log entries, the transforms for
    viewers (``StylusTipToReference``, ``GuideToReference``: None when unknown), and whether a
    robot correction is due."""

    watch: Watch
    status: dict
    events: list[dict]
    outputs: dict[str, np.ndarray | None]
    correction_due: bool
