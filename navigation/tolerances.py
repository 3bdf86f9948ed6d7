"""The navigation room's tolerances, in one object (trimesh's ``tol`` is the model).

Every refusal threshold and default a user relies on for a safe screw is here, once; the
planner, the registration, guidance and the command line read them from :data:`TOL`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class NavigationTolerances:
    """Attributes (mm)

    fle_mm : the fiducial localisation error a tracked pointer is stated with, RMS (NDI Polaris
        class, DESIGN section 8); also the simulated pointer's.
    margin_mm : the planner's required screw-to-cortex margin past the full-entry station.
    max_tre_mm : registration refuses a predicted TRE beyond this at any target.
    max_reference_shift_mm : guidance refuses (exit 3) when a bone-fixed check point moved more
        than this since registration.
    max_tool_error_mm : guidance refuses (exit 3) when the tube check disagrees with the tube's
        calibration by more than this.
    max_icp_change_mm : a surface (ICP) refinement that moves the vertebra more than this is
        reported, not applied.
    tube_design_mm, tube_design_deg : a tube calibration's tip and axis may lie this far from
        where the robot's design (guide tube, marker-array mounting) puts them; beyond, it is
        another tool's calibration or the array moved on the tool interface.
    standoff_mm : the tube tip stands this far before the entry point.
    margin_range_mm, tre_range_mm, fle_range_mm, reference_shift_range_mm,
    tool_error_range_mm, standoff_range_mm : what the command line accepts for these thresholds
        (lower bound excluded for thresholds: 0 or NaN would switch a check off; upper bounds
        where a larger value would no longer protect a pedicle screw, whose margin is ~1 mm).
    min_wall_hu : the mean CT value along a planned screw's wall is bone's (cancellous 150-400,
        cortex beyond 1000 HU); below this (fat is about -100) the CT is not the plan's.
    tracker_range_mm : a tracked marker's possible distance from the optical tracker's origin
        (NDI Polaris measures from 0.56 to 3 m; the bounds are wider, so that only what cannot
        be a tracker's pose is refused): closer than 20 mm is metres written as mm (a marker
        inside the camera), beyond 10 m another unit or another frame's pose.
    """

    fle_mm: float = 0.25
    margin_mm: float = 1.0
    max_tre_mm: float = 2.0
    max_reference_shift_mm: float = 1.0
    max_tool_error_mm: float = 0.75
    max_icp_change_mm: float = 2.0
    tube_design_mm: float = 15.0
    tube_design_deg: float = 15.0
    standoff_mm: float = 20.0
    margin_range_mm: tuple[float, float] = (0.0, 5.0)
    tre_range_mm: tuple[float, float] = (0.0, 5.0)
    fle_range_mm: tuple[float, float] = (0.0, 5.0)
    reference_shift_range_mm: tuple[float, float] = (0.0, 3.0)
    tool_error_range_mm: tuple[float, float] = (0.0, 3.0)
    standoff_range_mm: tuple[float, float] = (0.0, 100.0)
    min_wall_hu: float = -100.0
    tracker_range_mm: tuple[float, float] = (20.0, 10000.0)


TOL = NavigationTolerances()
