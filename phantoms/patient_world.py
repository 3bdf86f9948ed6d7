"""The patient the validation projector (:mod:`phantoms.xray_sim`) images, as meshes: the
phantom's vertebrae (and their neighbours) in a torso of muscle, a fat layer and skin, air behind
the back, the table's carbon-fibre top under the chest; post-operative pedicle screws as
threaded meshes with polyaxial heads. And the CT a spine protocol would reconstruct of it (a
small field about the levels: the torso runs beyond it on every side), for the registration
under test.

Every mesh is closed; the torso's shells nest (skin outside fat outside muscle), each vertebra's
inner surface lies in its outer, and the bone, screws and table lie inside the muscle or outside
the skin: the projector takes each material's path as the difference of nested meshes' chords.
All in the phantom's ct frame (LPS, mm): +x left, +y posterior, +z cranial; the patient prone,
the back up (+y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from common.geometry import perpendicular_basis
from phantoms.ct import PhantomCT, Scanner, bone_fractions
from phantoms.volumes import voxel_affine
from phantoms.xray_materials import hounsfield
from robot.transforms import make_transform

SHELL_MATERIALS = ("skin", "adipose", "muscle")  # outermost first


@dataclass(frozen=True)
class Torso:
    """The body about the spine (mm): an elliptic cylinder (half-width along x, half-depth along
    y, centred at ``centre_y``) running ``length`` along z about ``centre_z``; skin and a
    subcutaneous fat layer inside its surface; the table's top (carbon fibre) ``table_gap``
    below the anterior skin."""

    half_width: float = 150.0
    half_depth: float = 110.0
    centre_y: float = -15.0
    centre_z: float = 0.0
    length: float = 420.0
    skin_mm: float = 2.0
    fat_mm: float = 15.0
    table_mm: float = 3.0
    table_gap: float = 2.0
    sections: int = 256

    def shells(self) -> list[tuple[float, float]]:
        """Half-axes (a, b) of the outer surface of skin, fat and muscle, outermost first."""
        t = (0.0, self.skin_mm, self.skin_mm + self.fat_mm)
        return [(self.half_width - d, self.half_depth - d) for d in t]


@dataclass(frozen=True)
class World:
    """What the X-ray meets: the torso's shells (outermost first, materials
    ``SHELL_MATERIALS``), vertebrae (name, outer, inner), the table's top, the screws
    (titanium), all closed meshes in ct."""

    shells: tuple[trimesh.Trimesh, ...]
    vertebrae: tuple[tuple[str, trimesh.Trimesh, trimesh.Trimesh], ...]
    table: trimesh.Trimesh | None = None
    screws: tuple[trimesh.Trimesh, ...] = ()

    def with_screws(self, screws: list[trimesh.Trimesh]) -> World:
        return World(self.shells, self.vertebrae, self.table, tuple(screws))


def elliptic_cylinder(a: float, b: float, length: float, centre: np.ndarray, sections: int):
    """A closed elliptic cylinder (half-axes ``a`` along x, ``b`` along y, ``length`` along z)."""
    m = trimesh.creation.cylinder(radius=1.0, height=length, sections=sections)
    m.apply_transform(np.diag([a, b, 1.0, 1.0]))
    m.apply_translation(centre)
    return m


def patient_world(levels: list[tuple[str, trimesh.Trimesh, trimesh.Trimesh]], torso=Torso()):
    """The vertebrae (name, outer, inner; ct) in the torso, on the table."""
    centre = np.array([0.0, torso.centre_y, torso.centre_z])
    shells = tuple(
        elliptic_cylinder(a, b, torso.length, centre, torso.sections) for a, b in torso.shells()
    )
    top = torso.centre_y - torso.half_depth - torso.table_gap
    table = trimesh.creation.box([2 * torso.half_width + 100.0, torso.table_mm, torso.length])
    table.apply_translation([0.0, top - torso.table_mm / 2, torso.centre_z])
    return World(shells, tuple(levels), table)


def thread_radius(z: np.ndarray, theta: np.ndarray, major: float, depth: float, pitch: float):
    """The threaded shank's radius at axial ``z`` and angle ``theta`` (broadcast, mm / rad): a
    single-start helical thread of triangular profile from the core (``major - depth``) to the
    crest (``major``)."""
    s = np.mod(z - pitch * theta / (2 * np.pi), pitch) / pitch  # 0..1 along one pitch
    return major - depth + depth * (1.0 - np.abs(2.0 * s - 1.0))


def shank_volume(length: float, major: float, depth: float) -> float:
    """The threaded shank's exact volume (mm^3, no taper, no head): ``pi L <r^2>`` with the
    triangular profile's mean square radius ``(R^3 - r^3) / (3 (R - r))``."""
    r = major - depth
    return float(np.pi * length * (major**3 - r**3) / (3.0 * depth))


def _profile(z: np.ndarray, theta: np.ndarray, screw: ScrewShape, length: float, radius: float):
    """Radius (Z, T) of the screw's surface of revolution (head for z < 0, shank 0..length)."""
    r = thread_radius(z[:, None], theta[None, :], radius, screw.thread_depth_mm, screw.pitch_mm)
    if screw.taper_mm > 0:  # the tip: the radius falls to a third over the last taper_mm
        r *= np.clip(
            1.0 - (z[:, None] - (length - screw.taper_mm)) / (1.5 * screw.taper_mm), 0.3, 1
        )
    if screw.head:
        tulip, neck = screw.tulip_radius_mm, 0.6 * (radius - screw.thread_depth_mm)
        head = np.where(z < -5.0, tulip, neck + (tulip - neck) * np.clip(-(z + 1.0) / 4.0, 0, 1))
        r = np.where(z[:, None] < 0.0, head[:, None], r)
    return r


@dataclass(frozen=True)
class ScrewShape:
    """A pedicle screw's form beyond its catalogue size: thread pitch and depth, the tip's
    taper, and the polyaxial head (the tulip, solid: the rod's seat, no rod) behind the entry."""

    pitch_mm: float = 2.75
    thread_depth_mm: float = 0.9
    taper_mm: float = 5.0
    head: bool = True
    tulip_radius_mm: float = 5.5
    tulip_length_mm: float = 16.0
    sections: int = 64
    rings_per_pitch: int = 16


def threaded_screw(
    head_ct: np.ndarray, tip_ct: np.ndarray, diameter_mm: float, shape: ScrewShape = ScrewShape()
) -> trimesh.Trimesh:
    """A closed mesh of a threaded screw whose shank runs from ``head_ct`` (where it leaves the
    head: the screw's entry) to ``tip_ct`` (ct, mm), crest diameter ``diameter_mm``, the head
    behind ``head_ct``: a surface of revolution with a helical radius, closed by two fans."""
    head_ct, tip_ct = np.asarray(head_ct, float), np.asarray(tip_ct, float)
    length = float(np.linalg.norm(tip_ct - head_ct))
    w = (tip_ct - head_ct) / length
    z0 = -shape.tulip_length_mm if shape.head else 0.0
    n_z = int(np.ceil((length - z0) / shape.pitch_mm * shape.rings_per_pitch)) + 1
    z = np.linspace(z0, length, n_z)
    theta = np.linspace(0.0, 2 * np.pi, shape.sections, endpoint=False)
    r = _profile(z, theta, shape, length, diameter_mm / 2.0)
    ring = np.stack([np.cos(theta), np.sin(theta)], -1)  # (T, 2)
    xy = r[..., None] * ring[None]  # (Z, T, 2)
    verts = np.concatenate([xy, np.broadcast_to(z[:, None, None], (n_z, len(theta), 1))], -1)
    verts = np.vstack([verts.reshape(-1, 3), [[0.0, 0.0, z[0]], [0.0, 0.0, z[-1]]]])
    T = len(theta)
    k, j = np.meshgrid(np.arange(n_z - 1), np.arange(T), indexing="ij")
    a, b = k * T + j, k * T + (j + 1) % T
    c, d = a + T, b + T
    faces = [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    bottom, top = n_z * T, n_z * T + 1
    jj = np.arange(T)
    faces.append(np.stack([np.full(T, bottom), (jj + 1) % T, jj], -1))
    faces.append(np.stack([np.full(T, top), (n_z - 1) * T + jj, (n_z - 1) * T + (jj + 1) % T], -1))
    mesh = trimesh.Trimesh(verts, np.vstack(faces), process=True)
    u, v = perpendicular_basis(w)
    mesh.apply_transform(make_transform(np.column_stack([u, v, w]), head_ct))
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _shell_distance(x: np.ndarray, y: np.ndarray, a: float, b: float, cy: float) -> np.ndarray:
    """Signed distance (X, Y; mm, negative inside) to an ellipse (half-axes a, b, centre
    (0, cy)), to first order: ``(rho - 1) / |grad rho|``."""
    X, Y = np.meshgrid(x, y - cy, indexing="ij")
    rho = np.sqrt((X / a) ** 2 + (Y / b) ** 2)
    grad = np.sqrt((X / a**2) ** 2 + (Y / b**2) ** 2) / np.maximum(rho, 1e-9)
    return (rho - 1.0) / np.maximum(grad, 1e-9)


def patient_ct(
    world: World,
    torso: Torso,
    lo_lps: np.ndarray,
    hi_lps: np.ndarray,
    rng: np.random.Generator,
    scanner: Scanner | None = None,
) -> PhantomCT:
    """The CT of the world over the box ``[lo, hi]`` (ct, mm) at the scanner's voxel: each
    voxel's materials by volume fraction (the shells analytically, the bone from the meshes'
    distances), their HU at a CT's effective energy, the scanner's blur and noise. The screws
    are left out (a pre-operative CT). Labels: each vertebra's VerSe number where its outer
    surface holds the voxel's centre."""
    from navigation.planning.labelmap import LABEL_SCHEMES

    scanner = scanner or Scanner()
    v = scanner.voxel_mm
    lo = np.asarray(lo_lps, float)
    shape = tuple(int(n) for n in np.ceil((np.asarray(hi_lps) - lo) / v) + 1)
    x, y = (lo[k] + v * np.arange(shape[k]) for k in (0, 1))
    hu2 = np.full(shape[:2], scanner.air_hu, np.float32)
    prev = scanner.air_hu
    for (a, b), material in zip(torso.shells(), SHELL_MATERIALS, strict=True):
        f = np.clip(0.5 - _shell_distance(x, y, a, b, torso.centre_y) / v, 0.0, 1.0)
        value = hounsfield(material)
        hu2 += f * (value - prev)
        prev = value
    hu = np.repeat(hu2[:, :, None], shape[2], axis=2)
    labels = np.zeros(shape, np.int16)
    cortical, cancellous = hounsfield("cortical"), hounsfield("cancellous")
    for name, outer, inner in world.vertebrae:
        box_o, f_o, within = bone_fractions(outer, inner, lo, shape, v)
        if any(s.stop <= s.start for s in box_o):
            continue  # outside the field
        hu[box_o] = hu[box_o] * (1.0 - f_o) + (f_o - within) * cortical + within * cancellous
        labels[box_o][f_o >= 0.5] = LABEL_SCHEMES["verse"][name]
    hu = ndimage.gaussian_filter(hu, scanner.psf_mm / v)
    hu += rng.normal(0.0, scanner.noise_hu, shape).astype(np.float32)
    hu_i16 = np.clip(np.rint(hu), -1024, 3071).astype(np.int16)
    affine = voxel_affine(lo, lo + v * (np.array(shape) - 1), v, "lps")
    return PhantomCT(hu_i16, labels, affine)
