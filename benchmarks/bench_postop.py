"""Post-operative check benchmark (issue 22): placed screws measured from AP and lateral shots
against the truth, the known-component fit beside the shadows' back-projected lines alone (the
classic measurement), and the refusals of shots that do not fit their CT."""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _setup():
    from navigation.planning.autoplan import plan_vertebra_full
    from phantoms.ct import phantom_ct
    from phantoms.spine import build_phantom

    def scan(seed: int):
        phantom = build_phantom(["L2", "L3", "L4"], seed)
        levels = [(r.name, r.outer, r.inner) for r in phantom.levels]
        plate = phantom.truth["base_plate"]["top_y_mm"]
        return phantom, phantom_ct(levels, phantom.fiducials, plate, np.random.default_rng(seed))

    phantom, ct = scan(1)
    plans = [t for r in phantom.levels for t in plan_vertebra_full(r.outer, r.name).trajectories]
    return ct, plans


def placed(plans, rng, entry_mm: float = 1.0, angle_deg: float = 2.0) -> dict:
    """The screws as placed (ct): each planned entry moved ``entry_mm`` RMS per axis, its axis
    turned ``angle_deg`` RMS per axis."""
    from scipy.spatial.transform import Rotation

    out = {}
    for t in plans:
        axis = (t.tip_ct - t.entry_ct) / np.linalg.norm(t.tip_ct - t.entry_ct)
        turn = Rotation.from_rotvec(np.radians(angle_deg) * rng.normal(size=3))
        head = t.entry_ct + rng.normal(0.0, entry_mm, 3)
        out[t.name] = (head, head + turn.apply(axis) * t.screw.length_mm, t.screw.diameter_mm)
    return out


def load_shots(paths, ct, P_error=None):
    """The check's shots from files (``P_error``: a rigid error (4, 4) in the second shot's
    recorded pose)."""
    from navigation.formats.carm import read_shot
    from navigation.imaging.carm import CArm, attenuation
    from navigation.imaging.postop_shots import postop_shot

    mu = attenuation(ct.hu)
    out = []
    for k, path in enumerate(paths):
        L, g = read_shot(path)
        P = g["P"] if (P_error is None or k == 0) else g["P"] @ P_error
        out.append(postop_shot(L, mu, ct.affine, P, CArm(), g["view"], g["saturated"]))
    return out


def _measure(shots, rows, truth, missing, errors: dict, absent: list, seconds: list) -> None:
    """Each screw measured with the refinement and with its lines alone: its head, tip and
    axis errors against ``truth`` appended to ``errors``; the screw not placed counted in
    ``absent`` ([found, of]); the refined check's time appended to ``seconds``."""
    from navigation.imaging.postop import check_screws

    for refine, key in ((True, "refined"), (False, "lines")):
        t0 = time.perf_counter()
        measured = check_screws(shots, rows, refine=refine)
        if refine:
            seconds.append(time.perf_counter() - t0)
        for m in measured:
            if m.name == missing:
                absent[1] += refine
                absent[0] += refine and m.status == "absent"
                continue
            head, tip, _ = truth[m.name]
            w_true = (tip - head) / np.linalg.norm(tip - head)
            w = (m.tip_ct - m.head_ct) / np.linalg.norm(m.tip_ct - m.head_ct)
            errors[key].append(
                (
                    np.linalg.norm(m.head_ct - head),
                    np.linalg.norm(m.tip_ct - tip),
                    np.degrees(np.arccos(np.clip(w @ w_true, -1, 1))),
                )
            )


def _wrong_inputs(ct, paths, rows, truth, rng, refusals: dict, moved_errors: list) -> None:
    """A lateral whose recorded pose is 2 mm from where it was taken (across its beam, a
    direction drawn per trial; the registration's or the tracking's error): aligned and
    measured, its worst end error appended to ``moved_errors``. What must be refused (counted
    in ``refusals``): 8 mm off (another pose); this CT turned upside down or flipped front to
    back (another orientation)."""
    from common.errors import InputError
    from navigation.imaging.postop import check_screws, element_px
    from navigation.imaging.postop_shots import aligned
    from robot.transforms import make_transform

    d = rng.normal(size=2)
    d /= np.linalg.norm(d)
    cranial = type(ct)(ct.hu[:, :, ::-1].copy(), ct.labels, ct.affine)
    anterior = type(ct)(ct.hu[:, ::-1].copy(), ct.labels, ct.affine)
    for key, candidate, P_error in (
        ("moved 2 mm", ct, make_transform(np.eye(3), np.r_[0.0, 2.0 * d])),
        ("moved 8 mm", ct, make_transform(np.eye(3), np.r_[0.0, 8.0 * d])),
        ("upside down", cranial, None),
        ("front to back", anterior, None),
    ):
        try:
            bad = load_shots(paths, candidate, P_error)
            size = element_px(bad, rows)
            bad = [aligned(s, size, rows, str(paths[k])) for k, s in enumerate(bad)]
            measured = check_screws(bad, rows)
        except InputError:
            refusals[key] += 1
            continue
        if key == "moved 2 mm":
            for m in measured:
                if m.status == "measured":
                    head, tip, _ = truth[m.name]
                    moved_errors.append(
                        max(np.linalg.norm(m.head_ct - head), np.linalg.norm(m.tip_ct - tip))
                    )


def _stats(errors: dict) -> dict:
    stats = {}
    for key, e in errors.items():
        e = np.array(e)
        stats[key] = {
            "head_median_mm": float(np.median(e[:, 0])),
            "head_p95_mm": float(np.percentile(e[:, 0], 95)),
            "tip_median_mm": float(np.median(e[:, 1])),
            "tip_p95_mm": float(np.percentile(e[:, 1], 95)),
            "angle_median_deg": float(np.median(e[:, 2])),
            "angle_p95_deg": float(np.percentile(e[:, 2], 95)),
            "screws": len(e),
        }
    return stats


def _table(m: dict, stats: dict, trials: int) -> None:
    from benchmarks.common import print_table

    def cell(key: str, what: str) -> str:
        unit = "deg" if what == "angle" else "mm"
        s = stats[key]
        return f"{s[f'{what}_median_{unit}']:.2f} ({s[f'{what}_p95_{unit}']:.2f})"

    print_table(
        f"post-operative check (issue 22): AP + lateral 512 px, {trials} trials, "
        f"{stats['refined']['screws']} screws placed 1 mm / 2 deg RMS off plan",
        [
            (
                "head error vs truth, median (p95), mm",
                cell("refined", "head"),
                f"lines alone: {cell('lines', 'head')}",
                "",
            ),
            (
                "tip error vs truth, median (p95), mm",
                cell("refined", "tip"),
                f"lines alone: {cell('lines', 'tip')}",
                "",
            ),
            (
                "axis error vs truth, median (p95), deg",
                cell("refined", "angle"),
                f"lines alone: {cell('lines', 'angle')}",
                "",
            ),
            ("a screw not placed: reported absent", m["absent_found"], "", "all"),
            (
                "lateral's pose 2 mm off: refused; worst end error, median (max), mm",
                f"{m['refused']['moved 2 mm']}; {m['moved_2mm_worst_end_median_mm']:.2f} "
                f"({m['moved_2mm_worst_end_max_mm']:.2f})",
                "",
                "none refused; as accurate",
            ),
            (
                "refused: lateral's pose 8 mm off; CT upside down; front to back",
                "; ".join(m["refused"][k] for k in ("moved 8 mm", "upside down", "front to back")),
                "",
                "all",
            ),
            (
                "time per check (6 screws, after the two DRRs), median s",
                f"{m['seconds_median']:.1f}",
                "",
                "",
            ),
        ],
    )


def run(trials: int = 20, out: str | None = None) -> dict:
    from navigation.imaging.postop import element_px
    from navigation.imaging.postop_shots import aligned
    from phantoms.fluoroscopy import take_shots

    ct, plans = _setup()
    rows = [(t.name, t.entry_ct, t.tip_ct, t.screw.diameter_mm, t.screw.length_mm) for t in plans]
    errors = {"refined": [], "lines": []}
    absent, seconds = [0, 0], []
    refusals = {"moved 2 mm": 0, "moved 8 mm": 0, "upside down": 0, "front to back": 0}
    moved_errors = []
    with tempfile.TemporaryDirectory() as tmp:
        for trial in range(trials):
            rng = np.random.default_rng([23, trial])
            truth = placed(plans, rng)
            missing = plans[trial % len(plans)].name if trial % 4 == 3 else None
            screws = [v for k, v in truth.items() if k != missing]
            paths = take_shots(ct, screws, rng, Path(tmp), jitter_mm=5.0, stem=f"t{trial}_")
            shots = load_shots(paths, ct)
            size = element_px(shots, rows)
            shots = [aligned(s, size, rows, str(paths[k])) for k, s in enumerate(shots)]
            _measure(shots, rows, truth, missing, errors, absent, seconds)
            _wrong_inputs(ct, paths, rows, truth, rng, refusals, moved_errors)
            print(json.dumps({"trial": trial, "refusals": refusals}), file=sys.stderr, flush=True)
    stats = _stats(errors)
    m = {
        **stats,
        "absent_found": f"{absent[0]} of {absent[1]}",
        "refused": {k: f"{v} of {trials}" for k, v in refusals.items()},
        "moved_2mm_worst_end_median_mm": float(np.median(moved_errors)) if moved_errors else None,
        "moved_2mm_worst_end_max_mm": float(np.max(moved_errors)) if moved_errors else None,
        "seconds_median": float(np.median(seconds)),
    }
    _table(m, stats, trials)
    if out:
        Path(out).write_text(json.dumps(m, indent=1))
    return m


if __name__ == "__main__":
    run(int(sys.argv[1]) if len(sys.argv) > 1 else 20, sys.argv[2] if len(sys.argv) > 2 else None)
