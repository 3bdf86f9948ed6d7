"""A second X-ray projector, for validation: it shares no code with :mod:`navigation.imaging.carm`
and
works by another method, exact line integrals through the patient's meshes
(:mod:`phantoms.patient_world`) rather than samples through a voxel volume.

1. **Chords.** Every ray from the source to the detector (``rays_per_side`` squared per pixel:
   the pixel's area) is cast through all the meshes at once with open3d's
   ``RaycastingScene.list_intersections``; each closed mesh's hits along a ray, sorted, pair into
   entry and exit, and the chord is the sum of the pairs' spans. A hit repeated on a shared edge
   is counted once; a ray whose hits on a mesh stay odd (a graze) is filled from its neighbours.
2. **Materials.** Each material's path along the ray is the difference of nested meshes'
   chords: skin = skin - fat shell, fat = fat - muscle shell, muscle = the muscle shell less the
   bone and the screws' metal outside the bone; cortical bone = outer - inner, where two
   neighbouring vertebrae's outer surfaces overlap (their facets touch) the overlap counted
   once; a screw's titanium replaces the cancellous, cortical bone and muscle it lies in (the
   intersections of its chords with the bone's, interval by interval).
3. **Polychromatic beam.** The detector's signal, per ray, is the spectrum's energy-weighted sum
   of ``exp(-sum_m mu_m(E) L_m)`` (:class:`phantoms.xray_materials.Spectrum`): beam hardening, so
   the measured ``-log`` grows slower than linearly with thickness.
4. **The detector.** Scatter: the primary image blurred heavily (a Gaussian of
   ``scatter_sigma_mm`` at the detector), scaled so that it makes ``scatter_fraction`` of the
   signal; quantum noise: Poisson counts, the exposure set so that the median pixel receives
   ``quanta_per_mm2`` (an automatic exposure control); the scintillator's blur (Gaussian) on the
   counts; the flat-field ``-log(counts / flat)``.

Geometry (the ``carm-shot/1`` convention, re-stated here, not imported): the source at the C-arm
frame's origin, the detector's plane at z = ``sid_mm``, square ``detector_mm``, pixel (i, j)
(column, row) centred at ``((i - (n - 1) / 2) p, (j - (n - 1) / 2) p, sid)``. The C-arm's pose
as the shot records it may differ from where it was (:func:`tracked_pose_error`).

Written by hand: no maintained library on this machine's index renders polychromatic
projections with scatter through meshes (RTK and DiffDRR ray-march voxel volumes, and the
product may adopt RTK; this must be another method).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage
from scipy.spatial.transform import Rotation

from phantoms.patient_world import SHELL_MATERIALS, World
from phantoms.xray_materials import Spectrum, mu_per_mm

MATERIALS = ("skin", "adipose", "muscle", "cortical", "cancellous", "titanium", "carbon")
DUPLICATE_HIT_MM = 1e-4  # two hits closer than this on one mesh: one hit on a shared edge
RAY_BLOCK = 1 << 16


@dataclass(frozen=True)
class Detector:
    """The flat detector: source-to-image distance, side, pixels a side, rays per pixel side,
    and the scintillator's blur (Gaussian sigma at the detector, mm)."""

    sid_mm: float = 1000.0
    detector_mm: float = 300.0
    pixels: int = 256
    rays_per_side: int = 2
    blur_mm: float = 0.3

    @property
    def pixel_mm(self) -> float:
        return self.detector_mm / self.pixels


@dataclass(frozen=True)
class Exposure:
    """The beam and what the detector adds: spectrum, scatter (fraction of the signal, Gaussian
    sigma at the detector), quanta per mm^2 at the median pixel."""

    spectrum: Spectrum = field(default_factory=Spectrum)
    scatter_fraction: float = 0.3
    scatter_sigma_mm: float = 40.0
    quanta_per_mm2: float = 3.0e4


@dataclass(frozen=True)
class SimulatedShot:
    """A simulated shot: ``line_integrals`` (n, n) as the detector measures them, and its parts
    (noise-free, energy-weighted, 1 in air): ``primary`` and ``scatter`` (n, n); the exposure's
    unattenuated counts per pixel; rays filled from neighbours (grazes)."""

    line_integrals: np.ndarray
    primary: np.ndarray
    scatter: np.ndarray
    flat_counts: float
    grazes: int


def detector_rays(T_ct_carm: np.ndarray, det: Detector) -> tuple[np.ndarray, np.ndarray]:
    """The source (3,) and unit ray directions (n, n, m*m, 3) in ct through each pixel's
    sub-samples (rows are the image's v, columns its u)."""
    n, m, p = det.pixels, det.rays_per_side, det.pixel_mm
    sub = ((np.arange(m) + 0.5) / m - 0.5) * p
    centres = (np.arange(n) - (n - 1) / 2.0) * p
    u, v = np.broadcast_arrays(  # (row, column, sub-row, sub-column)
        centres[None, :, None, None] + sub[None, None, None, :],
        centres[:, None, None, None] + sub[None, None, :, None],
    )
    pts = np.stack([u, v, np.full(u.shape, det.sid_mm)], -1).reshape(n, n, m * m, 3)
    dirs = pts @ T_ct_carm[:3, :3].T
    return T_ct_carm[:3, 3].copy(), dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Intervals:
    """The spans (ray, t_in, t_out; mm from the source) along which rays lie inside one mesh,
    sorted by ray, and the rays whose hits would not pair (grazes)."""

    ray: np.ndarray
    t_in: np.ndarray
    t_out: np.ndarray
    odd: np.ndarray

    def lengths(self, n_rays: int) -> np.ndarray:
        return np.bincount(self.ray, self.t_out - self.t_in, minlength=n_rays)


def _pair_hits(ray: np.ndarray, geom: np.ndarray, t: np.ndarray, n_geom: int) -> list[Intervals]:
    """Each mesh's intervals from the hits (ray, geometry, t) of a block of rays."""
    order = np.lexsort((t, geom, ray))
    ray, geom, t = ray[order], geom[order], t[order]
    key = ray.astype(np.int64) * n_geom + geom
    repeat = np.r_[False, (key[1:] == key[:-1]) & (np.diff(t) < DUPLICATE_HIT_MM)]
    ray, geom, t, key = ray[~repeat], geom[~repeat], t[~repeat], key[~repeat]
    starts = np.r_[0, np.flatnonzero(key[1:] != key[:-1]) + 1]
    counts = np.diff(np.r_[starts, len(key)])
    rank = np.arange(len(key)) - np.repeat(starts, counts)
    odd_group = np.repeat(counts % 2 == 1, counts)
    out = []
    for g in range(n_geom):
        keep = (geom == g) & ~odd_group
        first = keep & (rank % 2 == 0)
        second = keep & (rank % 2 == 1)
        odd = np.unique(ray[(geom == g) & odd_group])
        out.append(Intervals(ray[first], t[first], t[second], odd))
    return out


def mesh_intervals(
    meshes: list[trimesh.Trimesh], source: np.ndarray, dirs: np.ndarray
) -> list[Intervals]:
    """Every mesh's intervals along rays from ``source`` (3,) along unit ``dirs`` (N, 3)."""
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
        )
    parts: list[list[Intervals]] = []
    for b0 in range(0, len(dirs), RAY_BLOCK):
        d = dirs[b0 : b0 + RAY_BLOCK]
        rays = np.hstack([np.broadcast_to(source, d.shape), d]).astype(np.float32)
        hits = scene.list_intersections(o3d.core.Tensor(rays))
        splits = hits["ray_splits"].numpy()
        ray = np.repeat(np.arange(len(d)), np.diff(splits)) + b0
        geom = hits["geometry_ids"].numpy().astype(np.int64)
        parts.append(_pair_hits(ray, geom, hits["t_hit"].numpy().astype(float), len(meshes)))
    names = [f.name for f in fields(Intervals)]
    return [
        Intervals(*(np.concatenate([getattr(p[g], k) for p in parts]) for k in names))
        for g in range(len(meshes))
    ]


def overlap(a: Intervals, b: Intervals, n_rays: int) -> np.ndarray:
    """Per ray (N,), the length inside both ``a``'s and ``b``'s intervals (each set disjoint
    along a ray)."""
    out = np.zeros(n_rays)
    if not len(a.ray) or not len(b.ray):
        return out
    lo = np.searchsorted(b.ray, a.ray, side="left")
    hi = np.searchsorted(b.ray, a.ray, side="right")
    for k in range(int((hi - lo).max()) if len(lo) else 0):
        idx = np.minimum(lo + k, len(b.ray) - 1)
        valid = lo + k < hi
        span = np.minimum(a.t_out, b.t_out[idx]) - np.maximum(a.t_in, b.t_in[idx])
        np.add.at(out, a.ray[valid], np.clip(span[valid], 0.0, None))
    return out


def material_paths(world: World, source: np.ndarray, dirs: np.ndarray) -> tuple[dict, np.ndarray]:
    """Each material's path (mm, (N,)) along the rays (``MATERIALS``), and the rays (indices)
    that grazed a mesh."""
    n = len(dirs)
    vert = [m for _, outer, inner in world.vertebrae for m in (outer, inner)]
    extra = [world.table] if world.table is not None else []
    meshes = [*world.shells, *vert, *extra, *world.screws]
    everything = mesh_intervals(meshes, source, dirs)
    grazed = np.unique(np.concatenate([x.odd for x in everything]))
    shells, iv = everything[: len(world.shells)], everything[len(world.shells) :]
    outers, inners, iv = iv[0 : len(vert) : 2], iv[1 : len(vert) : 2], iv[len(vert) :]
    table, screws = (iv[0], iv[1:]) if extra else (None, iv)
    L = dict.fromkeys(MATERIALS, 0.0)
    s = [x.lengths(n) for x in shells]
    for k, material in enumerate(SHELL_MATERIALS):
        L[material] = s[k] - (s[k + 1] if k + 1 < len(s) else 0.0)
    bone = sum(o.lengths(n) for o in outers) - sum(
        overlap(a, b, n) for a, b in itertools.pairwise(outers)
    )
    L["cancellous"] = sum(i.lengths(n) for i in inners)
    L["cortical"] = bone - L["cancellous"]
    L["muscle"] = L["muscle"] - bone
    if table is not None:
        L["carbon"] = table.lengths(n)
    for sc in screws:
        metal = sc.lengths(n)
        in_inner = sum(overlap(sc, i, n) for i in inners)
        in_outer = sum(overlap(sc, o, n) for o in outers)
        L["titanium"] = L["titanium"] + metal
        L["cancellous"] = L["cancellous"] - in_inner
        L["cortical"] = L["cortical"] - (in_outer - in_inner)
        L["muscle"] = L["muscle"] - (metal - in_outer)
    L = {k: np.clip(np.broadcast_to(v, (n,)), 0.0, None) for k, v in L.items()}
    return L, grazed


def transmission(paths: dict, spectrum: Spectrum) -> np.ndarray:
    """The energy-weighted fraction (N,) of the signal in air that each ray delivers."""
    e = spectrum.energies()
    mu = np.stack([mu_per_mm(m, e) for m in MATERIALS])  # (M, E)
    L = np.stack([paths[m] for m in MATERIALS], -1)  # (N, M)
    return np.exp(-(L @ mu)) @ spectrum.weights()


def simulate_shot(
    world: World,
    T_ct_carm: np.ndarray,
    rng: np.random.Generator,
    det: Detector = Detector(),
    exposure: Exposure = Exposure(),
) -> SimulatedShot:
    """The shot a C-arm at ``T_ct_carm`` (4, 4; where it really is) takes of ``world``."""
    n, mm = det.pixels, det.rays_per_side**2
    source, dirs = detector_rays(T_ct_carm, det)
    paths, grazed = material_paths(world, source, dirs.reshape(-1, 3))
    t = transmission(paths, exposure.spectrum)
    bad = np.zeros(t.shape, bool)
    bad[grazed] = True
    t, bad = t.reshape(n, n, mm), bad.reshape(n, n, mm)
    # A grazed sub-ray takes its pixel's other sub-rays' mean (all grazed: the neighbours').
    good = (~bad).sum(-1)
    primary = np.where(good > 0, (t * ~bad).sum(-1) / np.maximum(good, 1), np.nan)
    valid = good > 0
    if not valid.all():
        near = ndimage.uniform_filter(np.where(valid, primary, 0.0), 3, mode="nearest")
        share = ndimage.uniform_filter(valid.astype(float), 3, mode="nearest")
        primary = np.where(valid, primary, near / np.maximum(share, 1e-9))
    blurred = ndimage.gaussian_filter(
        primary, exposure.scatter_sigma_mm / det.pixel_mm, mode="nearest"
    )
    f = exposure.scatter_fraction
    scatter = blurred * (f / (1.0 - f)) * primary.sum() / blurred.sum()
    signal = primary + scatter
    flat = exposure.quanta_per_mm2 * det.pixel_mm**2 / float(np.median(signal))
    counts = rng.poisson(flat * signal).astype(float)
    counts = ndimage.gaussian_filter(counts, det.blur_mm / det.pixel_mm, mode="nearest")
    line = -np.log(np.maximum(counts, 0.5) / flat)
    return SimulatedShot(line, primary, scatter, flat, int(bad.any(-1).sum()))


def tracked_pose_error(
    rng: np.random.Generator,
    sigma_mm: float,
    sigma_deg: float,
    marker_carm: np.ndarray,
) -> np.ndarray:
    """``T_carm_recorded`` (4, 4): the C-arm's pose as its tracked marker reports it, in the
    C-arm's true frame: the marker's pose off by ``sigma_mm`` per axis (RMS) and turned
    ``sigma_deg`` per axis (RMS) about the marker (at ``marker_carm`` (3,), C-arm frame)."""
    R = Rotation.from_rotvec(np.radians(sigma_deg) * rng.normal(size=3)).as_matrix()
    m = np.asarray(marker_carm, float)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = m - R @ m + rng.normal(0.0, sigma_mm, 3)
    return T
