"""Navigation benchmarks (issue 5): TRE prediction, triangulation, tracking, planning."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh

from benchmarks.common import median_seconds, print_table
from navigation.formats.mesh import load_mesh
from navigation.planning.autoplan import plan_vertebra
from navigation.planning.margins import cylinder_surface, screw_margins
from navigation.planning.raycast import raycasting_scene
from navigation.registration.paired_points import predicted_tre
from navigation.registration.rigid import rigid_fit
from navigation.registration.stereo import default_rig
from navigation.registration.tracking import detect_blobs, match_stereo, track_frame, triangulate
from phantoms.formats import read_truth
from phantoms.markers import (
    PLATE_FIDUCIALS_MM,
    REF_MARKERS_MM,
    ROBOT_MARKERS_MM,
    SPHERE_DIAMETER_MM,
)
from phantoms.optical_tracker import render_stereo
from phantoms.spine import build_phantom, write_phantom
from robot.transforms import pose_to_matrix, transform_points

LAYOUTS = {
    "phantom plate (8)": np.array(PLATE_FIDUCIALS_MM),
    "planar square (4)": np.array([[50, 0, 50], [-50, 0, 50], [-50, 0, -50], [50, 0, -50.0]]),
    "one-sided cluster (6)": np.array(
        [[60, 0, 0], [80, 10, 20], [70, -10, 40], [90, 5, -20], [65, 20, 10], [85, -15, -10.0]]
    ),
}
TARGETS = np.array([[0.0, 10.0, 0.0], [15.0, 20.0, 60.0], [-20.0, 15.0, -70.0]])


def tre_vs_monte_carlo(trials: int = 2000, fle: float = 0.25) -> float:
    rng = np.random.default_rng(0)
    worst = 0.0
    for fid in LAYOUTS.values():
        sq = np.zeros(len(TARGETS))
        for _ in range(trials):
            noisy = fid + rng.normal(0, fle / np.sqrt(3), fid.shape)
            T = rigid_fit(noisy, fid).T
            sq += np.sum((transform_points(T, TARGETS) - TARGETS) ** 2, axis=1)
        mc = np.sqrt(sq / trials)
        worst = max(worst, float(np.max(np.abs(predicted_tre(fid, TARGETS, fle) / mc - 1.0))))
    return worst


def triangulation_vs_distance(rig) -> dict[float, float]:
    rng = np.random.default_rng(1)
    # A staggered layout: no two markers share an epipolar line (rows along the baseline
    # would be ambiguous for any stereo matcher).
    gx = np.tile(np.linspace(-150, 150, 8), 5) + np.repeat(np.linspace(0, 30, 5), 8)
    gy = np.linspace(-110, 110, 40)
    out = {}
    for z in (1000.0, 1500.0, 2000.0, 2500.0):
        errs = []
        for _ in range(5):
            pts = np.column_stack([gx, gy, np.full(40, z)])
            pts[:, :2] += rng.normal(0, 3.0, (40, 2))
            left, right = render_stereo(rig, pts, SPHERE_DIAMETER_MM / 2, rng)
            ul, ur = (
                rig.left.undistort(detect_blobs(left)),
                rig.right.undistort(detect_blobs(right)),
            )
            pairs = match_stereo(rig, ul, ur)
            tri, _ = triangulate(rig, ul[[i for i, _ in pairs]], ur[[j for _, j in pairs]])
            errs.append(np.linalg.norm(tri[:, None] - pts[None], axis=2).min(axis=1))
        out[z] = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    return out


def tracking_frame_time(rig) -> tuple[float, float]:
    geoms = {
        "ref": np.array(REF_MARKERS_MM),
        "robot": np.array(ROBOT_MARKERS_MM),
        "probe": np.array([[0.0, 0, 0], [0, 40, 0], [0, 10, 70]]),
    }
    poses = [
        pose_to_matrix(np.array(p))
        for p in (
            [-60, 40, 1500, 0.3, 1.25, -0.1],
            [90, -30, 1400, 0.4, 1.2, 0.6],
            [0, 110, 1600, 0.1, 1.3, 0.2],
        )
    ]
    pts = np.vstack([transform_points(T, g) for T, g in zip(poses, geoms.values(), strict=True)])
    left, right = render_stereo(rig, pts, SPHERE_DIAMETER_MM / 2, np.random.default_rng(2))
    ours = median_seconds(lambda: track_frame(rig, left, right, geoms), 20)
    params = cv2.SimpleBlobDetector_Params()
    params.filterByColor, params.blobColor = True, 255
    detector = cv2.SimpleBlobDetector_create(params)
    peer = median_seconds(lambda: (detector.detect(left), detector.detect(right)), 20)
    return ours, peer


def _phantom_plans(folder: Path) -> dict[str, float]:
    """The six-level phantom (seed 11) planned level by level from its STL files: the plans'
    offset and angle from the true axes, their grades and margins, the median plan time."""
    write_phantom(build_phantom(["L1", "L2", "L3", "L4", "L5", "L6"], seed=11), folder)
    offsets, angles, grades, margins = [], [], [], []
    truth = read_truth(folder / "truth.json")
    plan_times = []
    for lvl in truth["levels"]:
        mesh = load_mesh(folder / f"{lvl['level']}_outer.stl")
        t0 = time.perf_counter()
        plans = plan_vertebra(mesh, lvl["level"])
        plan_times.append(time.perf_counter() - t0)
        for p in plans:
            gt = next(g for g in lvl["pedicles"] if g["side"] == p.info["side"])
            offsets.append(
                np.linalg.norm(
                    np.cross(np.array(gt["isthmus_center_mm"]) - p.entry_ct, p.direction)
                )
            )
            angles.append(np.rad2deg(np.arccos(np.clip(p.direction @ np.array(gt["axis"]), -1, 1))))
            grades.append(p.info["margins"]["grade"])
            margins.append(p.info["margins"]["margin_mm"])
    return {
        "plan_s": float(np.median(plan_times)),
        "offset_max": float(np.max(offsets)),
        "angle_max": float(np.max(angles)),
        "grade_a": float(np.mean([g == "A" for g in grades])),
        "margin_min": float(np.min(margins)),
        "margin_median": float(np.median(margins)),
    }


def _margin_times(folder: Path) -> dict[str, float]:
    """The margins of L3's planned pair (s, median), and open3d's signed distance against
    trimesh's on 500 of its screw's surface points (the ratio)."""
    mesh = load_mesh(folder / "L3_outer.stl")
    scene = raycasting_scene(mesh)
    p0 = plan_vertebra(mesh, "L3")
    margin_time = median_seconds(
        lambda: [
            screw_margins(scene, p.entry_ct, p.direction, p.screw.length_mm, p.screw.diameter_mm)
            for p in p0
        ],
        10,
    )
    pts = cylinder_surface(
        p0[0].entry_ct, p0[0].direction, p0[0].screw.length_mm, p0[0].screw.diameter_mm / 2
    )[:500]
    o3d_t = median_seconds(lambda: scene.compute_signed_distance(pts.astype(np.float32)), 5)
    tm_t = median_seconds(lambda: trimesh.proximity.signed_distance(mesh, pts), 1)
    return {"margins_s": margin_time, "sd_ratio": tm_t / o3d_t}


def _table(res: dict[str, float], tri: dict) -> None:
    print_table(
        "Navigation (issue 5)",
        [
            (
                "predicted TRE vs 2,000-trial Monte Carlo, 3 layouts x 3 targets",
                f"worst {100 * res['tre_worst_rel']:.1f} % apart",
                "",
                "<= 5 %",
            ),
            (
                "triangulated marker RMS error at 1.0 / 1.5 / 2.0 / 2.5 m (mm)",
                " / ".join(f"{v:.3f}" for v in tri.values()),
                "grows with distance",
                "Vega ~0.1",
            ),
            (
                "one tracking frame, 2 images, 3 bodies (ms)",
                f"{1e3 * res['frame_s']:.1f}",
                f"OpenCV SimpleBlobDetector alone {1e3 * res['blob_peer_s']:.1f}",
                "<= 20",
            ),
            ("margins of a planned screw pair (ms)", f"{1e3 * res['margins_s']:.1f}", "", "<= 100"),
            (
                "signed distance, open3d vs trimesh (500 points)",
                "open3d",
                f"trimesh x{res['sd_ratio']:.0f} slower",
                "",
            ),
            ("automatic plan of one vertebra, both pedicles (s)", f"{res['plan_s']:.2f}", "", ""),
            ("auto plans, 12 pedicles: grade A", f"{100 * res['grade_a']:.0f} %", "", "100 %"),
            (
                "auto plans: max offset from the true axis / max angle",
                f"{res['offset_max']:.2f} mm / {res['angle_max']:.2f} deg",
                "",
                "<= 2 mm / 5 deg",
            ),
            (
                "auto plans: cortical margin min / median (mm)",
                f"{res['margin_min']:.2f} / {res['margin_median']:.2f}",
                "",
                "> 0",
            ),
        ],
    )


def run() -> dict[str, float]:
    rig = default_rig()
    res: dict[str, float] = {"tre_worst_rel": tre_vs_monte_carlo()}
    tri = triangulation_vs_distance(rig)
    res["frame_s"], res["blob_peer_s"] = tracking_frame_time(rig)
    with tempfile.TemporaryDirectory() as tmp:
        plans = _phantom_plans(Path(tmp))
        times = _margin_times(Path(tmp))
    res.update(
        plan_s=plans["plan_s"],
        margins_s=times["margins_s"],
        offset_max=plans["offset_max"],
        angle_max=plans["angle_max"],
        grade_a=plans["grade_a"],
        margin_min=plans["margin_min"],
        margin_median=plans["margin_median"],
        sd_ratio=times["sd_ratio"],
    )
    _table(res, tri)
    for z, v in tri.items():
        res[f"tri_{int(z)}"] = v
    return res


if __name__ == "__main__":
    run()
