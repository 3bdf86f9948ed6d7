"""The shipped default robot: a small surgical hexapod for a guide tube over the lumbar spine.

Design (all in mm unless stated):

- The base hangs from a passive holding arm above the patient; base z points down toward the
  platform and the patient. Base joints on a circle of radius 100, in three pairs centred at
  0, 120 and 240 deg, 24 deg apart within a pair (the legs' feet 41.6 mm apart).
- Platform joints on a circle of radius 60, in three pairs centred at 60, 180 and 300 deg,
  30 deg apart within a pair; each leg runs from a base pair to the neighbouring platform pair,
  the classic 6-6 triangle-over-triangle layout that keeps the Jacobian well conditioned.
- Home height 170 (platform joint plane 170 below the base joint plane): legs about 180 long.
- Stroke -30 .. +30 per leg (a 60 mm lead-screw actuator), enough for +/-20 deg tilts
  (the paper's anatomical limit) with translation to spare.
- Spherical/universal joints with 40 deg cones about the legs' home directions.
- The guide tube along platform +z with its tip 80 below the platform centre, inner diameter
  6.5 (passes a 6.5 mm drill guide and every screw of the 4.0-6.5 mm catalogue).
- The calibration fixture (frame A) bolted under the platform: ball 1 at platform
  (-40, -30, 20), ball 2 on the fixture x axis 80 away, ball 3 at (30, 60, 0) in A, so the three
  ball distances (80, 67.1, 72.1) all differ and a swapped ball is detectable. With A parallel
  to B the platform origin lies at (40, 30, -20) in A.
- The tracked marker array on the tool interface, in frame A: its origin at (40, 140, -60),
  beside the tube and raised toward the base, its marker plane (the array's y-z plane) facing
  back up the tube, toward a tracker that looks down at the patient (array x = -z of A,
  y = +x of A, z = -y of A). It fixes the tube's roll as the tracker sees it.
"""

from __future__ import annotations

import numpy as np

from robot.model import GuideTube, KinematicParameters, Limits, MarkerArray, StewartRobot

BASE_RADIUS_MM = 100.0
PLATFORM_RADIUS_MM = 60.0
BASE_PAIR_SPREAD_DEG = 24.0
PLATFORM_PAIR_SPREAD_DEG = 30.0
HOME_HEIGHT_MM = 170.0
STROKE_MM = (-30.0, 30.0)
JOINT_CONE_DEG = 40.0
FIXTURE_BALLS_MM = ((0.0, 0.0, 0.0), (80.0, 0.0, 0.0), (30.0, 60.0, 0.0))
FIXTURE_OFFSET_MM = (40.0, 30.0, -20.0)
# The marker array in frame A: ZYX Euler angles (deg) of R = [[0, 1, 0], [0, 0, -1], [-1, 0, 0]]
MARKER_EULER_ZYX_DEG = (-90.0, 90.0, 0.0)
MARKER_OFFSET_MM = (40.0, 140.0, -60.0)


def _joint_angles(spread_deg: float, centre_offset_deg: float) -> np.ndarray:
    """Angles (rad) of six joints in three pairs; leg order alternates within each pair."""
    centres = np.deg2rad(np.array([0.0, 120.0, 240.0]) + centre_offset_deg)
    half = np.deg2rad(spread_deg) / 2.0
    return np.stack([centres - half, centres + half], axis=1).ravel()


def default_parameters() -> KinematicParameters:
    """The nominal 48 parameters of the default robot (see the module docstring)."""
    base_angles = _joint_angles(BASE_PAIR_SPREAD_DEG, 0.0)
    # Leg 2k-1 (base joint at centre_k - half) goes to the platform pair before it, leg 2k to
    # the pair after it: shift the platform pairs by -60 deg and swap within each pair.
    platform_angles = _joint_angles(PLATFORM_PAIR_SPREAD_DEG, -60.0).reshape(3, 2)
    platform_angles = np.roll(platform_angles, -1, axis=0)
    platform_angles = np.stack(
        [np.roll(platform_angles[:, 1], 1), platform_angles[:, 0]], axis=1
    ).ravel()
    base = BASE_RADIUS_MM * np.column_stack([np.cos(base_angles), np.sin(base_angles), np.zeros(6)])
    platform = PLATFORM_RADIUS_MM * np.column_stack(
        [np.cos(platform_angles), np.sin(platform_angles), np.zeros(6)]
    )
    platform_at_home = platform + np.array([0.0, 0.0, HOME_HEIGHT_MM])
    l0 = np.linalg.norm(platform_at_home - base, axis=1)
    return KinematicParameters(
        base_joints=base,
        platform_joints=platform,
        leg_length_at_zero=l0,
        fixture_euler_zyx=np.zeros(3),
        fixture_offset=np.array(FIXTURE_OFFSET_MM),
    )


def default_robot() -> StewartRobot:
    """The shipped default robot (see the module docstring for every dimension)."""
    return StewartRobot(
        name="spine-nav default surgical hexapod (nominal)",
        params=default_parameters(),
        fixture_balls=np.array(FIXTURE_BALLS_MM),
        limits=Limits(
            stroke_mm=np.array(STROKE_MM),
            base_cone=float(np.deg2rad(JOINT_CONE_DEG)),
            platform_cone=float(np.deg2rad(JOINT_CONE_DEG)),
        ),
        guide=GuideTube(),
        marker=MarkerArray(np.deg2rad(MARKER_EULER_ZYX_DEG), np.array(MARKER_OFFSET_MM)),
    )
