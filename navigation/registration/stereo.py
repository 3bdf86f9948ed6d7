"""The optical tracker's stereo camera model and its ``stereo-camera/1`` file.

Frames: the tracker frame has its origin midway between the cameras, x toward the right
camera, y down, z forward into the scene (the NDI convention up to the axis labels). Each
camera has intrinsics ``K``, OpenCV distortion ``(k1, k2, p1, p2, k3)``, an image size, and its
pose ``T_camera_tracker``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from robot.transforms import invert_transform, make_transform


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]  # (width, height) px
    T_camera_tracker: np.ndarray

    def projection(self) -> np.ndarray:
        """3x4 projection of undistorted (ideal) pixels from tracker-frame points."""
        return self.K @ self.T_camera_tracker[:3, :]

    def project(self, points_tracker: np.ndarray) -> np.ndarray:
        """Distorted pixel positions (N, 2) of tracker-frame points (N, 3) (OpenCV)."""
        T = self.T_camera_tracker
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        px, _ = cv2.projectPoints(
            np.asarray(points_tracker, dtype=np.float64).reshape(-1, 1, 3),
            rvec,
            T[:3, 3],
            self.K,
            self.dist,
        )
        return px.reshape(-1, 2)

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal pixel positions (N, 2) of detected (distorted) pixels (OpenCV)."""
        if len(pixels) == 0:
            return np.zeros((0, 2))
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, self.K, self.dist, P=self.K).reshape(-1, 2)

    def depth(self, points_tracker: np.ndarray) -> np.ndarray:
        """Depth (mm) of tracker-frame points along this camera's optical axis."""
        T = self.T_camera_tracker
        return (np.asarray(points_tracker) @ T[:3, :3].T + T[:3, 3])[:, 2]


@dataclass(frozen=True, eq=False)
class StereoRig:
    """The two cameras of the tracker."""

    left: Camera
    right: Camera

    def fundamental(self) -> np.ndarray:
        """Fundamental matrix: ``x_r^T F x_l = 0`` for ideal pixels."""
        T_rl = self.right.T_camera_tracker @ invert_transform(self.left.T_camera_tracker)
        R, t = T_rl[:3, :3], T_rl[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = np.linalg.inv(self.right.K).T @ tx @ R @ np.linalg.inv(self.left.K)
        return F / np.linalg.norm(F)

    @property
    def baseline_mm(self) -> float:
        T_rl = self.right.T_camera_tracker @ invert_transform(self.left.T_camera_tracker)
        return float(np.linalg.norm(T_rl[:3, 3]))


def default_rig(
    baseline_mm: float = 400.0, focal_px: float = 2400.0, converge_at_mm: float = 1500.0
) -> StereoRig:
    """A Polaris-Vega-class tracker: 1280 x 1024 cameras, 400 mm baseline, toed in to meet
    1.5 m ahead, mild barrel distortion."""
    K = np.array([[focal_px, 0.0, 640.0], [0.0, focal_px, 512.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.08, 0.02, 0.0005, -0.0003, 0.0])
    cams = []
    for sign in (-1.0, 1.0):
        toe = -sign * np.arctan2(0.5 * baseline_mm, converge_at_mm)
        c, s = np.cos(toe), np.sin(toe)
        R_tracker_camera = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        T_tracker_camera = make_transform(R_tracker_camera, [sign * 0.5 * baseline_mm, 0, 0])
        cams.append(Camera(K, dist, (1280, 1024), invert_transform(T_tracker_camera)))
    return StereoRig(cams[0], cams[1])
