"""Compiled cone-beam forward projector (numba): Joseph's method (Joseph 1982), as RTK's
``JosephForwardProjectionImageFilter`` computes it.

Each ray from the source to a pixel's centre is stepped one slice at a time along the volume's
axis most parallel to it; at each slice the attenuation is interpolated bilinearly between the
four voxel centres around the ray's crossing (zero outside the volume) and weighted by the
ray's length per slice. Written as explicit loops compiled with numba (a dependency already:
``robot/newton_kernel.py``) because RTK itself, which computes the same, costs ~18 s of CPU
to import (its Python wrapping loads all of ITK) where a shot renders in a fraction of a
second, and because this kernel renders only the pixels a registration compares (row spans);
``benchmarks/bench_diffdrr.py`` times the two side by side and compares their images (this
kernel took 0.3-0.9x RTK's CPU at 128 and 512 px there: docs/results.md, "The product's DRR
beside RTK").
"""

from __future__ import annotations

import os

import numba
import numpy as np

# Numba's TBB layer wants a newer TBB than some machines have (it warns, then falls back):
# OpenMP first, then numba's own work queue, unless the user chose a layer.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]
# OpenMP's threads wait for the next parallel region asleep, not spinning (OpenMP's own
# setting, read when numba first loads its OpenMP runtime, this module's renders being the
# product's only parallel numba code), unless the user chose. Spinning, on a 2-core machine
# with other work, cost ~16 ms of CPU and ~40-60 ms of wall a render whatever its size (a
# 2 x 2 DRR included): more than the 128 px DRR itself (docs/results.md, "The product's DRR
# beside RTK").
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@numba.njit(cache=True, fastmath=True)
def _ray(vol, s, d):
    """The line integral from ``s`` (3,) along ``d`` (3,) (voxel indices per mm of the ray)
    through ``vol`` (M, B, C), its first axis the ray's main one (``|d[0]|`` the largest), its
    in-slice borders one voxel of zeros: Joseph's sum of bilinear samples over the slices, times
    mm per slice."""
    d0 = d[0]
    if d0 == 0.0:
        return 0.0
    # The ray's range (mm) where both in-slice samples' corners lie within the volume (its
    # zero border holds the rest) and ahead of the source.
    t_lo, t_hi = 0.0, np.inf
    for k in (1, 2):
        lo, hi = 0.0, vol.shape[k] - 1.000001
        if d[k] == 0.0:
            if s[k] < lo or s[k] >= hi:
                return 0.0
            continue
        t1, t2 = (lo - s[k]) / d[k], (hi - s[k]) / d[k]
        t_lo, t_hi = max(t_lo, min(t1, t2)), min(t_hi, max(t1, t2))
    if t_hi <= t_lo:
        return 0.0
    m1, m2 = s[0] + t_lo * d0, s[0] + t_hi * d0
    m_lo = max(0, int(np.ceil(min(m1, m2))))
    m_hi = min(vol.shape[0] - 1, int(np.floor(max(m1, m2))))
    db, dc = d[1] / d0, d[2] / d0  # in-slice indices per slice
    total = 0.0
    for m in range(m_lo, m_hi + 1):
        x = s[1] + (m - s[0]) * db
        y = s[2] + (m - s[0]) * dc
        xi, yi = int(x), int(y)  # x, y >= 0 here: int() floors
        fx, fy = x - xi, y - yi
        lo = vol[m, xi, yi] + fy * (vol[m, xi, yi + 1] - vol[m, xi, yi])
        hi = vol[m, xi + 1, yi] + fy * (vol[m, xi + 1, yi + 1] - vol[m, xi + 1, yi])
        total += lo + fx * (hi - lo)
    return total / abs(d0)


@numba.njit(cache=True, parallel=True)
def joseph_project(vols, axes, source_ijk, RM, sid_mm, pix_mm, n, cu, cv, spans):
    """Line integrals (n, n) of a volume along the rays of a flat detector, on the pixels of
    each row's span (zero elsewhere).

    Parameters
    ----------
    vols : tuple of three (M, B, C) float32 ndarrays
        The volume with each axis first in turn (:func:`slab_volumes`).
    axes : (3, 3) int64 ndarray
        Row a: the volume's axes in the order ``vols[a]`` holds them.
    source_ijk : (3,) float64 ndarray
        The source in the volume's voxel indices (its border included).
    RM : (3, 3) float64 ndarray
        The C-arm's axes (u, v, beam) into voxel indices per mm: ``M @ R_ct_carm``.
    sid_mm, pix_mm : float
        Source to detector, pixel size at the detector (mm).
    n : int
        Pixels a side (rows are v).
    cu, cv : float
        The principal point (pixels at ``n`` a side: column, row), where the C-arm's z axis
        meets the detector.
    spans : (n, 2) int64 ndarray
        Row r's pixels rendered: columns ``spans[r, 0]`` to ``spans[r, 1] - 1`` (a
        registration compares only where its region projects: :func:`row_spans`).
    """
    out = np.zeros((n, n))
    # The order of the rays: consecutive rays a pixel apart along the image axis that moves
    # their crossings along the volume's contiguous (last) axis, so that they read the same
    # cache lines (at 128 px a pixel is ~1.7 voxels at the patient: along the other axis each
    # ray's 2 x 2 samples would lie in lines of their own). Each ray's sum is unchanged.
    rows_inner = abs(RM[2, 1]) >= abs(RM[2, 0])
    for p in numba.prange(n):
        d, dd, ss = np.empty(3), np.empty(3), np.empty(3)
        for q in range(n):
            r, col = (q, np.int64(p)) if rows_inner else (np.int64(p), q)
            if col < spans[r, 0] or col >= spans[r, 1]:
                continue
            u, v = (col - cu) * pix_mm, (r - cv) * pix_mm
            norm = np.sqrt(u * u + v * v + sid_mm * sid_mm)
            a = 0
            for k in range(3):
                d[k] = (RM[k, 0] * u + RM[k, 1] * v + RM[k, 2] * sid_mm) / norm
                if abs(d[k]) > abs(d[a]):
                    a = k
            for k in range(3):
                dd[k], ss[k] = d[axes[a, k]], source_ijk[axes[a, k]]
            if a == 0:
                out[r, col] = _ray(vols[0], ss, dd)
            elif a == 1:
                out[r, col] = _ray(vols[1], ss, dd)
            else:
                out[r, col] = _ray(vols[2], ss, dd)
    return out


AXES = np.array([[0, 1, 2], [1, 0, 2], [2, 0, 1]], np.int64)


def slab_volumes(mu: np.ndarray) -> tuple:
    """``mu`` (I, J, K) padded with one voxel of zeros on each side, and three views of it
    with each axis first in turn (:data:`AXES`; views, not copies: the in-slice samples of
    the main axis stay neighbours in memory for all but the fastest axis)."""
    padded = np.pad(np.asarray(mu, np.float32), 1)
    return tuple(padded.transpose(AXES[a]) for a in range(3))


def row_spans(support: np.ndarray | None, n: int) -> np.ndarray:
    """Each row's columns to render (n, 2) int64, ``[first, last + 1)``: the whole row
    (``support`` None), else from the first to the last pixel of ``support`` (n, w) bool in
    that row (an empty row: none)."""
    spans = np.zeros((n, 2), np.int64)
    if support is None:
        spans[:, 1] = n
        return spans
    rows, width = np.flatnonzero(support.any(axis=1)), support.shape[1]
    spans[rows, 0] = np.argmax(support[rows], axis=1)
    spans[rows, 1] = width - np.argmax(support[rows, ::-1], axis=1)
    return spans
