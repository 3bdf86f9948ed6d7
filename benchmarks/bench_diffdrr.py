"""DRR speed beside RTK's Joseph forward projector (issue 35, in one run: ``ours``) and
DiffDRR (issue 22) on this CPU: the same CT, the same detector (512 and 128 px over 300 mm
at 1000 mm), an AP and an oblique shot.

DiffDRR needs PyTorch, which the product does not depend on; it runs in a venv of its own:

    python -m benchmarks.bench_diffdrr ours DIR     # a new DIR: its ct.nii.gz; ours beside RTK
    PYTHONPATH=. /path/to/torch-venv/bin/python -m benchmarks.bench_diffdrr peer DIR
    python -m benchmarks.bench_diffdrr table DIR    # both, side by side

The peer half imports nothing of the product (numpy, torch, diffdrr and the benchmarks'
timing helper only).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from benchmarks.common import median_seconds

SIZES = ((512, 5), (128, 15))  # pixels a side, repeats (the median is taken)


def _paired_seconds(fns: dict, repeats: int) -> dict:
    """Median wall and CPU seconds of each of ``fns`` (name -> callable), run in turn within
    each repeat (after one warm-up each): a busy machine slows them alike."""
    import time

    import numpy as np

    for fn in fns.values():
        fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: (float(np.median(wall[k])), float(np.median(cpu[k]))) for k in fns}


def _phantom_ct(folder: Path):
    """The phantom L1-L6's CT (seed 1, noise seed 0), written as ``folder/ct.nii.gz``."""
    import nibabel as nib
    import numpy as np

    from phantoms.ct import phantom_ct
    from phantoms.spine import build_phantom

    phantom = build_phantom(["L1", "L2", "L3", "L4", "L5", "L6"], 1)
    ct = phantom_ct(
        [(r.name, r.outer, r.inner) for r in phantom.levels],
        phantom.fiducials,
        phantom.truth["base_plate"]["top_y_mm"],
        np.random.default_rng(0),
    )
    folder.mkdir(parents=True)  # a folder of its own: nothing of anyone's is replaced
    nib.save(nib.Nifti1Image(ct.hu.astype(np.int16), ct.affine), folder / "ct.nii.gz")
    return ct


def _shot_figures(mu, affine, laid_out, volume, shot, n: int, repeats: int) -> dict:
    """One shot at ``n`` px: the three renderers' paired times and the images' difference."""
    import numpy as np

    from benchmarks.rtk_peer import rtk_project
    from navigation.imaging.carm import drr_of_slabs, render_drr

    R, src = shot.T_ct_carm[:3, :3], shot.source_ct
    fns = {
        "ours": lambda: render_drr(mu, affine, shot, pixels=n),
        "prepared": lambda: drr_of_slabs(*laid_out, shot, n),
        "rtk": lambda: rtk_project(volume, src, R, 1000.0, 300.0, n),
    }
    times = _paired_seconds(fns, repeats)
    a, b = fns["ours"](), fns["rtk"]()
    return {
        "ours_s": times["ours"],
        "rtk_s": times["rtk"],
        "prepared_s": times["prepared"],
        "max_abs_diff": float(np.abs(a - b).max()),
        "mean_abs_diff": float(np.abs(a - b).mean()),
        "max_line_integral": float(b.max()),
    }


def _ours_rows(out: dict) -> list[tuple]:
    rows = []
    for key, r in out.items():
        if not isinstance(r, dict):
            continue
        view, n = key.rsplit("_", 1)
        (ow, oc), (pw, pc), (rw, rc) = r["ours_s"], r["prepared_s"], r["rtk_s"]
        rows.append(
            (
                f"DRR {n} x {n}, {view}, the phantom L1-L6 ({'x'.join(map(str, out['shape']))}), "
                "its volume laid out once as RTK's is (as registration renders): wall; CPU (s)",
                f"{pw:.3f}; {pc:.3f}",
                f"RTK Joseph: {rw:.3f}; {rc:.3f} (ours / RTK x{pw / rw:.2f}; x{pc / rc:.2f})",
                "<= x1.5",
            )
        )
        rows.append(
            (
                "  the same, render_drr from the CT array (cut to matter, laid out, per call)",
                f"{ow:.3f}; {oc:.3f}",
                f"x{ow / rw:.2f}; x{oc / rc:.2f}",
                "",
            )
        )
        rows.append(
            (
                f"  image against RTK's, {n} px: max; mean |difference| (line integral)",
                f"{r['max_abs_diff']:.4f}; {r['mean_abs_diff']:.5f}",
                f"of a largest {r['max_line_integral']:.2f}",
                "",
            )
        )
    w, c = out["rtk_import_s"]
    rows.append(("RTK's import (all of ITK): wall; CPU (s)", "", f"{w:.1f}; {c:.1f}", ""))
    return rows


def ours(folder: Path) -> dict:
    """The product's DRR beside RTK's Joseph forward projector (``benchmarks.rtk_peer``) in
    the same run, alternating, at 512 and 128 px: medians of wall and CPU time, the images'
    difference, and RTK's import (it loads all of ITK)."""
    import time

    import numpy as np

    from benchmarks.common import print_table
    from benchmarks.rtk_peer import rtk_volume
    from navigation.imaging.carm import CArm, attenuation, shot_at
    from navigation.imaging.drr_kernel import slab_volumes

    ct = _phantom_ct(folder)
    mu = attenuation(ct.hu)
    centre = (ct.affine @ np.r_[(np.array(ct.hu.shape) - 1) / 2.0, 1.0])[:3] * [-1, -1, 1]
    out = {"shape": list(ct.hu.shape)}
    t0, c0 = time.perf_counter(), time.process_time()
    volume = rtk_volume(mu, ct.affine)  # the first itk call loads ITK and RTK
    out["rtk_import_s"] = (time.perf_counter() - t0, time.process_time() - c0)
    # The product's volume laid out once, as RTK's is and as registration renders it (the
    # whole CT, uncropped, like RTK's).
    A_inv = np.linalg.inv(ct.affine)
    laid_out = (slab_volumes(mu), A_inv[:3, :3] @ np.diag([-1.0, -1.0, 1.0]), A_inv[:3, 3])
    for view in ("ap", "oblique:30"):
        for n, repeats in SIZES:
            shot = shot_at(CArm(), view, centre)
            out[f"{view}_{n}"] = _shot_figures(mu, ct.affine, laid_out, volume, shot, n, repeats)
            if view == "ap":
                out[f"ours_{n}_s"] = out[f"{view}_{n}"]["ours_s"][0]  # the DiffDRR table's column
    (folder / "ours.json").write_text(json.dumps(out))
    print_table(
        "The product's DRR beside RTK's Joseph forward projector (issue 35)", _ours_rows(out)
    )
    return out


def peer(folder: Path) -> dict:
    import torch
    from diffdrr.data import read
    from diffdrr.drr import DRR

    torch.set_num_threads(2)
    subject = read(str(folder / "ct.nii.gz"))
    rotations = torch.tensor([[0.0, 0.0, 0.0]])
    translations = torch.tensor([[0.0, 600.0, 0.0]])  # the source 600 mm from the isocentre
    out = {"torch": torch.__version__}
    for renderer in ("siddon", "trilinear"):
        for n, repeats in SIZES:
            drr = DRR(subject, sdd=1000.0, height=n, delx=300.0 / n, renderer=renderer)

            def render(drr=drr) -> None:
                with torch.no_grad():
                    img = drr(
                        rotations, translations, parameterization="euler_angles", convention="ZXY"
                    )
                assert float(img.sum()) > 0

            out[f"{renderer}_{n}_s"] = median_seconds(render, repeats)
    (folder / "peer.json").write_text(json.dumps(out))
    return out


def table(folder: Path) -> None:
    from benchmarks.common import print_table

    a = json.loads((folder / "ours.json").read_text())
    b = json.loads((folder / "peer.json").read_text())
    rows = []
    for n, _ in SIZES:
        rows.append(
            (
                f"DRR {n} x {n}, AP, the phantom L1-L6 ({'x'.join(map(str, a['shape']))}) (s)",
                f"{a[f'ours_{n}_s']:.2f}",
                f"DiffDRR (torch {b['torch']}, 2 threads): Siddon {b[f'siddon_{n}_s']:.2f} "
                f"(x{b[f'siddon_{n}_s'] / a[f'ours_{n}_s']:.2f}), trilinear "
                f"{b[f'trilinear_{n}_s']:.2f} (x{b[f'trilinear_{n}_s'] / a[f'ours_{n}_s']:.2f})",
                "",
            )
        )
    print_table("DRR beside DiffDRR on this CPU (issue 22)", rows)


if __name__ == "__main__":
    {"ours": ours, "peer": peer, "table": table}[sys.argv[1]](Path(sys.argv[2]))
