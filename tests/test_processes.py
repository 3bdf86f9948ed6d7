"""Child processes of a command: a pool started after a numba parallel kernel ran in the parent
still runs its own kernels (a forked child inherits the parent's threading layer half-alive:
the demo's C-arm stage was 'interrupted' whenever a DRR had been rendered before it)."""

from __future__ import annotations

import numpy as np

from common.processes import child_pool, parallel_map


def _render(seed: int) -> float:
    from navigation.imaging.carm import CArm, attenuation, render_drr, shot_at

    rng = np.random.default_rng(seed)
    hu = rng.uniform(-1000, 1500, (24, 24, 24)).astype(np.float32)
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    shot = shot_at(CArm(pixels=32), "ap", np.array([-12.0, -12.0, 12.0]))
    return float(np.sum(render_drr(attenuation(hu), affine, shot, [])))


def test_a_pool_after_a_parallel_kernel_runs_its_own_kernels():
    here = _render(3)  # the parent's threading layer is up
    with child_pool(1) as pool:
        there = pool.submit(_render, 3).result(timeout=300)
    assert there == here
    assert parallel_map(_render, [1, 2], workers=2) == [_render(1), _render(2)]
