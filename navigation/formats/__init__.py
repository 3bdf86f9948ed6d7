"""The navigation room's file formats (see :mod:`common.formats`), side by side.

One module per format family, each with its reader and writer (trimesh's ``exchange`` is the
model): :mod:`.points` (named points CSV), :mod:`.ndi` (NDI tracked-pose CSV), :mod:`.tracked`
(``tracked-poses/1``), :mod:`.tool` (``tool-calibration/1``), :mod:`.registration`
(``registration/1``), :mod:`.plan` (``screw-plan/1``), :mod:`.catalogue`
(``screw-catalogue/1``), :mod:`.stereo` (``stereo-camera/1``), :mod:`.slicer` (3D Slicer
markups), :mod:`.mesh` (vertebra meshes), :mod:`.nifti` (CT volumes, label maps),
:mod:`.plus` (PLUS tracked sequences), :mod:`.status` (a live session's status log),
:mod:`.carm` (C-arm shots, the bead phantom and the C-arm's calibration), :mod:`.postop`
(the post-operative check), and the OpenIGTLink wire format (:mod:`.igtl`, not a file);
:mod:`.fields` holds what their JSON files share (rigid transforms, recorded checks).
This module is the table; importing it imports none of them.
"""

from __future__ import annotations

from common.formats import Format

REGISTRATION = "registration/1"
SCREW_PLAN = "screw-plan/1"
SCREW_CATALOGUE = "screw-catalogue/1"
TRACKED_POSES = "tracked-poses/1"
TOOL_CALIBRATION = "tool-calibration/1"
STEREO_CAMERA = "stereo-camera/1"
NAVIGATION_STATUS = "navigation-status/1"
CARM_SHOT = "carm-shot/1"
CARM_PHANTOM = "carm-phantom/1"
CARM_CALIBRATION = "carm-calibration/1"
POSTOP_CHECK = "postop-check/1"
POINT_COLUMNS = ("name", "x_mm", "y_mm", "z_mm")
NDI_COLUMNS = ("frame", "q0", "qx", "qy", "qz", "tx_mm", "ty_mm", "tz_mm")

FORMATS = [
    Format(
        SCREW_PLAN,
        "json",
        "navigation.formats.plan:load_plan",
        "navigation.formats.plan:save_plan",
        "planned trajectories (entry, target, screw) with margins, angles and grade",
        names=("plan.json",),
    ),
    Format(
        SCREW_CATALOGUE,
        "json",
        "navigation.formats.catalogue:load_catalogue",
        "",
        "the screw sizes the planner chooses from",
    ),
    Format(
        REGISTRATION,
        "json",
        "navigation.formats.registration:read_registration_file",
        "navigation.formats.registration:save_registration",
        "T_moving_fixed, FRE, predicted TRE, excluded fiducials, check points",
        names=("registration.json", "reg.json"),
    ),
    Format(
        TRACKED_POSES,
        "json",
        "navigation.formats.tracked:read_tracked_file",
        "navigation.formats.tracked:write_tracked",
        "the tracker's poses of the reference and robot arrays, now",
        names=("tracked*.json", "tracking*.json"),
    ),
    Format(
        TOOL_CALIBRATION,
        "json",
        "navigation.formats.tool:read_tool_calibration",
        "navigation.formats.tool:write_tool",
        "a tool's calibration: the guide tube in the robot marker, or a pointer's tip",
        names=("tool.json", "pointer.json"),
    ),
    Format(
        STEREO_CAMERA,
        "json",
        "navigation.formats.stereo:load_rig",
        "navigation.formats.stereo:save_rig",
        "the optical tracker's two calibrated cameras",
    ),
    Format(
        "points CSV: name,x_mm,y_mm,z_mm",
        "csv",
        "navigation.formats.points:read_points",
        "navigation.formats.points:write_points",
        "named points: fiducials (ct or ref), targets, check points",
        columns=POINT_COLUMNS,
        names=("fiducials_*.csv",),
    ),
    Format(
        "NDI tracked poses CSV: frame,[tool,]q0,qx,qy,qz,tx_mm,ty_mm,tz_mm",
        "csv",
        "navigation.formats.ndi:read_ndi_poses",
        "navigation.formats.ndi:write_ndi_poses",
        "a tool's tracked poses, NDI order (pivot and tube calibration)",
        columns=NDI_COLUMNS,
        names=("pivot*.csv", "tube*.csv"),
    ),
    Format(
        "3D Slicer Markups (.mrk.json, .fcsv)",
        "json",
        "navigation.formats.slicer:read_markups_file",
        "navigation.formats.slicer:save_markups",
        "planned trajectories as Slicer Line markups, or fiducials as a point list (LPS or RAS)",
        columns=("markups",),
        names=("*.mrk.json", "*.fcsv"),  # .fcsv: Slicer's point-list CSV, a "#" header
    ),
    Format(
        "vertebra mesh (STL, PLY, OBJ; mm)",
        "mesh",
        "navigation.formats.mesh:load_mesh",
        "",
        "a vertebra's closed surface in ct (LPS; RAS with --frame ras): what planning reads",
        suffixes=(".stl", ".ply", ".obj"),
    ),
    Format(
        "NIfTI volume (.nii, .nii.gz)",
        "nifti",
        "navigation.formats.nifti:read_nifti",
        "",
        "a CT or its label map, with the affine from voxels to RAS mm",
        suffixes=(".nii", ".nii.gz"),
    ),
    Format(
        NAVIGATION_STATUS,
        "jsonl",
        "navigation.formats.status:read_status_log",
        "navigation.formats.status:status_line",
        "a live session's statuses (one per tracker frame) and state changes, a JSON object a line",
        suffixes=(".jsonl",),
        names=("status.jsonl", "events.jsonl"),
    ),
    Format(
        CARM_SHOT,
        "json",
        "navigation.formats.carm:read_shot_file",
        "navigation.formats.carm:write_shot",
        "a C-arm shot's geometry (P from ct or ref to pixels, the source) beside its PNG",
    ),
    Format(
        CARM_PHANTOM,
        "json",
        "navigation.formats.carm:read_phantom",
        "navigation.formats.carm:write_phantom",
        "a C-arm calibration phantom: its beads (name, centre, diameter) in the C-arm marker",
        names=("beads*.json",),
    ),
    Format(
        CARM_CALIBRATION,
        "json",
        "navigation.formats.carm:read_calibration",
        "navigation.formats.carm:write_calibration",
        "a tracked C-arm's calibration: SID, principal point, pixel, source, detector (marker)",
        names=("carm_calibration*.json",),
    ),
    Format(
        POSTOP_CHECK,
        "json",
        "navigation.formats.postop:read_postop_file",
        "navigation.formats.postop:save_postop",
        "placed screws measured on post-operative C-arm shots, against their plan",
        names=("postop*.json",),
    ),
    Format(
        "PLUS tracked sequence (.igs.mha)",
        "plus",
        "navigation.formats.plus:read_sequence",
        "navigation.formats.plus:write_sequence",
        "tool poses frame by frame, as PLUS Server records them and 3D Slicer's Sequences reads",
        # .mha: what older PLUS versions and ``navigate --record F.mha`` write (a sequence
        # by its content; the product reads no MetaIO volume).
        suffixes=(".igs.mha", ".seq.mha", ".igs.nrrd", ".seq.nrrd", ".mha"),
    ),
]
