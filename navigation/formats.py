"""The navigation room's file formats (see :mod:`common.formats`)."""

from __future__ import annotations

from common.formats import Format

REGISTRATION = "registration/1"
SCREW_PLAN = "screw-plan/1"
SCREW_CATALOGUE = "screw-catalogue/1"
TRACKED_POSES = "tracked-poses/1"
TOOL_CALIBRATION = "tool-calibration/1"
STEREO_CAMERA = "stereo-camera/1"

FORMATS = [
    Format(
        SCREW_PLAN,
        "json",
        "navigation.screws:load_plan",
        "navigation.screws:save_plan",
        "planned trajectories (entry, target, screw) with margins, angles and grade",
    ),
    Format(
        SCREW_CATALOGUE,
        "json",
        "navigation.screws:load_catalogue",
        "",
        "the screw sizes the planner chooses from",
    ),
    Format(
        REGISTRATION,
        "json",
        "navigation.files:read_registration_file",
        "navigation.registration:save_registration",
        "T_moving_fixed, FRE, predicted TRE, excluded fiducials, check points",
    ),
    Format(
        TRACKED_POSES,
        "json",
        "navigation.files:read_tracked_file",
        "navigation.files:write_tracked",
        "the tracker's poses of the reference and robot arrays, now",
    ),
    Format(
        TOOL_CALIBRATION,
        "json",
        "navigation.files:read_tool_file",
        "navigation.files:write_tool",
        "a tool's calibration: the guide tube in the robot marker, or a pointer's tip",
    ),
    Format(
        STEREO_CAMERA,
        "json",
        "navigation.stereo:load_rig",
        "navigation.stereo:save_rig",
        "the optical tracker's two calibrated cameras",
    ),
    Format(
        "points CSV: name,x_mm,y_mm,z_mm",
        "csv",
        "navigation.files:read_points",
        "navigation.files:write_points",
        "named points: fiducials (ct or ref), targets, check points",
    ),
    Format(
        "NDI tracked poses CSV: frame,[tool,]q0,qx,qy,qz,tx_mm,ty_mm,tz_mm",
        "csv",
        "navigation.files:read_ndi_poses",
        "navigation.files:write_ndi_poses",
        "a tool's tracked poses, NDI order (pivot and tube calibration)",
    ),
    Format(
        "3D Slicer Markups (.mrk.json)",
        "json",
        "navigation.slicer:load_markups",
        "navigation.slicer:save_markups",
        "planned trajectories as Slicer Line markups (LPS or RAS)",
    ),
]
