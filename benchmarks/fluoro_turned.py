"""2D/3D registration from starts turned about the pedicles' axis (issue 35): the tuning of
``navigation.imaging.fluoro_registration.TURN_DEG`` on ``bench_fluoro_independent``'s trials
(group 0 only).

    python -m benchmarks.fluoro_turned FIRST COUNT GROUP DEG

One JSON row per trial (printed), as ``bench_fluoro_independent``'s rows.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from benchmarks.bench_fluoro_independent import MAX_START_DEG, MAX_START_MM, _shots, _trial


def turned(first: int, count: int, group: int, deg: float) -> list[dict]:
    """Trials ``first``.. of ``group`` (independent shots), each from a start turned ``deg``
    about the pedicles' axis (the CT's left-right through the targets' centre) and moved by
    the trial's own translation draw: the starts the turned restarts are for (printed rows)."""
    from benchmarks.independent_scene import build_scene, start_offset
    from robot.transforms import make_transform, rotvec_to_matrix

    scene = build_scene()
    centre = scene.targets_ct.mean(axis=0)
    C, C_inv = make_transform(np.eye(3), centre), make_transform(np.eye(3), -centre)
    R = make_transform(
        rotvec_to_matrix(np.radians(deg) * np.array([1.0, 0.0, 0.0]))[0], np.zeros(3)
    )
    rows = []
    for trial in range(first, first + count):
        rng = np.random.default_rng([35, group, trial])
        kinds = [np.random.default_rng([35, group, trial, k]) for k in (1, 2)]
        shots = _shots(scene, rng, kinds)["independent"]
        offset, mm, _ = start_offset(rng, MAX_START_MM, MAX_START_DEG)
        offset[:3, :3] = np.eye(3)  # the trial's translation, turned about the pedicles' axis
        start = scene.T_ref_ct @ C @ offset @ R @ C_inv
        tre, accepted, sim, (_, cpu), seen = _trial(scene, shots, start)
        rows.append({"trial": trial, "group": group, "start_mm": mm, "turned_deg": deg})
        rows[-1] |= {"tre_mm": tre, "accepted": accepted, "similarity": sim, "cpu_seconds": cpu}
        rows[-1] |= seen
        print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    a = sys.argv[1:]
    turned(int(a[0]), int(a[1]), int(a[2]), float(a[3]))
