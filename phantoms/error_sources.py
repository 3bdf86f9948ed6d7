"""Every simulated error source of the operating room, each with its value and its source.

The study and the demo read one :class:`ErrorSources`; the report prints it
(:meth:`ErrorSources.table`). Plans are made on a segmented surface (the true cortex moved
along its normals by a smooth random field, :func:`segmented`) and graded on the true cortex.
The optical tracker's error is a
:class:`TrackerErrorModel`: a real tracker's error is mostly systematic (a smooth,
position-dependent field fixed for a set-up: the camera calibration's residual over the
measurement volume) plus random jitter, so averaging frames removes only the jitter.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from navigation.registration.paired_points import DEFAULT_FLE_MM
from navigation.registration.rigid import rigid_fit
from phantoms.as_built import UnmodeledErrors, scaled_unmodeled
from robot.transforms import transform_points

# Field spatial scale: the systematic error changes over about half a metre of the volume.
FIELD_WAVELENGTH_MM = 600.0
FIELD_TERMS = 6
SEGMENTATION_WAVELENGTH_MM = 20.0


@dataclass(frozen=True)
class ErrorSources:
    """The simulated world's error sources (mm, deg), each documented with its source.

    Attributes
    ----------
    tracker_systematic_mm : float
        RMS (3D) of the tracker's position-dependent systematic error field. With the jitter it
        gives the NDI Polaris Vega data sheet's volumetric accuracy: 0.12 mm RMS and 0.20 mm at
        95 % (Polaris Vega ST/XT, NDI 2020): sqrt(0.10^2 + 0.066^2) = 0.12 mm.
    tracker_jitter_mm : float
        RMS (3D) random error of one frame (Polaris Vega: ~0.07 mm RMS single-frame
        repeatability); averaged over ``frames``.
    frames : int
        Frames averaged per tracked pose (10 at 60 Hz).
    camera_rotation_deg, camera_focal_rel : float
        The image pipeline's camera-calibration error: the real right camera turned by this
        much from its calibrated pose, and both focal lengths off by this fraction, against
        the model the tracking pipeline triangulates with (a factory calibration's residual
        is of this order; together with the field it keeps the image pipeline near the data
        sheet's 0.12 mm).
    pointer_fle_mm : float
        RMS localisation error of a fiducial touched with the tracked pointer (Polaris Vicra
        class, docs/design.md section 8).
    ct_voxel_mm : float
        CT voxel size; the fiducial's CT localisation error is voxel/sqrt(12) per axis
        (uniform quantisation), 0.25 mm RMS in 3D at 0.5 mm voxels.
    segmentation_mm : float
        RMS error of the segmented bone surface the plan is made on (CT at 0.5 mm voxels: half
        a voxel), varying over ``SEGMENTATION_WAVELENGTH_MM``.
    skiving_mm_per_10deg : float
        Lateral slip of the drill tip at entry per 10 deg of cortex slope (drill skiving on
        sloped cortex; about 1 mm on 40 deg slopes, as reported for robot-guided drilling).
    skiving_deg_per_10deg : float
        The drill's tilt about the entry, downhill, per 10 deg of cortex slope: the bit skids
        within the tube's clearance and bends (a 0.1 mm radial clearance over an 80 mm tube
        allows 0.14 deg; with bending about 0.2 deg on 40 deg slopes).
    pointer_touch_mm : float
        RMS (3D) of the pointer's tip seated in a fiducial's divot against its centre; the
        study localises fiducials through the tracker model and the calibrated pointer with
        it (``pointer_fle_mm`` is then what the user states, not what is simulated).
    tube_mount_mm, tube_mount_deg : float
        RMS (3D) of the guide tube's seat in the tool holder against its design: machining
        and assembly tolerance (ISO 2768-m class parts: about 0.2 mm, 0.2 deg).
    robot_unmodeled_scale : float
        A factor on every unmodeled error of the preset (the sensitivity study's knob).
    tool_pivot_frames, tool_tube_frames : int
        Frames of the simulated pointer pivot and guide-tube calibrations (their error is what
        the tracker model gives them, not a set number).
    robot_unmodeled : str
        The as-built robot's unmodeled errors (``none``, ``typical``, ``paper-like``:
        :mod:`phantoms.as_built`).
    """

    tracker_systematic_mm: float = 0.10
    tracker_jitter_mm: float = 0.066
    frames: int = 10
    camera_rotation_deg: float = 0.002
    camera_focal_rel: float = 5e-5
    pointer_fle_mm: float = DEFAULT_FLE_MM
    ct_voxel_mm: float = 0.5
    segmentation_mm: float = 0.25
    skiving_mm_per_10deg: float = 0.25
    skiving_deg_per_10deg: float = 0.05
    pointer_touch_mm: float = 0.15
    tube_mount_mm: float = 0.2
    tube_mount_deg: float = 0.2
    tool_pivot_frames: int = 60
    tool_tube_frames: int = 12
    robot_unmodeled: str = "typical"
    robot_unmodeled_scale: float = 1.0

    def scaled(self, source: str, factor: float) -> ErrorSources:
        """These sources with one group (a key of :data:`SOURCE_GROUPS`) scaled by
        ``factor`` (the sensitivity study)."""
        if source not in SOURCE_GROUPS:
            raise ValueError(
                f"error source: expected one of {sorted(SOURCE_GROUPS)}, got {source!r}"
            )
        return replace(self, **{k: getattr(self, k) * factor for k in SOURCE_GROUPS[source]})

    @property
    def ct_fle_mm(self) -> float:
        """RMS (3D) CT localisation error of a fiducial: voxel/sqrt(12) per axis."""
        return float(self.ct_voxel_mm / np.sqrt(12.0) * np.sqrt(3.0))

    @property
    def registration_fle_mm(self) -> float:
        """The FLE a registration should state: pointer and CT localisation combined."""
        return float(np.hypot(self.pointer_fle_mm, self.ct_fle_mm))

    def to_dict(self) -> dict:
        return {**asdict(self), "ct_fle_mm": self.ct_fle_mm}

    def unmodeled(self) -> UnmodeledErrors:
        """The as-built robot's unmodeled errors these sources say: the preset
        ``robot_unmodeled`` scaled by ``robot_unmodeled_scale``."""
        return scaled_unmodeled(
            UnmodeledErrors.preset(self.robot_unmodeled), self.robot_unmodeled_scale
        )

    def table(self) -> list[tuple[str, str, str]]:
        """(name, value, source) rows for the report."""
        return [(f.name, str(getattr(self, f.name)), SOURCES[f.name]) for f in fields(self)]


SOURCES = {
    "tracker_systematic_mm": "NDI Polaris Vega data sheet: 0.12 mm RMS, 0.20 mm 95 % over the "
    "volume, with the jitter; systematic part of it",
    "tracker_jitter_mm": "Polaris Vega single-frame repeatability, ~0.07 mm RMS",
    "frames": "frames averaged per tracked pose (10 at 60 Hz)",
    "camera_rotation_deg": "image pipeline: right camera's pose against its calibration",
    "camera_focal_rel": "image pipeline: focal lengths against their calibration",
    "pointer_fle_mm": "tracked-pointer fiducial localisation, Polaris Vicra class "
    "(docs/design.md section 8)",
    "ct_voxel_mm": "CT voxel; fiducial CT localisation voxel/sqrt(12) per axis",
    "segmentation_mm": "segmented bone surface error, half a 0.5 mm voxel",
    "skiving_mm_per_10deg": "drill skiving on sloped cortex, ~1 mm at 40 deg",
    "skiving_deg_per_10deg": "the drill's tilt about the entry as it skids, within the tube's "
    "clearance and the bit's bending, ~0.2 deg at 40 deg",
    "pointer_touch_mm": "pointer tip seated in a fiducial's divot; fiducials are localised "
    "through the tracker model and the calibrated pointer",
    "tube_mount_mm": "guide tube's seat in the tool holder, ISO 2768-m class",
    "tube_mount_deg": "guide tube's seat in the tool holder, ISO 2768-m class",
    "robot_unmodeled_scale": "factor on the unmodeled errors' preset (sensitivity study)",
    "tool_pivot_frames": "frames of the pointer's pivot calibration",
    "tool_tube_frames": "frames of the guide-tube calibration (pointer slid down the tube)",
    "robot_unmodeled": "as-built robot's unmodeled errors (phantoms.as_built)",
}


# The sensitivity study's error sources: each a group of ErrorSources fields scaled together.
SOURCE_GROUPS = {
    "optical tracker": ("tracker_systematic_mm", "tracker_jitter_mm"),
    "fiducial localisation": ("pointer_touch_mm", "ct_voxel_mm"),
    "segmentation": ("segmentation_mm",),
    "skiving": ("skiving_mm_per_10deg", "skiving_deg_per_10deg"),
    "robot unmodeled": ("robot_unmodeled_scale",),
    "tube mounting": ("tube_mount_mm", "tube_mount_deg"),
}


@dataclass(frozen=True)
class TrackerErrorModel:
    """One tracker set-up's error: a smooth systematic field plus random jitter.

    The field is a sum of ``FIELD_TERMS`` plane waves of about ``FIELD_WAVELENGTH_MM`` in random
    directions with random phases and vector amplitudes, scaled to the stated RMS over the
    volume; it depends on where in the tracker's volume a marker is, not on time.
    """

    wave_vectors: np.ndarray  # (K, 3) rad/mm
    phases: np.ndarray  # (K,)
    amplitudes: np.ndarray  # (K, 3) mm
    jitter_mm: float

    @classmethod
    def sample(
        cls, rng: np.random.Generator, sources: ErrorSources | None = None
    ) -> TrackerErrorModel:
        s = sources or ErrorSources()
        k = rng.normal(size=(FIELD_TERMS, 3))
        k *= (2 * np.pi / FIELD_WAVELENGTH_MM) / np.linalg.norm(k, axis=1, keepdims=True)
        amp = rng.normal(size=(FIELD_TERMS, 3))
        # RMS of sum_k a_k sin(.) over random positions: sqrt(sum |a_k|^2 / 2).
        amp *= s.tracker_systematic_mm / np.sqrt(np.sum(amp**2) / 2.0)
        return cls(k, rng.uniform(0, 2 * np.pi, FIELD_TERMS), amp, s.tracker_jitter_mm)

    def systematic(self, points_tracker: np.ndarray) -> np.ndarray:
        """The systematic displacement (N, 3) at points in the tracker frame, mm."""
        phase = np.asarray(points_tracker, float) @ self.wave_vectors.T + self.phases
        return np.sin(phase) @ self.amplitudes

    def seen(
        self, points_tracker: np.ndarray, rng: np.random.Generator, frames: int = 1
    ) -> np.ndarray:
        """Marker positions as the tracker reports them, averaged over ``frames`` frames."""
        p = np.asarray(points_tracker, float)
        jitter = rng.normal(0.0, self.jitter_mm / np.sqrt(3.0 * frames), p.shape)
        return p + self.systematic(p) + jitter

    def pose(
        self,
        T_tracker_body: np.ndarray,
        geometry: np.ndarray,
        rng: np.random.Generator,
        frames: int,
    ) -> np.ndarray:
        """A tracked pose: the body's markers as seen, the pose re-fitted (mm)."""
        seen = self.seen(transform_points(T_tracker_body, geometry), rng, frames)
        return rigid_fit(geometry, seen).T


def skived(
    scene, entry_ct: np.ndarray, axis_ct: np.ndarray, sources: ErrorSources
) -> tuple[np.ndarray, np.ndarray]:
    """Where the drill really enters and goes: on cortex sloped against the drill, the tip
    slides downhill before it bites, ``skiving_mm_per_10deg`` per 10 deg of slope, and the
    drill tilts about the entry toward the same side, ``skiving_deg_per_10deg`` per 10 deg
    (open3d's closest point and its triangle's normal give the slope at the entry).

    Returns
    -------
    (3,) ndarray, (3,) ndarray
        The entry and the unit axis (ct, mm).
    """
    import open3d as o3d

    hit = scene.compute_closest_points(o3d.core.Tensor(np.asarray(entry_ct, np.float32)[None]))
    normal = hit["primitive_normals"].numpy()[0].astype(float)
    d = np.asarray(axis_ct, float)
    slope = float(np.degrees(np.arccos(np.clip(abs(normal @ d), -1.0, 1.0))))
    downhill = normal - (normal @ d) * d  # across the drill, along the surface's tilt
    n = np.linalg.norm(downhill)
    if n < 1e-9:
        return np.asarray(entry_ct, float), d
    side = downhill / n
    tilt = np.deg2rad(sources.skiving_deg_per_10deg * slope / 10.0)
    axis = np.cos(tilt) * d + np.sin(tilt) * side
    return entry_ct + sources.skiving_mm_per_10deg * slope / 10.0 * side, axis / np.linalg.norm(
        axis
    )


def segmented(mesh, rng: np.random.Generator, rms_mm: float):
    """A segmentation of a bone surface: each vertex moved along its normal by a smooth random
    field (plane waves of about ``SEGMENTATION_WAVELENGTH_MM``) of RMS ``rms_mm``; the
    topology, so the closed surface, is kept."""
    out = mesh.copy()
    if rms_mm <= 0:
        return out
    k = rng.normal(size=(FIELD_TERMS, 3))
    k *= (2 * np.pi / SEGMENTATION_WAVELENGTH_MM) / np.linalg.norm(k, axis=1, keepdims=True)
    a = rng.normal(size=FIELD_TERMS)
    a *= rms_mm / np.sqrt(np.sum(a**2) / 2.0)
    v = np.asarray(mesh.vertices, float)
    f = np.sin(v @ k.T + rng.uniform(0, 2 * np.pi, FIELD_TERMS)) @ a
    out.vertices = v + f[:, None] * np.asarray(mesh.vertex_normals, float)
    return out


def miscalibrated(rig, rng: np.random.Generator, sources: ErrorSources):
    """The real cameras of a rig whose model is ``rig``: the right camera turned by
    ``camera_rotation_deg`` about a random axis, both focal lengths off by
    ``camera_focal_rel`` (random signs). Render with this, triangulate with ``rig``."""
    from dataclasses import replace

    from robot.transforms import make_transform

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(np.deg2rad(sources.camera_rotation_deg) * axis).as_matrix()

    def focal(cam):
        K = cam.K.copy()
        K[0, 0] *= 1.0 + sources.camera_focal_rel * rng.choice([-1.0, 1.0])
        K[1, 1] *= 1.0 + sources.camera_focal_rel * rng.choice([-1.0, 1.0])
        return replace(cam, K=K)

    right = focal(rig.right)
    right = replace(right, T_camera_tracker=make_transform(R, np.zeros(3)) @ right.T_camera_tracker)
    return replace(rig, left=focal(rig.left), right=right)
