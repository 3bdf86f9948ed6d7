"""``stereo-camera/1``: the optical tracker's two calibrated cameras (``left``, ``right``: ``K``,
OpenCV ``distortion`` (k1, k2, p1, p2, k3), ``size_px``, ``T_camera_tracker``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import read_json, write_json
from navigation.formats import STEREO_CAMERA
from navigation.stereo import Camera, StereoRig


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
    data = read_json(path, (STEREO_CAMERA,))

    def cam(block: dict, name: str) -> Camera:
        try:
            K = np.array(block["K"], dtype=float)
            dist = np.array(block["distortion"], dtype=float)
            size = tuple(int(v) for v in block["size_px"])
            T = np.array(block["T_camera_tracker"], dtype=float)
        except (KeyError, TypeError, ValueError):
            raise InputError(
                str(path), name, "K, distortion, size_px, T_camera_tracker", "missing or malformed"
            ) from None
        if K.shape != (3, 3) or dist.shape != (5,) or T.shape != (4, 4) or len(size) != 2:
            raise InputError(str(path), name, "K 3x3, distortion 5, size 2, T 4x4", "wrong shape")
        return Camera(K, dist, size, T)

    return StereoRig(cam(data.get("left", {}), "left"), cam(data.get("right", {}), "right"))
