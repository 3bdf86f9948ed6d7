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
    standoff_mm : the tube tip stands this far before the entry point.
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
    standoff_mm: float = 20.0
    tracker_range_mm: tuple[float, float] = (20.0, 10000.0)


TOL = NavigationTolerances()
