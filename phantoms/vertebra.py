"""A synthetic porcine thoracolumbar vertebra (T10-T15, L1-L6) built from signed distance
functions.

Frame (vertebra-local, LPS like the CT): +x the animal's left, +y posterior, +z cranial; the
origin at the centre of the vertebral body.

Each level's dimensions are the porcine reference of :mod:`phantoms.porcine_morphometry`
(Busscher et al. 2010, Dath et al. 2007: body, pedicles, canal, transverse pedicle angle, facet
orientation, processes) with seeded variation inside one published standard deviation. The
parts: a vertebral body with a concave waist and flat end plates; two pedicles; the lamina;
superior and inferior articular processes whose facets meet the neighbour's across a joint gap
(:func:`facet_joints`; the spine sets the inferior facets against the next level's superior
ones, :mod:`phantoms.facets`); transverse processes (long and flat in the lumbar spine, short
and turned dorsally in the thorax); a tall spinous process tilted caudally; a cortical shell of
1.25 mm over cancellous bone (the inner surface is the outer SDF offset inward by that
thickness). Ribs are not modelled: the phantom is a spine dissected free of them, as porcine
specimens for screw testing are.

Meshes are marching cubes (scikit-image) of the SDF sampled at 0.5 mm or finer, in mm.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from phantoms import sdf
from phantoms.porcine_morphometry import LUMBAR, PORCINE_LEVELS, morphometry

LEVELS = PORCINE_LEVELS
DEFAULT_LEVELS = LUMBAR  # what ``spine-nav phantom`` builds unless told
CORTEX_MM = 1.25
BLEND_MM = 2.0
DISC_MM = 4.0  # intervertebral disc height; the facet joints lie at its mid-plane
FACET_GAP_MM = 1.5  # facet joint space (cartilage and synovial gap), about 1-2 mm
FACET_THICKNESS_MM = 3.5  # an articular process's thickness across its facet
FACET_WIDTH_MM = 8.0  # a facet's width in the axial plane
FACET_REACH_MM = 3.5  # how far a process reaches past the joint's mid-plane
END_PLATE_INSET_MM = 1.5  # end plates are measured this far inside the end plate
# Table fields that vary within the published spread; the rest are fixed per level.
_NOT_VARIED = (
    "cortex",
    "waist",
    "pedicle_asymmetry_mm",
    "medial_asymmetry_deg",
    "facet_angle_deg",
    "inferior_facet_angle_deg",
    "tp_dorsal_deg",
    "facet_gap_mm",
    "iap_shift_left_mm",
    "iap_shift_right_mm",
)


@dataclass(frozen=True)
class VertebraDims:
    """Dimensions of one vertebra, mm and deg (see the module docstring for sources)."""

    body_half_width: float
    body_half_depth: float
    body_half_height: float
    waist: float
    canal_half_width: float
    canal_half_depth: float
    pedicle_width: float
    pedicle_height: float
    pedicle_medial_deg: float
    pedicle_half_length: float
    lamina_thickness: float
    spinous_length: float
    spinous_thickness: float
    spinous_height: float
    spinous_tilt_deg: float
    tp_length: float
    tp_width: float
    tp_thickness: float
    cortex: float = CORTEX_MM
    pedicle_asymmetry_mm: float = 0.0  # right minus left pedicle width
    medial_asymmetry_deg: float = 0.0  # right minus left medial angle
    facet_angle_deg: float = 20.0  # superior facets' plane vs sagittal (0 sagittal, 90 coronal)
    inferior_facet_angle_deg: float = 20.0  # the inferior facets': the next level's superior
    tp_dorsal_deg: float = 0.0  # transverse process turned dorsally from the frontal plane
    facet_gap_mm: float = FACET_GAP_MM
    iap_shift_left_mm: float = 0.0  # inferior facet moved along its joint normal (the spine
    iap_shift_right_mm: float = 0.0  # sets it so the joint gap is right for the next level)


def nominal_dims(level: str) -> VertebraDims:
    """Nominal dimensions of a level: the model's parameters chosen so that the vertebra,
    measured as the papers measure one (:func:`phantoms.vertebra_truth.measure_morphometry`),
    has the porcine reference means (:func:`phantoms.porcine_morphometry.morphometry`)."""
    m = morphometry(level).mean
    thoracic = level.upper().startswith("T")
    k = PORCINE_LEVELS.index(level.upper())
    below = PORCINE_LEVELS[min(k + 1, len(PORCINE_LEVELS) - 1)]  # its inferior facets' joint
    waist = 0.12
    half_height = 0.5 * m["body_height"]
    # End plates are measured 1.5 mm inside the end plate, where the waist narrows the body.
    zr = 1.0 - END_PLATE_INSET_MM / half_height
    plate = 1.0 - waist * (1.0 - zr**2)
    half_depth = 0.5 * m["body_depth"] / plate
    return VertebraDims(
        body_half_width=0.5 * m["body_width"] / plate,
        body_half_depth=half_depth,
        body_half_height=half_height,
        waist=waist,
        # The canal's width is measured between the pedicles (0.3 mm lateral of its wall, and
        # the smooth subtraction's blend); its depth at mid-height, where the waist deepens it.
        canal_half_width=0.5 * m["canal_width"] - 0.5,
        canal_half_depth=0.5 * (m["canal_depth"] - waist * half_depth),
        pedicle_width=m["pedicle_width"],
        pedicle_height=m["pedicle_height"],
        pedicle_medial_deg=m["pedicle_angle_deg"],
        pedicle_half_length=6.0,
        lamina_thickness=4.5 if thoracic else 4.0,
        spinous_length=m["spinous_length"],
        spinous_thickness=4.5,
        spinous_height=14.0 if thoracic else 16.0,
        spinous_tilt_deg=25.0 if thoracic else 15.0,
        tp_length=m["tp_length"],
        tp_width=10.0 if thoracic else 12.0,
        tp_thickness=6.0 if thoracic else 4.0,
        facet_angle_deg=m["facet_angle_deg"],
        inferior_facet_angle_deg=morphometry(below).mean["facet_angle_deg"],
        tp_dorsal_deg=25.0 if thoracic else 0.0,
    )


# The parameter each table field sets.
_TABLE_DIMS = {
    "body_width": "body_half_width",
    "body_depth": "body_half_depth",
    "body_height": "body_half_height",
    "pedicle_width": "pedicle_width",
    "pedicle_height": "pedicle_height",
    "canal_width": "canal_half_width",
    "canal_depth": "canal_half_depth",
    "pedicle_angle_deg": "pedicle_medial_deg",
    "spinous_length": "spinous_length",
    "tp_length": "tp_length",
}


def varied_dims(level: str, rng: np.random.Generator, scale: float = 1.0) -> VertebraDims:
    """Nominal dimensions with seeded anatomical variation (about 3 %, angles +/- 1.5 deg),
    each table dimension kept within one published standard deviation of its mean; lumbar
    pedicles within 7.2-8.8 mm (``docs/design.md`` section 8)."""
    dims = nominal_dims(level)
    values = asdict(dims)
    for key, value in values.items():
        if key in _NOT_VARIED:
            continue
        if key.endswith("_deg"):
            values[key] = value + scale * rng.normal(0.0, 1.5)
        else:
            values[key] = value * (1.0 + scale * rng.normal(0.0, 0.03))
    ref = morphometry(level)
    nominal = asdict(dims)
    for name, key in _TABLE_DIMS.items():
        mean, sd = ref.mean[name], ref.sd[name]
        if name.endswith("_deg"):  # within one sd of the mean
            lo, hi = nominal[key] - sd, nominal[key] + sd
        else:  # within one relative sd
            lo, hi = nominal[key] * (1.0 - sd / mean), nominal[key] * (1.0 + sd / mean)
        values[key] = float(np.clip(values[key], lo, hi))
    if level.upper().startswith("L"):
        values["pedicle_width"] = float(np.clip(values["pedicle_width"], 7.2, 8.8))
    values["pedicle_asymmetry_mm"] = float(np.clip(scale * rng.normal(0.0, 0.25), -0.4, 0.4))
    values["medial_asymmetry_deg"] = float(scale * rng.normal(0.0, 1.0))
    return replace(dims, **values)


def _rot_x(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


@dataclass(frozen=True)
class PedicleGeometry:
    """One pedicle in the vertebra frame: isthmus centre, axis into the body, section."""

    side: str
    center: np.ndarray
    axis: np.ndarray
    width: float
    height: float


def canal_center(d: VertebraDims) -> np.ndarray:
    """Centre of the spinal canal (vertebra frame), mm."""
    return np.array([0.0, d.body_half_depth + d.canal_half_depth, 0.0])


def pedicles(d: VertebraDims) -> list[PedicleGeometry]:
    """Left and right pedicles: centre at the isthmus, axis pointing anterior and medial."""
    c = canal_center(d)
    out = []
    for side, sign, half in (("left", 1.0, -0.5), ("right", -1.0, 0.5)):
        width = d.pedicle_width + half * d.pedicle_asymmetry_mm
        m = np.deg2rad(d.pedicle_medial_deg + half * d.medial_asymmetry_deg)
        x = sign * (d.canal_half_width + 0.5 * width + 0.3)
        center = np.array([x, c[1] - 0.5, 1.0])
        axis = np.array([-sign * np.sin(m), -np.cos(m), 0.0])
        out.append(PedicleGeometry(side, center, axis, width, d.pedicle_height))
    return out


def pedicle_frame(ped: PedicleGeometry) -> np.ndarray:
    """Columns: mediolateral (section x), craniocaudal (section y), axis (z)."""
    z = ped.axis
    y = np.array([0.0, 0.0, 1.0])
    x = np.cross(y, z)
    return np.column_stack([x / np.linalg.norm(x), y, z])


@dataclass(frozen=True)
class FacetJoint:
    """One articular process's facet, vertebra frame (mm).

    Attributes
    ----------
    side : str
        ``"left"`` or ``"right"`` (the animal's).
    process : str
        ``"superior"`` (meets the cranial neighbour's inferior process) or ``"inferior"``.
    facet : (3,) ndarray
        Centre of the facet's surface, at the joint's mid-plane height (the disc's).
    normal : (3,) ndarray
        Unit normal of the joint plane, from the inferior process across to the superior one
        (the superior process lies on its + side): ``(+/-cos a, -sin a, 0)`` for the facet
        angle ``a`` against the sagittal plane, lateral-ventral.
    """

    side: str
    process: str
    facet: np.ndarray
    normal: np.ndarray


def joint_height(d: VertebraDims) -> float:
    """Height of a facet joint above (or below) the body's centre: the disc's mid-plane, mm."""
    return d.body_half_height + 0.5 * DISC_MM


def facet_joints(d: VertebraDims) -> list[FacetJoint]:
    """The four facets: left and right superior (cranial) and inferior (caudal).

    The joints lie dorsolateral to the canal over the pedicles, at the disc's mid-plane, at
    ``facet_angle_deg`` above and ``inferior_facet_angle_deg`` below. A superior facet lies on
    its joint plane; an inferior one ``facet_gap_mm`` across it (on the
    inferior side), moved by ``iap_shift_<side>_mm`` along the normal (the spine sets the shift
    so that the gap to the next level's superior facet is ``facet_gap_mm`` as posed).
    """
    up, down = np.deg2rad(d.facet_angle_deg), np.deg2rad(d.inferior_facet_angle_deg)
    lamina_y = canal_center(d)[1] + d.canal_half_depth
    z = joint_height(d)
    out = []
    for ped in pedicles(d):
        sign = np.sign(ped.center[0])
        # Over the lamina where the joint is sagittal; where it turns coronal, in front of the
        # lamina, so that the inferior process (behind its facet) hangs from the lamina.
        y = lamina_y + 2.0 - (2.0 + d.facet_gap_mm) * 0.5 * (np.sin(up) ** 2 + np.sin(down) ** 2)
        centre = np.array([ped.center[0] - sign * 1.0, y, 0.0])
        normal = np.array([sign * np.cos(up), -np.sin(up), 0.0])
        out.append(FacetJoint(ped.side, "superior", centre + [0.0, 0.0, z], normal))
        shift = d.iap_shift_left_mm if ped.side == "left" else d.iap_shift_right_mm
        normal = np.array([sign * np.cos(down), -np.sin(down), 0.0])
        inferior = centre + [0.0, 0.0, -z] + (shift - d.facet_gap_mm) * normal
        out.append(FacetJoint(ped.side, "inferior", inferior, normal))
    return out


def _articular_process(p: np.ndarray, joint: FacetJoint, d: VertebraDims) -> np.ndarray:
    """A plate behind its facet: from inside the lamina, past the pedicle's cranial (caudal)
    edge, to past the joint."""
    u = joint.normal
    frame = np.column_stack([u, np.cross([0.0, 0.0, 1.0], u), [0.0, 0.0, 1.0]])
    top = abs(joint.facet[2]) + FACET_REACH_MM
    base = 0.5 * d.pedicle_height - 1.0  # rooted in the lamina (the cores join)
    side = 1.0 if joint.process == "superior" else -1.0
    centre = joint.facet + side * 0.5 * FACET_THICKNESS_MM * u
    centre[2] = side * 0.5 * (top + base)
    half = np.array([0.5 * FACET_THICKNESS_MM, 0.5 * FACET_WIDTH_MM, 0.5 * (top - base)])
    return sdf.box(sdf.local(p, centre, frame), half, radius=1.0)


def vertebra_sdf(points: np.ndarray, d: VertebraDims) -> np.ndarray:
    """Signed distance (mm, negative inside) of the outer bone surface at points (N, 3)."""
    p = np.asarray(points, dtype=np.float32)
    k = BLEND_MM
    # Vertebral body: elliptic section with a concave waist, flat endplates.
    zr = np.clip(p[:, 2] / d.body_half_height, -1.0, 1.0)
    shrink = 1.0 - d.waist * (1.0 - zr**2)
    body_p = np.column_stack([p[:, 0] / shrink, p[:, 1] / shrink, p[:, 2]])
    body = (
        sdf.elliptic_cylinder(
            body_p, d.body_half_width, d.body_half_depth, d.body_half_height, radius=1.5
        )
        * shrink
    )
    c = canal_center(d)
    shape = body
    lamina_y = c[1] + d.canal_half_depth
    for ped in pedicles(d):
        shape = sdf.smooth_union(shape, _pedicle(p, ped, d), k)
        shape = sdf.smooth_union(shape, _transverse_process(p, ped, d, lamina_y), k)
    # Articular processes: each a plate whose facet lies on its joint's plane.
    for joint in facet_joints(d):
        shape = sdf.smooth_union(shape, _articular_process(p, joint, d), k)
    shape = sdf.smooth_union(shape, _lamina(p, d, lamina_y), k)
    shape = sdf.smooth_union(shape, _spinous_process(p, d, lamina_y), k)
    # Spinal canal: removed through the whole height.
    canal = sdf.elliptic_cylinder(
        p - c.astype(np.float32), d.canal_half_width, d.canal_half_depth, 100.0
    )
    return sdf.smooth_subtract(shape, canal, 1.0)


def _pedicle(p: np.ndarray, ped, d: VertebraDims) -> np.ndarray:
    """A pedicle's signed distance (N,) mm: an elliptic cylinder reaching well into the body
    anteriorly and into the lamina posteriorly."""
    q = sdf.local(p, ped.center, pedicle_frame(ped))
    q[:, 2] -= 3.0
    return sdf.elliptic_cylinder(
        q, 0.5 * ped.width, 0.5 * ped.height, d.pedicle_half_length + 5.0, radius=1.0
    )


def _transverse_process(p: np.ndarray, ped, d: VertebraDims, lamina_y: float) -> np.ndarray:
    """The transverse process beside ``ped`` (N,) mm: a plate running laterally from the
    pedicle root, arising at the pedicle-lamina junction posterior to the isthmus (turned
    dorsally in the thorax)."""
    sign = np.sign(ped.center[0])
    b = np.deg2rad(d.tp_dorsal_deg)
    along = np.array([sign * np.cos(b), np.sin(b), 0.0])
    tp_frame = np.column_stack([along, np.cross([0.0, 0.0, 1.0], along), [0.0, 0.0, 1.0]])
    tp_root = np.array([ped.center[0], lamina_y + 1.0, 1.5])
    return sdf.box(
        sdf.local(p, tp_root + 0.5 * d.tp_length * along, tp_frame),
        np.array([0.5 * d.tp_length, 0.5 * d.tp_thickness, 0.5 * d.tp_width]),
        radius=1.5,
    )


def _lamina(p: np.ndarray, d: VertebraDims, lamina_y: float) -> np.ndarray:
    """The lamina (N,) mm: the roof of the canal between the pedicles."""
    half_x = d.canal_half_width + d.pedicle_width
    return sdf.box(
        p - np.array([0.0, lamina_y + 0.5 * d.lamina_thickness - 1.0, 0.5], dtype=np.float32),
        np.array([half_x, 0.5 * d.lamina_thickness + 1.0, 0.5 * d.pedicle_height + 1.0]),
        radius=1.5,
    )


def _spinous_process(p: np.ndarray, d: VertebraDims, lamina_y: float) -> np.ndarray:
    """The spinous process (N,) mm: tall, thin, tilted caudally, its root sunk into the lamina
    (so that the cancellous cores join)."""
    sp_origin = np.array([0.0, lamina_y + d.lamina_thickness, 0.0])
    q = sdf.local(p, sp_origin, _rot_x(-d.spinous_tilt_deg))
    root = 2.0 * d.cortex
    return sdf.box(
        q - np.array([0.0, 0.5 * (d.spinous_length - root), 0.0], dtype=np.float32),
        np.array(
            [0.5 * d.spinous_thickness, 0.5 * (d.spinous_length + root), 0.5 * d.spinous_height]
        ),
        radius=1.5,
    )


def bounds(d: VertebraDims, margin: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (vertebra frame) that holds the whole vertebra, mm."""
    half_x = d.canal_half_width + d.pedicle_width + d.tp_length + 2.0
    y_max = canal_center(d)[1] + d.canal_half_depth + d.lamina_thickness + d.spinous_length + 2.0
    z_half = (
        max(
            d.body_half_height,
            d.pedicle_height * 0.5 + 11.0,
            joint_height(d) + FACET_REACH_MM + 1.0,
            0.5 * d.spinous_height + np.sin(np.deg2rad(abs(d.spinous_tilt_deg))) * d.spinous_length,
        )
        + 2.0
    )
    lo = np.array([-half_x, -d.body_half_depth - 2.0, -z_half]) - margin
    hi = np.array([half_x, y_max, z_half]) + margin
    return lo, hi


def grid_size(d: VertebraDims, resolution_mm: float) -> int:
    """Number of grid samples of one vertebra at a resolution."""
    lo, hi = bounds(d)
    return int(np.prod(np.ceil((hi - lo) / resolution_mm) + 1))


@dataclass(frozen=True)
class VertebraMeshes:
    """The cortical (outer) and cancellous (inner) surfaces of one vertebra, vertebra frame."""

    outer: trimesh.Trimesh
    inner: trimesh.Trimesh


def _surface(
    volume: np.ndarray, level: float, lo: np.ndarray, res: float, min_faces: int
) -> trimesh.Trimesh:
    # A sample exactly on the level makes marching cubes emit zero-area faces, which leave
    # holes once removed: nudge such samples off the level.
    volume = np.where(volume == np.float32(level), np.float32(level + 1e-4), volume)
    verts, faces, _, _ = marching_cubes(
        volume, level=level, spacing=(res, res, res), gradient_direction="ascent"
    )
    mesh = trimesh.Trimesh(verts + lo, faces, process=True)
    parts = [m for m in mesh.split(only_watertight=False) if len(m.faces) >= min_faces]
    mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    if mesh.volume < 0:
        mesh.invert()
    return mesh


LIPSCHITZ_SAFETY = 2.0  # the smooth, approximate SDF changes by at most ~2 mm per mm


def sample_narrow_band(
    field, lo: np.ndarray, shape: tuple[int, int, int], res: float, band: float, block: int = 4
) -> np.ndarray:
    """Sample ``field`` on a grid, exactly only near the surfaces.

    The grid is cut into blocks of ``block^3`` samples; ``field`` is evaluated at each block's
    centre, and in full only where the centre lies within ``band`` plus the block's reach of
    a surface. Other blocks take their centre's value: every sample there is on the same side
    of every iso-level within ``band`` of zero, which is all marching cubes needs.

    Parameters
    ----------
    field : callable
        (N, 3) float32 points -> (N,) signed distances, mm.
    lo : (3,) ndarray
        Position of sample (0, 0, 0), mm.
    shape : tuple
        Samples per axis.
    res : float
        Grid spacing, mm.
    band : float
        Largest |iso-level| that will be extracted, mm.
    """
    nb = [int(np.ceil(n / block)) for n in shape]
    bi, bj, bk = np.meshgrid(*[np.arange(n) for n in nb], indexing="ij")
    centers = (
        lo
        + (np.column_stack([bi.ravel(), bj.ravel(), bk.ravel()]) * block + (block - 1) / 2.0) * res
    )
    values = field(centers.astype(np.float32))
    reach = LIPSCHITZ_SAFETY * np.sqrt(3.0) * (block - 1) / 2.0 * res + band + res
    near = np.abs(values) <= reach
    padded = tuple(n * block for n in nb)
    volume = np.repeat(np.repeat(np.repeat(values.reshape(nb), block, 0), block, 1), block, 2)
    volume = np.ascontiguousarray(volume[: padded[0], : padded[1], : padded[2]])
    offsets = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), -1).reshape(-1, 3)
    idx = np.column_stack([bi.ravel(), bj.ravel(), bk.ravel()])[near] * block
    samples = (idx[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
    volume[samples[:, 0], samples[:, 1], samples[:, 2]] = field(
        (lo + samples * res).astype(np.float32)
    )
    return volume[: shape[0], : shape[1], : shape[2]]


def mesh_vertebra(d: VertebraDims, resolution_mm: float = 0.5) -> VertebraMeshes:
    """Sample the SDF near its surfaces and extract both surfaces with marching cubes."""
    lo, hi = bounds(d)
    shape = tuple(int(n) for n in np.ceil((hi - lo) / resolution_mm) + 1)
    volume = sample_narrow_band(
        lambda pts: vertebra_sdf(pts, d), lo, shape, resolution_mm, band=d.cortex
    )
    outer = _surface(volume, 0.0, lo, resolution_mm, min_faces=500)
    inner = _surface(volume, -d.cortex, lo, resolution_mm, min_faces=200)
    return VertebraMeshes(outer, inner)
