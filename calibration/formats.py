"""The calibration room's file formats (see :mod:`common.formats`)."""

from __future__ import annotations

from common.formats import Format

FORMATS = [
    Format(
        "poses.csv: pose_id,x_mm,y_mm,z_mm,alpha_deg,beta_deg,gamma_deg[,q1_mm..q6_mm]",
        "csv",
        "calibration.data:read_poses",
        "calibration.data:write_poses",
        "the commanded poses of a laser-tracker session (pose 0: home)",
    ),
    Format(
        "measurements.csv: pose_id,ball,x_mm,y_mm,z_mm",
        "csv",
        "calibration.data:read_measurements",
        "calibration.data:write_measurements",
        "the fixture balls measured by the laser tracker, repeated shots as rows",
    ),
]
