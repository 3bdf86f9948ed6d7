"""Phantom benchmark (issue 4): one vertebra meshed at 0.5 mm, narrow band vs dense sampling."""

from __future__ import annotations

import time

import numpy as np

from benchmarks.common import print_table
from phantoms.vertebra import _surface, bounds, mesh_vertebra, nominal_dims, vertebra_sdf


def dense_mesh(d, res: float = 0.5):
    """The peer: the same SDF sampled on the full grid, then the same marching cubes."""
    lo, hi = bounds(d)
    axes = [np.arange(lo[i], hi[i] + res, res, dtype=np.float32) for i in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    volume = vertebra_sdf(np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]), d).reshape(X.shape)
    origin = np.array([a[0] for a in axes], dtype=float)
    return _surface(volume, 0.0, origin, res, 500), _surface(volume, -d.cortex, origin, res, 200)


def run() -> dict[str, float]:
    d = nominal_dims("L4")
    ours, peer = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        meshes = mesh_vertebra(d)
        ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        outer, _ = dense_mesh(d)
        peer.append(time.perf_counter() - t0)
    same = abs(meshes.outer.volume - outer.volume) / outer.volume
    m = {
        "vertebra_s": float(np.median(ours)),
        "dense_s": float(np.median(peer)),
        "volume_difference": float(same),
    }
    print_table(
        "Phantom (issue 4): one vertebra (L4) at 0.5 mm, outer + inner surfaces",
        [
            (
                "mesh one vertebra (s, median of 3)",
                f"{m['vertebra_s']:.2f}",
                f"dense grid {m['dense_s']:.2f} (x{m['dense_s'] / m['vertebra_s']:.1f})",
                "<= 2 s",
            ),
            ("outer volume, narrow band vs dense", f"{100 * same:.4f} % apart", "", "same mesh"),
            (
                "triangles outer / inner",
                f"{len(meshes.outer.faces)} / {len(meshes.inner.faces)}",
                "",
                "",
            ),
        ],
    )
    return m


if __name__ == "__main__":
    run()
