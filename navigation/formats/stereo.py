"""``stereo-camera/1``: the optical tracker's two calibrated cameras (``left``, ``right``: ``K``,
OpenCV ``distortion`` (k1, k2, p1, p2, k3), ``size_px``, ``T_camera_tracker``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import numbers, read_json, required, write_json
from navigation.formats import STEREO_CAMERA
from navigation.formats.fields import rigid_matrix
from navigation.registration.stereo import Camera, StereoRig


def rig_to_dict(rig: StereoRig) -> dict:
    """The ``stereo-camera/1`` JSON object."""

    def cam(c: Camera) -> dict:
        return {
            "K": c.K.tolist(),
            "distortion": c.dist.tolist(),
            "size_px": list(c.size),
            "T_camera_tracker": c.T_camera_tracker.tolist(),
        }

    return {"format": STEREO_CAMERA, "left": cam(rig.left), "right": cam(rig.right)}


def save_rig(rig: StereoRig, path: str | Path) -> Path:
    """Write a ``stereo-camera/1`` file atomically."""
    return write_json(path, rig_to_dict(rig))


def load_rig(path: str | Path) -> StereoRig:
    """Read a ``stereo-camera/1`` file."""
    source = str(path)
    data = read_json(path, (STEREO_CAMERA,))

    def cam(name: str) -> Camera:
        block = required(data, name, source)
        K = numbers(required(block, "K", source, f"{name}."), (3, 3), source, f"{name}.K")
        size = numbers(
            required(block, "size_px", source, f"{name}."), (2,), source, f"{name}.size_px"
        )
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
            raise InputError(
                source, f"{name}.K", "intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]], fx, fy > 0"
            )
        if not (np.all(size >= 1) and np.all(size == np.round(size))):
            raise InputError(source, f"{name}.size_px", "a width and height in pixels", str(size))
        dist = numbers(
            required(block, "distortion", source, f"{name}."), (5,), source, f"{name}.distortion"
        )
        T = rigid_matrix(block, "T_camera_tracker", source, f"{name}.")
        return Camera(K, dist, (int(size[0]), int(size[1])), T)

    return StereoRig(cam("left"), cam("right"))
