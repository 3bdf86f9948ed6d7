"""What a 2D/3D registration compares at each level (:mod:`navigation.imaging.fluoro_registration`):
the CT cut about the targets and merged to the level's pixel, laid out for the projector, its
DRR rendered on only the pixels compared, and Penney's gradient correlation with a shot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from navigation.imaging.carm import CArm, Shot, attenuation, drr_of_slabs, projection
from robot.transforms import invert_transform, make_transform, transform_points

# Evaluations of one shot allowed to register it alone from the joint optimum (three
# parameters; from a pose within its tracking error Powell settles in 40-80).
VIEW_FIT = 120

# The threads a level's DRR is rendered on: one. A registration's DRR is small (32-128 px, a
# few thousand rays within the region compared) and renders in 1-3 ms on one thread; split
# over two, the threads' hand-over cost 16 ms of CPU (32 ms wall) a render on this 2-core
# machine under load (docs/results.md), the whole of it.
RENDER_THREADS = 1


def gradient_correlation(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Gradient correlation of two images within ``mask`` (Penney 1998)."""
    out = 0.0
    for axis in (0, 1):
        ga = ndimage.sobel(a, axis=axis)[mask]
        gb = ndimage.sobel(b, axis=axis)[mask]
        ga, gb = ga - ga.mean(), gb - gb.mean()
        den = np.sqrt((ga @ ga) * (gb @ gb))
        out += float(ga @ gb / den) if den > 0 else 0.0
    return out / 2.0


@dataclass(frozen=True)
class ComparedShot:
    """A shot at one level as every evaluation compares a DRR with it: the gradient correlation
    (:func:`gradient_correlation`, the same sums in the same order) within ``mask``, the
    shot's side computed once, the DRR's only over the mask's box and rendered only on the
    rows' ``spans`` the mask's 3 x 3 neighbourhood needs (Sobel's support): the rays outside
    it change nothing compared."""

    box: tuple[slice, slice]
    inside: np.ndarray  # the mask within the box
    observed: tuple  # per axis: the shot's centred gradients in the mask, their squared norm
    spans: np.ndarray  # (n, 2): the columns rendered on each row (drr_kernel.row_spans)

    @classmethod
    def of(cls, observed: np.ndarray, mask: np.ndarray) -> ComparedShot:
        from navigation.imaging.drr_kernel import row_spans

        near = ndimage.binary_dilation(mask, structure=np.ones((3, 3), bool))
        rows, cols = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
        if rows.size == 0:
            box = (slice(0, 0), slice(0, 0))
        else:
            box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        inside, sides = mask[box], []
        for axis in (0, 1):
            gb = ndimage.sobel(observed[box], axis=axis)[inside]
            gb = gb - gb.mean() if gb.size else gb
            sides.append((gb, gb @ gb))
        return cls(box, inside, tuple(sides), row_spans(near, mask.shape[0]))

    def __call__(self, drr: np.ndarray) -> float:
        """The gradient correlation of ``drr`` (n, n) with the shot within the mask."""
        if not self.inside.any():
            return 0.0
        sub, out = drr[self.box], 0.0
        for axis, (gb, bb) in enumerate(self.observed):
            ga = ndimage.sobel(sub, axis=axis)[self.inside]
            ga = ga - ga.mean()
            den = np.sqrt((ga @ ga) * bb)
            out += float(ga @ gb / den) if den > 0 else 0.0
        return out / 2.0


def crop_attenuation(
    hu: np.ndarray, affine: np.ndarray, targets_ct: np.ndarray, pad_mm: float
) -> tuple:
    """The CT cut to the targets' box padded by ``pad_mm`` (attenuation) and its affine."""
    A_inv = np.linalg.inv(affine)
    ras = np.asarray(targets_ct, float) * np.array([-1.0, -1.0, 1.0])
    ijk = ras @ A_inv[:3, :3].T + A_inv[:3, 3]
    voxel = float(np.mean(np.linalg.norm(affine[:3, :3], axis=0)))
    pad = pad_mm / voxel
    lo = np.clip(np.floor(ijk.min(axis=0) - pad), 0, None).astype(int)
    hi = np.minimum(np.ceil(ijk.max(axis=0) + pad).astype(int) + 1, hu.shape)
    sub = hu[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    shifted = affine.copy()
    shifted[:3, 3] = affine[:3, :3] @ lo + affine[:3, 3]
    return attenuation(sub), shifted


def merged_volume(mu: np.ndarray, affine: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray]:
    """The volume with its voxels merged in blocks of ``f`` a side (their mean) and its affine
    (voxel -> RAS: a merged voxel's centre is its block's)."""
    if f == 1:
        return mu, affine
    n = [s - s % f for s in mu.shape]
    blocks = mu[: n[0], : n[1], : n[2]].reshape(n[0] // f, f, n[1] // f, f, n[2] // f, f)
    out = affine.copy()
    out[:3, :3] = affine[:3, :3] * f
    out[:3, 3] = affine[:3, :3] @ np.full(3, (f - 1) / 2.0) + affine[:3, 3]
    return blocks.mean(axis=(1, 3, 5), dtype=np.float32), out


def laid_out(mu: np.ndarray, affine: np.ndarray) -> tuple:
    """A level's volume as the projector reads it: its slabs and ct -> voxel index map."""
    from navigation.imaging.drr_kernel import slab_volumes

    A_inv = np.linalg.inv(affine)
    return slab_volumes(mu), A_inv[:3, :3] @ np.diag([-1.0, -1.0, 1.0]), A_inv[:3, 3]


def render_level(volume: tuple, carm: CArm, T_ref_ct, T_ref_carm, n: int, compared=None):
    """The level's DRR (n, n) at ``T_ref_ct`` of the shot at ``T_ref_carm``; only the pixels
    ``compared`` (:class:`ComparedShot`) looks at, when given."""
    T_ct_carm = invert_transform(T_ref_ct) @ T_ref_carm
    shot = Shot(carm, projection(carm, T_ct_carm), T_ct_carm, "")
    spans = None if compared is None else compared.spans
    return drr_of_slabs(*volume, shot, n, threads=RENDER_THREADS, spans=spans)


def view_agreement(per_shot, T: np.ndarray, T_ref_carm: list, targets_ct: np.ndarray):
    """Each shot registered alone from the joint optimum ``T`` (ref <- ct), over the three
    directions its view constrains: translation across its beam and rotation about it (about
    the targets). Returns each shot's similarity at its own optimum and the targets' largest
    move (mm) from ``T`` to it.

    The tracked C-arm's pose error leaves no pose matching both shots exactly: the joint optimum
    is a compromise, each view's own optimum lies its tracking error away in its detector's
    plane and scores higher. Powell's method (scipy), ``VIEW_FIT`` evaluations at most."""
    targets_ref = transform_points(T, targets_ct)
    c = targets_ref.mean(axis=0)
    sims, apart = [], []
    for k, T_rc in enumerate(T_ref_carm):
        u, v, d = T_rc[:3, 0], T_rc[:3, 1], T_rc[:3, 2]

        def moved(y, u=u, v=v, d=d):
            R = Rotation.from_rotvec(np.radians(y[2]) * d).as_matrix()
            return make_transform(R, c + y[0] * u + y[1] * v - R @ c)

        best = minimize(
            lambda y, k=k, m=moved: -float(per_shot(None, k, m(y) @ T)[0]),
            np.zeros(3),
            method="Powell",
            options={"xtol": 0.02, "ftol": 1e-5, "maxfev": VIEW_FIT},
        )
        sims.append(float(-best.fun))
        shift = transform_points(moved(best.x), targets_ref) - targets_ref
        apart.append(float(np.linalg.norm(shift, axis=1).max()))
    return tuple(sims), tuple(apart)


def beams_in_ct(T_ref_ct: np.ndarray, T_ref_carm: list) -> tuple[tuple[float, ...], ...]:
    """Each shot's beam direction (unit, the C-arm frame's z axis) in the CT (LPS) at the pose
    ``T_ref_ct``: what kind of view the shot is of this patient (:func:`oblique_views`)."""
    T_ct_ref = invert_transform(T_ref_ct)
    return tuple(tuple(float(c) for c in (T_ct_ref @ T)[:3, 2]) for T in T_ref_carm)


def oblique_views(beams_ct, oblique_deg: float) -> tuple[bool, ...]:
    """For each beam (unit, CT LPS: x the patient's left, y posterior), whether it lies further
    than ``oblique_deg`` from both the lateral (x) and the AP (y) axis: an oblique or a tilted
    view, whose bounds are its kind's (``TOL.fluoro_shot_bounds``)."""
    cos = np.cos(np.radians(oblique_deg))
    out = []
    for b in beams_ct:
        b = np.asarray(b, float) / np.linalg.norm(b)
        out.append(bool(max(abs(b[0]), abs(b[1])) < cos))
    return tuple(out)
