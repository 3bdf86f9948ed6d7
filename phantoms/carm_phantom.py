"""A simulated tracked C-arm (issue 35): its as-built geometry (source and detector where they
truly are against the marker array fixed to it, which its design only approximates), the bead
phantom it is calibrated with and that phantom's shots, and a tracked shot of a patient, whose
``P`` comes from a calibration and the tracker's poses of the C-arm's marker and the reference
(their errors included), while the image is taken by the C-arm as built.

Frames: ``carm`` is :mod:`navigation.imaging.carm`'s (origin at the source, z toward the detector);
``marker`` the C-arm's marker array, mounted on the detector housing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from navigation.imaging.carm import (
    CArm,
    Shot,
    attenuation,
    fluoroscope,
    projection,
    render_drr,
    shot_at,
)
from navigation.imaging.carm_calibration import BeadPhantom, CArmCalibration, tracked_projection
from phantoms.error_sources import TrackerErrorModel
from phantoms.markers import REF_MARKERS_MM
from robot.transforms import invert_transform, make_transform, transform_points

# The C-arm's marker array (marker frame, mm; a seeded search: every distance at least 2 mm
# from the others and from the reference's and the robot's arrays' distances).
CARM_MARKERS_MM = ((0.0, 0.0, 0.0), (0.0, -48.0, 90.0), (0.0, 22.0, 117.0), (0.0, -59.0, 39.0))
# The design: the marker beside the detector, 20 mm behind its face, turned to face the room.
NOMINAL_T_CARM_MARKER = make_transform(
    Rotation.from_euler("xyz", [90.0, 0.0, 30.0], degrees=True).as_matrix(), [185.0, 0.0, 1020.0]
)
# The bead phantom (in the nominal C-arm frame, then fixed to the marker): plane A 30 mm in
# front of the detector, 9 x 9 beads of 2 mm at 22 mm; plane B 180 mm in front, 8 x 8 beads of
# 3 mm at the pitch that projects as A's, offset half a pitch (each B bead at the centre of
# four A beads: no two shadows meet); 6 mm acrylic plates.
PLANES_MM = ((970.0, 9, 22.0, 2.0), (820.0, 8, 22.0 * 820.0 / 970.0, 3.0))
PLATE_MM = 6.0
MU_BEAD_PER_MM = 0.3  # steel at ~70 keV
MU_ACRYLIC_PER_MM = 0.023
PHOTONS = 20000.0
BLUR_PX = 0.6  # the detector's point spread (Gaussian sigma)


@dataclass(frozen=True)
class AsBuiltCArm:
    """Where a C-arm's source and detector truly are: focal length (px), principal point (2,)
    px, ``T_carm_marker`` (4, 4), on a detector of ``pixels`` a side of ``pixel_mm``."""

    focal_px: float
    principal_px: np.ndarray
    T_carm_marker: np.ndarray
    pixel_mm: float = CArm().pixel_mm
    pixels: int = CArm().pixels

    @property
    def sid_mm(self) -> float:
        return self.focal_px * self.pixel_mm

    def P_marker(self) -> np.ndarray:
        u0, v0 = self.principal_px
        K = np.array([[self.focal_px, 0, u0], [0, self.focal_px, v0], [0, 0, 1.0]])
        return K @ self.T_carm_marker[:3]


def nominal_carm() -> AsBuiltCArm:
    """The C-arm as designed (:class:`navigation.imaging.carm.CArm`'s SID, the detector's
    centre)."""
    c = CArm()
    centre = (c.pixels - 1) / 2.0
    return AsBuiltCArm(c.sid_mm / c.pixel_mm, np.array([centre, centre]), NOMINAL_T_CARM_MARKER)


def ideal_unit(pixels: int) -> AsBuiltCArm:
    """The C-arm as designed, its detector read out at ``pixels`` a side."""
    c = CArm(pixels=pixels)
    centre = (pixels - 1) / 2.0
    return AsBuiltCArm(
        c.sid_mm / c.pixel_mm, np.array([centre, centre]), NOMINAL_T_CARM_MARKER, c.pixel_mm, pixels
    )


def as_built_carm(
    rng: np.random.Generator,
    mm: float = 1.0,
    deg: float = 0.3,
    sid_mm: float = 5.0,
    px: float = 4.0,
) -> AsBuiltCArm:
    """A C-arm as built: the source and detector ``mm`` / ``deg`` RMS (per axis, turned about
    the detector's centre) off the design against the marker, the SID ``sid_mm`` RMS off, the
    principal point ``px`` RMS."""
    nominal = nominal_carm()
    # Turned about the detector's centre (the phantom and the marker are on its housing).
    R = Rotation.from_rotvec(np.radians(rng.normal(0.0, deg, 3))).as_matrix()
    centre = np.array([0.0, 0.0, nominal.sid_mm])
    off = make_transform(R, centre - R @ centre + rng.normal(0.0, mm, 3))
    focal = (nominal.sid_mm + rng.normal(0.0, sid_mm)) / nominal.pixel_mm
    return AsBuiltCArm(
        focal, nominal.principal_px + rng.normal(0.0, px, 2), off @ NOMINAL_T_CARM_MARKER
    )


# The simulated C-arm the command line takes its shots with (one unit, as built).
SIMULATED_UNIT_SEED = 35


def simulated_unit() -> AsBuiltCArm:
    """The command line's simulated C-arm (one as-built unit, always the same)."""
    return as_built_carm(np.random.default_rng(SIMULATED_UNIT_SEED))


def bead_phantom(hidden: tuple[str, ...] = ()) -> BeadPhantom:
    """The calibration phantom's beads in the marker's frame (less any ``hidden``)."""
    centres, diameters, names = [], [], []
    for plane, (z, n, pitch, diameter) in zip("AB", PLANES_MM, strict=True):
        offsets = (np.arange(n) - (n - 1) / 2.0) * pitch
        for i, y in enumerate(offsets):
            for j, x in enumerate(offsets):
                name = f"{plane}{i + 1}-{j + 1}"
                if name not in hidden:
                    centres.append((x, y, z))
                    diameters.append(diameter)
                    names.append(name)
    marker = transform_points(invert_transform(NOMINAL_T_CARM_MARKER), np.array(centres))
    return BeadPhantom(marker, np.array(diameters), tuple(names))


MACHINING_MM = 0.05  # a bead's place in the phantom against its drawing, RMS per axis


def as_machined(
    phantom: BeadPhantom, rng: np.random.Generator, mm: float = MACHINING_MM
) -> BeadPhantom:
    """The phantom as made: each bead ``mm`` RMS per axis off where its file puts it."""
    moved = phantom.centres_marker + rng.normal(0.0, mm, phantom.centres_marker.shape)
    return BeadPhantom(moved, phantom.diameters_mm, phantom.names)


def phantom_shot(
    carm: AsBuiltCArm, phantom: BeadPhantom, rng: np.random.Generator, photons: float = PHOTONS
) -> np.ndarray:
    """A shot's line integrals (pixels, pixels) of the bead phantom by the C-arm as built:
    the plates (slabs along the phantom's planes) and each bead's exact chord, sampled 4 x 4
    per pixel over its shadow; the detector's blur and quantum noise."""
    n, f, (u0, v0) = carm.pixels, carm.focal_px, carm.principal_px
    R = carm.T_carm_marker[:3, :3]
    normal = R @ (invert_transform(NOMINAL_T_CARM_MARKER)[:3, :3] @ [0.0, 0.0, 1.0])
    uu, vv = np.meshgrid(np.arange(n) - u0, np.arange(n) - v0)
    rays = np.stack([uu / f, vv / f, np.ones_like(uu)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    image = 2 * PLATE_MM * MU_ACRYLIC_PER_MM / np.abs(rays @ normal)
    beads = transform_points(carm.T_carm_marker, phantom.centres_marker)
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    for c, d in zip(beads, phantom.diameters_mm, strict=True):
        r = d / 2.0
        u, v = f * c[:2] / c[2] + (u0, v0)
        half = int(np.ceil(f * r / c[2])) + 2
        i0, j0 = max(0, int(v) - half), max(0, int(u) - half)
        rows, cols = (
            np.arange(i0, min(n, int(v) + half + 1)),
            np.arange(j0, min(n, int(u) + half + 1)),
        )
        su = (cols[:, None] + sub).ravel() - u0
        sv = (rows[:, None] + sub).ravel() - v0
        gu, gv = np.meshgrid(su, sv)
        d_ = np.stack([gu / f, gv / f, np.ones_like(gu)], -1)
        d_ /= np.linalg.norm(d_, axis=-1, keepdims=True)
        along = d_ @ c
        miss = c @ c - along**2
        chord = 2.0 * np.sqrt(np.clip(r * r - miss, 0.0, None))
        block = chord.reshape(len(rows), 4, len(cols), 4).mean(axis=(1, 3))
        image[np.ix_(rows, cols)] += MU_BEAD_PER_MM * block
    return fluoroscope(ndimage.gaussian_filter(image, BLUR_PX), photons, rng)


@dataclass(frozen=True)
class TrackedCArm:
    """A tracked C-arm in the room: as built, its calibration (None: P from the truth, as a
    perfect calibration and tracker give it), the tracker's error, ``T_tracker_ref``."""

    carm: AsBuiltCArm
    calibration: CArmCalibration | None
    tracker: TrackerErrorModel | None
    T_tracker_ref: np.ndarray
    frames: int = 10


def tracked_patient_shot(
    room: TrackedCArm,
    hu: np.ndarray,
    affine: np.ndarray,
    T_ref_ct: np.ndarray,
    view: str,
    isocentre_ct: np.ndarray,
    rng: np.random.Generator,
    screws: list = (),
    photons: float = PHOTONS,
) -> tuple[np.ndarray, np.ndarray, Shot]:
    """A tracked C-arm's shot of the patient (truly at ``T_ref_ct``): the line integrals
    (pixels, pixels) the C-arm as built takes, the ``P`` (3, 4) from ref it records (from the
    calibration and the tracked poses of its marker and the reference, each re-fitted from
    markers as the tracker sees them, ``frames`` averaged), and the true shot (ct)."""
    carm = room.carm
    true_carm = CArm(
        sid_mm=carm.sid_mm, detector_mm=carm.pixel_mm * carm.pixels, pixels=carm.pixels
    )
    T_ct_carm = shot_at(true_carm, view, isocentre_ct).T_ct_carm
    shot = Shot(true_carm, projection(true_carm, T_ct_carm), T_ct_carm, view)
    L = render_drr(attenuation(hu), affine, shot, list(screws))
    # The principal point off the detector's centre: the image shifted on the detector.
    centre = (carm.pixels - 1) / 2.0
    L = ndimage.shift(
        L, (carm.principal_px[1] - centre, carm.principal_px[0] - centre), order=1, mode="nearest"
    )
    L = fluoroscope(L, photons, rng)
    P, P_true = tracked_projections(room, T_ref_ct @ T_ct_carm, rng)
    return L, P, Shot(true_carm, P_true @ T_ref_ct, T_ct_carm, view)


def tracked_projections(
    room: TrackedCArm, T_ref_carm: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The ``P`` (3, 4) from ref a tracked C-arm at ``T_ref_carm`` (4, 4, as built) records
    (its calibration and the tracked poses of its marker and the reference; with no
    calibration, the truth) and the true one."""
    carm = room.carm
    T_tracker_marker = room.T_tracker_ref @ T_ref_carm @ carm.T_carm_marker
    P_true = carm.P_marker() @ invert_transform(T_tracker_marker) @ room.T_tracker_ref
    if room.calibration is None:
        return P_true, P_true
    geometry, ref = np.array(CARM_MARKERS_MM), np.array(REF_MARKERS_MM)
    seen_marker = room.tracker.pose(T_tracker_marker, geometry, rng, room.frames)
    seen_ref = room.tracker.pose(room.T_tracker_ref, ref, rng, room.frames)
    return tracked_projection(room.calibration, seen_marker, seen_ref), P_true
