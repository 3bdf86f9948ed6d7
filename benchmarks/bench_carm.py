"""C-arm benchmark (issue 22): the phantom's CT, and DRRs of it at 512 x 512 (a shot a surgeon
reads) and 128 x 128 (what 2D/3D registration renders at each step)."""

from __future__ import annotations

import time

import numpy as np

from benchmarks.common import median_seconds, print_table


def run() -> dict[str, float]:
    from navigation.imaging.carm import CArm, attenuation, render_drr, shot_at
    from phantoms.ct import phantom_ct
    from phantoms.spine import build_phantom

    phantom = build_phantom(["L1", "L2", "L3", "L4", "L5", "L6"], 1)
    t0 = time.perf_counter()
    ct = phantom_ct(
        [(r.name, r.outer, r.inner) for r in phantom.levels],
        phantom.fiducials,
        phantom.truth["base_plate"]["top_y_mm"],
        np.random.default_rng(0),
    )
    ct_s = time.perf_counter() - t0
    mu = attenuation(ct.hu)
    shot = shot_at(CArm(), "lateral", np.array([0.0, 10.0, 0.0]))
    screws = [
        (np.array([14.0, 24.0, z]), np.array([9.0, -1.0, z]), 5.0) for z in (-40.0, 0.0, 40.0)
    ]
    out = {"ct_s": ct_s}
    rows = [
        (
            f"the phantom's CT, L1-L6 ({'x'.join(map(str, ct.hu.shape))} voxels of 0.8 mm) (s)",
            f"{ct_s:.1f}",
            "",
            "",
        )
    ]
    for n, repeats, target in (
        (512, 3, "<= 5 s"),
        (128, 5, "<= 0.5 s (a registration renders ~100)"),
    ):
        ours = median_seconds(
            lambda n=n: render_drr(mu, ct.affine, shot, screws, pixels=n), repeats
        )
        peer = median_seconds(
            lambda n=n: render_drr(mu, ct.affine, shot, screws, pixels=n, threads=1, crop=False),
            max(1, repeats - 2),
        )
        out[f"drr_{n}_s"], out[f"drr_{n}_peer_s"] = ours, peer
        rows.append(
            (
                f"DRR {n} x {n}, lateral, 3 screws (s)",
                f"{ours:.2f}",
                f"one thread, the whole volume: {peer:.2f} (x{peer / ours:.2f})",
                target,
            )
        )
    rows.append(
        (
            "DiffDRR (the field's library) on this CPU",
            "not measured",
            "needs PyTorch (~700 MB), not a dependency of the product",
            "",
        )
    )
    print_table("C-arm (issue 22): the phantom's CT and its DRRs", rows)
    return out


if __name__ == "__main__":
    run()
