"""A synthetic porcine lumbar vertebra built from signed distance functions.

Frame (vertebra-local, LPS like the CT): +x the animal's left, +y posterior, +z cranial; the
origin at the centre of the vertebral body.

Dimensions follow the porcine lumbar literature, interpolated smoothly from L1 to L6:

- vertebral body: taller and narrower than a human's, with a concave waist; length 25-27 mm,
  width 30-34 mm, depth 20-21 mm (Busscher et al., "In vitro biomechanical characteristics of
  the spine: a comparison of eight mammalian species", Eur Spine J 2010; Dath et al.,
  "Anatomical parameters of the pig spine", Eur Spine J 2007);
- pedicles: width 7.2-8.8 mm at the isthmus (docs/design.md section 8: ~7-9 mm), height 11-12.5 mm,
  converging about 8-12 deg medially (Dath et al. 2007);
- screw path from the pedicle entry to the anterior cortex 25-33 mm (docs/design.md section 8);
- spinal canal 15-16 mm wide and 9-10 mm deep; tall spinous process (28-32 mm) and long,
  flat transverse processes (36-44 mm), typical of the pig;
- cortical shell 1.25 mm over cancellous bone (the inner surface is the outer SDF offset
  inward by that thickness).

Meshes are marching cubes (scikit-image) of the SDF sampled at 0.5 mm or finer, in mm.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from phantoms import sdf

LEVELS = ("L1", "L2", "L3", "L4", "L5", "L6")
CORTEX_MM = 1.25
BLEND_MM = 2.0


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


def nominal_dims(level: str) -> VertebraDims:
    """Nominal dimensions of a level, interpolated linearly from L1 to L6."""
    s = LEVELS.index(level) / (len(LEVELS) - 1)

    def lerp(a: float, b: float) -> float:
        return a + (b - a) * s

    return VertebraDims(
        body_half_width=lerp(15.0, 17.0),
        body_half_depth=lerp(10.0, 10.5),
        body_half_height=lerp(12.5, 13.5),
        waist=0.12,
        canal_half_width=lerp(7.5, 8.0),
        canal_half_depth=lerp(4.5, 5.0),
        pedicle_width=lerp(7.2, 8.8),
        pedicle_height=lerp(11.0, 12.5),
        pedicle_medial_deg=lerp(8.0, 12.0),
        pedicle_half_length=6.0,
        lamina_thickness=4.0,
        spinous_length=lerp(32.0, 28.0),
        spinous_thickness=4.5,
        spinous_height=16.0,
        spinous_tilt_deg=15.0,
        tp_length=lerp(36.0, 44.0),
        tp_width=12.0,
        tp_thickness=4.0,
    )


def varied_dims(level: str, rng: np.random.Generator, scale: float = 1.0) -> VertebraDims:
    """Nominal dimensions with seeded anatomical variation (about 3 %, angles +/- 1.5 deg)."""
    dims = nominal_dims(level)
    values = asdict(dims)
    for key, value in values.items():
        if key in ("cortex", "waist", "pedicle_asymmetry_mm", "medial_asymmetry_deg"):
            continue
        if key.endswith("_deg"):
            values[key] = value + scale * rng.normal(0.0, 1.5)
        else:
            values[key] = value * (1.0 + scale * rng.normal(0.0, 0.03))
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


def _pedicle_frame(ped: PedicleGeometry) -> np.ndarray:
    """Columns: mediolateral (section x), craniocaudal (section y), axis (z)."""
    z = ped.axis
    y = np.array([0.0, 0.0, 1.0])
    x = np.cross(y, z)
    return np.column_stack([x / np.linalg.norm(x), y, z])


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
        q = sdf.local(p, ped.center, _pedicle_frame(ped))
        # Reach well into the body anteriorly and into the lamina posteriorly.
        q[:, 2] -= 3.0
        pedicle = sdf.elliptic_cylinder(
            q, 0.5 * ped.width, 0.5 * ped.height, d.pedicle_half_length + 5.0, radius=1.0
        )
        shape = sdf.smooth_union(shape, pedicle, k)
        sign = np.sign(ped.center[0])
        # Transverse process: a long flat plate running laterally from the pedicle root.
        # It arises at the pedicle-lamina junction, posterior to the isthmus.
        tp_center = np.array([sign * (abs(ped.center[0]) + 0.5 * d.tp_length), lamina_y + 1.0, 1.5])
        tp = sdf.box(
            p - tp_center.astype(np.float32),
            np.array([0.5 * d.tp_length, 0.5 * d.tp_thickness, 0.5 * d.tp_width]),
            radius=1.5,
        )
        shape = sdf.smooth_union(shape, tp, k)
        # Articular processes: superior (cranial, lateral) and inferior (caudal, medial).
        for dz, dx in (
            (d.pedicle_height * 0.5 + 5.0, 1.0),
            (-(d.pedicle_height * 0.5 + 5.0), -2.0),
        ):
            facet_c = np.array([ped.center[0] + sign * dx, lamina_y + 1.0, dz])
            facet = sdf.ellipsoid(p - facet_c.astype(np.float32), np.array([3.5, 3.5, 6.0]))
            shape = sdf.smooth_union(shape, facet, k)
    # Lamina: the roof of the canal between the pedicles.
    half_x = d.canal_half_width + d.pedicle_width
    lamina = sdf.box(
        p - np.array([0.0, lamina_y + 0.5 * d.lamina_thickness - 1.0, 0.5], dtype=np.float32),
        np.array([half_x, 0.5 * d.lamina_thickness + 1.0, 0.5 * d.pedicle_height + 3.0]),
        radius=1.5,
    )
    shape = sdf.smooth_union(shape, lamina, k)
    # Spinous process: tall, thin, tilted caudally.
    sp_origin = np.array([0.0, lamina_y + d.lamina_thickness, 0.0])
    R = _rot_x(-d.spinous_tilt_deg)
    q = sdf.local(p, sp_origin, R)
    sp = sdf.box(
        q - np.array([0.0, 0.5 * d.spinous_length, 0.0], dtype=np.float32),
        np.array([0.5 * d.spinous_thickness, 0.5 * d.spinous_length, 0.5 * d.spinous_height]),
        radius=1.5,
    )
    shape = sdf.smooth_union(shape, sp, k)
    # Spinal canal: removed through the whole height.
    canal = sdf.elliptic_cylinder(
        p - c.astype(np.float32), d.canal_half_width, d.canal_half_depth, 100.0
    )
    return sdf.smooth_subtract(shape, canal, 1.0)


def bounds(d: VertebraDims, margin: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (vertebra frame) that holds the whole vertebra, mm."""
    half_x = d.canal_half_width + d.pedicle_width + d.tp_length + 2.0
    y_max = canal_center(d)[1] + d.canal_half_depth + d.lamina_thickness + d.spinous_length + 2.0
    z_half = (
        max(
            d.body_half_height,
            d.pedicle_height * 0.5 + 11.0,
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


def _crossings(
    field,
    origin: np.ndarray,
    direction: np.ndarray,
    level: float,
    reach: float = 80.0,
    step: float = 0.02,
) -> tuple[float, float]:
    """Along ``origin + t * direction``: the interval of t around 0 where ``field < level``."""
    t = np.arange(-reach, reach + step, step)
    inside = field((origin + t[:, None] * direction).astype(np.float32)) < level
    zero = int(np.argmin(np.abs(t)))
    if not inside[zero]:
        return 0.0, 0.0
    lo = zero
    while lo > 0 and inside[lo - 1]:
        lo -= 1
    hi = zero
    while hi < len(t) - 1 and inside[hi + 1]:
        hi += 1
    return float(t[lo]), float(t[hi])


@dataclass(frozen=True)
class PedicleTruth:
    """Ground truth of one pedicle in the vertebra frame (mm).

    Attributes
    ----------
    side : str
        ``"left"`` or ``"right"`` (the animal's).
    isthmus_center, axis : (3,) ndarray
        Centre of the narrowest section and the ideal screw direction (into the body).
    isthmus_width, isthmus_height : float
        Outer (cortical) width and height of the isthmus, measured on the SDF.
    entry, anterior_cortex : (3,) ndarray
        Where the axis crosses the outer surface posteriorly and anteriorly.
    cortex_to_cortex : float
        Length of the axis inside bone, from the entry to the anterior cortex.
    corridor_start, corridor_end : (3,) ndarray
        Ends of the axis segment inside the cancellous bone.
    corridor_length : float
        Length of that segment: the safe corridor.
    """

    side: str
    isthmus_center: np.ndarray
    axis: np.ndarray
    isthmus_width: float
    isthmus_height: float
    entry: np.ndarray
    anterior_cortex: np.ndarray
    cortex_to_cortex: float
    corridor_start: np.ndarray
    corridor_end: np.ndarray
    corridor_length: float


def pedicle_truth(d: VertebraDims) -> list[PedicleTruth]:
    """Measure both pedicles on the SDF: widths, the screw axis in bone, the safe corridor."""

    def field(p: np.ndarray) -> np.ndarray:
        return vertebra_sdf(p, d)

    out = []
    for ped in pedicles(d):
        frame = _pedicle_frame(ped)
        w0, w1 = _crossings(field, ped.center, frame[:, 0], 0.0)
        h0, h1 = _crossings(field, ped.center, frame[:, 1], 0.0)
        a0, a1 = _crossings(field, ped.center, ped.axis, 0.0)
        c0, c1 = _crossings(field, ped.center, ped.axis, -d.cortex)
        out.append(
            PedicleTruth(
                side=ped.side,
                isthmus_center=ped.center,
                axis=ped.axis,
                isthmus_width=w1 - w0,
                isthmus_height=h1 - h0,
                entry=ped.center + a0 * ped.axis,
                anterior_cortex=ped.center + a1 * ped.axis,
                cortex_to_cortex=a1 - a0,
                corridor_start=ped.center + c0 * ped.axis,
                corridor_end=ped.center + c1 * ped.axis,
                corridor_length=c1 - c0,
            )
        )
    return out
