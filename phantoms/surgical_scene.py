"""The simulated operating room: the as-built robot over the phantom, seen by the tracker.

The guide tube and the robot's marker array are both fixed to the tool interface (where the
calibration fixture sat), so their true poses on the platform follow the true fixture mounting:
``T_platform_x = inv(F_true) @ T_fixture_x``. The tool calibration ``T_robot_marker_guide`` is
a property of the tool alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navigation.live.guidance import TrackedScene
from phantoms.as_built import AsBuiltRobot
from robot.default import MARKER_EULER_ZYX_DEG, MARKER_OFFSET_MM
from robot.kinematics import home_pose
from robot.model import MarkerArray, StewartRobot
from robot.transforms import invert_transform, make_transform

# The marker array on the tool interface, in the fixture frame A: where the shipped robot's
# design puts it (robot.default), beside the tube, its marker plane facing the tracker.
T_FIXTURE_ROBOT_MARKER = MarkerArray(
    np.deg2rad(MARKER_EULER_ZYX_DEG), np.array(MARKER_OFFSET_MM)
).T_fixture_marker()


def tracker_over_patient(distance_mm: float = 1400.0) -> np.ndarray:
    """``T_tracker_ct`` of a camera above the prone patient: ct +y (posterior) toward the
    camera, ct +z (cranial) along the image's +y."""
    R = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    return make_transform(R, [0.0, 0.0, distance_mm])


@dataclass(frozen=True, eq=False)
class SurgicalScene:
    """Ground truth of the room (tracker frame, mm)."""

    nominal: StewartRobot
    as_built: AsBuiltRobot
    T_tracker_base: np.ndarray
    T_tracker_ref: np.ndarray
    T_ref_ct: np.ndarray

    @property
    def T_fixture_guide(self) -> np.ndarray:
        """The real tube on the tool interface: its design pose in the fixture frame, with the
        as-built robot's mounting error (:attr:`AsBuiltRobot.T_design_tube`)."""
        design = self.nominal.params.T_fixture_platform() @ self.nominal.guide.T_platform_guide()
        return design @ self.as_built.T_design_tube

    @property
    def T_robot_marker_guide(self) -> np.ndarray:
        """The tool calibration: the tube in the marker array's frame."""
        return invert_transform(T_FIXTURE_ROBOT_MARKER) @ self.T_fixture_guide

    def T_base_platform(self, q_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Where the real platform is for commanded legs."""
        return self.as_built.achieved(np.asarray(q_mm, float)[None], rng)[0]

    def true_guide_ct(self, q_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``T_ct_guide`` of the real tube for commanded legs."""
        F_true = self.as_built.truth.params.T_fixture_platform()
        T_tracker_guide = (
            self.T_tracker_base
            @ self.T_base_platform(q_mm, rng)
            @ invert_transform(F_true)
            @ self.T_fixture_guide
        )
        return invert_transform(self.T_tracker_ref @ self.T_ref_ct) @ T_tracker_guide

    def tracked(self, q_mm: np.ndarray, rng: np.random.Generator) -> TrackedScene:
        """The true poses of both arrays with the robot at these legs (tracker frame); what a
        tracker reports of them is :class:`phantoms.error_sources.TrackerErrorModel`'s."""
        F_true = self.as_built.truth.params.T_fixture_platform()
        T_marker = (
            self.T_tracker_base
            @ self.T_base_platform(q_mm, rng)
            @ invert_transform(F_true)
            @ T_FIXTURE_ROBOT_MARKER
        )
        return TrackedScene(self.T_tracker_ref, T_marker)


def place_robot_over(
    nominal: StewartRobot,
    as_built: AsBuiltRobot,
    T_ct_target_guide: np.ndarray,
    T_tracker_ref: np.ndarray,
    T_ref_ct: np.ndarray,
) -> SurgicalScene:
    """Put the robot base where its tube, at home, lies on a given ct pose (the passive
    holding arm's job before guidance)."""
    T_tracker_guide = T_tracker_ref @ T_ref_ct @ T_ct_target_guide
    T_base_guide_home = home_pose(nominal.params) @ nominal.guide.T_platform_guide()
    T_tracker_base = T_tracker_guide @ invert_transform(T_base_guide_home)
    return SurgicalScene(nominal, as_built, T_tracker_base, T_tracker_ref, T_ref_ct)
