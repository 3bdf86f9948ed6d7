"""A simulated optical tracker: the two IR cameras render the reflective marker spheres.

Each sphere appears as a bright disc (retro-reflective: near-uniform brightness, anti-aliased
edge, slight optical blur) at the projection of its centre through the camera's distortion,
with radius ``f R / Z``. Sensor noise is Gaussian; markers can be fully or partly occluded (a
half-plane cuts the disc, as an instrument edge would); spurious reflections are random bright
blobs in one or both images.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from navigation.registration.stereo import Camera, StereoRig


@dataclass(frozen=True)
class ImageFaults:
    """What can go wrong in a frame.

    Attributes
    ----------
    hidden : set of (camera, marker) pairs
        Markers not visible in a camera (0 left, 1 right).
    half_hidden : set of (camera, marker) pairs
        Markers half covered by an edge.
    spurious : int
        Random bright reflections per image.
    """

    hidden: set = field(default_factory=set)
    half_hidden: set = field(default_factory=set)
    spurious: int = 0


def render_camera(
    cam: Camera,
    centers_tracker: np.ndarray,
    radius_mm: float,
    rng: np.random.Generator,
    cam_index: int = 0,
    faults: ImageFaults | None = None,
    noise_dn: float = 2.0,
) -> np.ndarray:
    """One 8-bit image of marker spheres (tracker frame centres, mm)."""
    faults = faults or ImageFaults()
    w, h = cam.size
    img = np.full((h, w), 6.0, dtype=np.float32)
    px = cam.project(centers_tracker)
    depth = cam.depth(centers_tracker)
    f = cam.K[0, 0]
    for k, (p, z) in enumerate(zip(px, depth, strict=True)):
        if z <= 0 or (cam_index, k) in faults.hidden:
            continue
        r = f * radius_mm / z
        x0, x1 = int(max(p[0] - r - 3, 0)), int(min(p[0] + r + 4, w))
        y0, y1 = int(max(p[1] - r - 3, 0)), int(min(p[1] + r + 4, h))
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        dx = xx - p[0]
        dy = yy - p[1]
        disc = np.clip(r + 0.5 - np.sqrt(dx**2 + dy**2), 0.0, 1.0)
        if (cam_index, k) in faults.half_hidden:
            disc *= dx > 0.3 * r
        img[y0:y1, x0:x1] = np.maximum(img[y0:y1, x0:x1], 230.0 * disc)
    for _ in range(faults.spurious):
        c = rng.uniform([20, 20], [w - 20, h - 20])
        axes = rng.uniform(2.0, 9.0, 2)
        cv2.ellipse(
            img,
            (int(c[0]), int(c[1])),
            (int(axes[0]), int(axes[1])),
            float(rng.uniform(0, 180)),
            0,
            360,
            float(rng.uniform(120, 255)),
            -1,
        )
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img += rng.normal(0.0, noise_dn, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def render_stereo(
    rig: StereoRig,
    centers_tracker: np.ndarray,
    radius_mm: float,
    rng: np.random.Generator,
    faults: ImageFaults | None = None,
    noise_dn: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Left and right images of the same markers."""
    return (
        render_camera(rig.left, centers_tracker, radius_mm, rng, 0, faults, noise_dn),
        render_camera(rig.right, centers_tracker, radius_mm, rng, 1, faults, noise_dn),
    )
