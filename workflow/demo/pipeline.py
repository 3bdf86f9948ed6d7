"""``spine-nav demo``: the whole workflow on the built-in phantom and simulated hardware.

Calibrate (simulated laser-tracker session of an as-built robot, the full pipeline), plan both
pedicles of every lumbar level, track (rendered stereo images through the real tracking
pipeline) and register, guide the calibrated robot to each trajectory within its limits,
measure the tube before drilling, correct once, "drill" along the tube the as-built robot
really holds (beside it: the tracked C-arm calibrated, a pre-operative AP and lateral, and the
CT registered to them, 2D/3D, beside the fiducial registration), grade every screw on the
phantom's true cortex, check every screw on AP and lateral C-arm shots as the seed's
experiment did, and write the report, plan files, ``screws.csv`` and the 3D review.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.processes import child_pool
from navigation.formats.plan import save_plan
from navigation.formats.registration import save_registration
from navigation.formats.slicer import save_markups
from navigation.live.guidance import (
    DEFAULT_STANDOFF_MM,
    TrackedScene,
)
from navigation.registration.stereo import default_rig
from navigation.registration.tracking import TrackingError, track_frame
from navigation.tolerances import TOL
from phantoms.error_sources import ErrorSources, TrackerErrorModel, miscalibrated
from phantoms.markers import REF_MARKERS_MM, ROBOT_MARKERS_MM, SPHERE_DIAMETER_MM
from phantoms.optical_tracker import render_stereo
from phantoms.streams import ErrorStreams
from phantoms.surgical_scene import tracker_over_patient
from robot.default import default_robot
from robot.errors import UnreachableError
from robot.fk import forward_kinematics
from robot.formats import save_robot
from robot.guide import solve_guide_pose
from robot.kinematics import home_pose, inverse_kinematics
from robot.learned_seed import seed_network
from robot.transforms import invert_transform, pose_error, pose_to_matrix, transform_points
from robot.workspace import workspace_samples
from workflow.cli.options import progress, progress_bar
from workflow.demo.guidance import GuidedScrews
from workflow.demo.report import summary_text, write_report
from workflow.formats import load_review_data, write_review_data, write_screws_csv
from workflow.outputs import check_output_folder, output_folder
from workflow.review.scene import copy_for_review
from workflow.study.evaluation import HoldingArm, place_screws, register_trial

# The demo's screws.csv: the study's columns, then what the tracker saw before drilling.
TRACKED_COLUMNS = (
    "tracked_entry_error_before_mm",
    "tracked_angle_error_before_deg",
    "tracked_entry_error_after_mm",
    "screw",
    "planned_margin_mm",
    "required_margin_mm",
)
GEOMETRIES = {"ref": np.array(REF_MARKERS_MM), "robot_marker": np.array(ROBOT_MARKERS_MM)}


def robot_section(out: Path, seed: int) -> dict:
    """Kinematics round trip and guide-tube solves on the default robot."""
    robot = default_robot()
    save_robot(robot, out / "robot.json")
    seed_network(robot)
    pose, _ = workspace_samples(robot, 5000, np.random.default_rng(seed))
    T = pose_to_matrix(pose)
    t0 = time.perf_counter()
    fk = forward_kinematics(robot, inverse_kinematics(robot, T))
    fk_s = time.perf_counter() - t0
    dt, dr = pose_error(fk.T_home_platform, T)
    tip = home_pose(robot.params)[:3, 3] + robot.guide.tip_platform
    refused = ""
    try:
        solve_guide_pose(
            robot,
            tip + [0, 0, 25.0],
            np.array([np.sin(0.61), 0, np.cos(0.61)]),
            DEFAULT_STANDOFF_MM,
        )
    except UnreachableError as exc:
        refused = str(exc).split(": ", 1)[1]
    return {
        "poses": len(T),
        "fk_converged": int(fk.converged.sum()),
        "round_trip_max_mm": float(dt.max()),
        "round_trip_max_rad": float(dr.max()),
        "fk_poses_per_s": len(T) / fk_s,
        "refused_35deg": refused,
    }


def calibration_section(
    out: Path, seed: int, final: Path | None = None
) -> tuple[dict, object, object]:
    """Simulate the laser-tracker calibration of an as-built robot and calibrate it (LM),
    writing into ``out`` (the paths recorded in the robot file are under ``final``, where the
    output folder ends up)."""
    from calibration.formats import read_measurements, read_poses
    from calibration.pipeline import calibrate, sha256_files
    from calibration.report import write_calibrated_robot
    from workflow.study.world import calibration_poses, iso9283_session, simulate_session

    nominal = default_robot()
    folder = out / "calibration"
    as_built, p, m = simulate_session(nominal, seed, calibration_poses(nominal), folder)
    progress("calibration: identifying (LM, 5-fold validation, extended model tried)")
    outcome = calibrate(nominal, read_poses(p), read_measurements(m), method="lm", seed=seed)
    block = write_calibrated_robot(
        outcome,
        out / "calibrated_robot.json",
        sha256_files(p, m),
        {
            "poses": str((final or out) / p.relative_to(out)),
            "measurements": str((final or out) / m.relative_to(out)),
        },
        folder,
    )
    iso = iso9283_session(
        nominal,
        {"nominal": nominal, "calibrated": outcome.robot},
        as_built,
        np.random.default_rng(seed + 9283),
    )
    summary = {
        "iso9283": iso,
        "poses": len(block["poses_used"]),
        "rank": block["rank"],
        "parameters": block["parameters"],
        "model": block["model"],
        "tip_before_mm": block["heldout_tip_error_mm"]["before"]["rms"],
        "tip_after_mm": block["heldout_tip_error_mm"]["after"]["rms"],
        "deg_before": block["heldout_orientation_error_deg"]["before"]["rms"],
        "deg_after": block["heldout_orientation_error_deg"]["after"]["rms"],
        "noise_floor_mm": block["noise_floor"]["tip_mm"],
        "seconds": block["seconds"],
    }
    return summary, outcome.robot, as_built


def check_point(case, T_ref_ct: np.ndarray, sources, seed: int) -> dict:
    """A bone-fixed check point kept out of the registration (the middle level's spinous
    process tip), as the user picks it in the CT and touches it with the pointer: its
    ``(ct, ref)`` positions (a stream of its own, so the demo's other draws are unchanged)."""
    rng = np.random.default_rng(seed + 3000)
    levels = sorted({t.name.split()[0] for t in case.plans})
    vertices = np.asarray(case.outer[levels[len(levels) // 2]].vertices)
    tip_ct = vertices[np.argmax(vertices[:, 1])]  # the most posterior point: LPS +y
    ct = tip_ct + rng.normal(0, sources.ct_fle_mm / np.sqrt(3), 3)
    ref = transform_points(T_ref_ct, tip_ct[None])[0] + rng.normal(
        0, sources.pointer_fle_mm / np.sqrt(3), 3
    )
    return {"CP": (ct, ref)}


def track(
    rig, scene, q: np.ndarray, rng, tracker: TrackerErrorModel, real_rig=None
) -> TrackedScene:
    """Render both cameras' images of the two arrays (with the real, miscalibrated cameras
    ``real_rig``) and run the tracking pipeline (with the calibrated model ``rig``); the
    spheres appear where the tracker's systematic error field puts them (the images' noise
    is the jitter)."""
    true = scene.tracked(q, rng)
    pts = np.vstack(
        [
            transform_points(true.T_tracker_ref, GEOMETRIES["ref"]),
            transform_points(true.T_tracker_robot_marker, GEOMETRIES["robot_marker"]),
        ]
    )
    pts = pts + tracker.systematic(pts)
    left, right = render_stereo(real_rig or rig, pts, SPHERE_DIAMETER_MM / 2, rng)
    result = track_frame(rig, left, right, GEOMETRIES)
    for name in GEOMETRIES:
        if name not in result.bodies:
            raise TrackingError(f"{name} not tracked: {result.not_tracked.get(name)}")
    return TrackedScene(
        result.bodies["ref"].T_tracker_body, result.bodies["robot_marker"].T_tracker_body
    )


def run_demo(out: str | Path, seed: int = 1, overwrite: bool = False) -> int:
    """Run the demo; writes ``out`` (built in a temporary sibling and swapped into place when
    complete: a failed or killed demo leaves the previous output or nothing; ``overwrite``
    replaces a previous demo's folder only) and prints a summary."""
    final = Path(out)
    check_output_folder(final, "demo", overwrite=overwrite)
    with output_folder(final, "demo", overwrite=overwrite) as work:
        summary = _demo(work, final, seed)
    print(summary)
    return 0


def _demo(out: Path, destination: Path, seed: int) -> str:
    """The demo's steps, written into ``out``; returns the summary to print once ``out`` is in
    place at ``destination``."""
    t_start = time.perf_counter()
    w = _prepared(out, destination, seed)
    progress("pre-operative C-arm: calibrated on its phantom, AP + lateral, 2D/3D registration")
    from workflow.demo.preop import preop_section

    # Beside the guidance, in a process of its own (it reads the files written so far).
    preop_pool = child_pool(1)
    preop_job = preop_pool.submit(preop_section, out, w.case.folder, w.case.truth, w.T_ref_ct, seed)
    preop_pool.shutdown(wait=False)
    try:
        rows, review, sections, postop = _guided(out, w)
        preop = preop_job.result()
    finally:
        preop_job.cancel()
    save_robot(_display_robot(w.nominal, w.as_built), out / "as_built_display.json")
    # Paths relative to the review file itself: the output folder can be moved or shared.
    levels = sorted({t.name.split()[0] for t in w.case.plans})
    write_review_data(out / "review_data.json", levels, review, "phantom", "as_built_display.json")
    progress("review: meshcat scenes (static HTML), and a live session over OpenIGTLink")
    live = _review_and_live(out, review)
    seconds = time.perf_counter() - t_start
    args = (w.robot_info, w.cal_info, w.reg, rows, seconds)
    write_report(out, *args, sections, live, postop, preop)
    return summary_text(*args[:4], destination, seconds, postop, preop)


@dataclass(frozen=True)
class _World:
    """The demo's world once prepared: the robot and its calibration, the phantom and its
    plans, the error streams and the registration (ct -> ref)."""

    robot_info: dict
    cal_info: dict
    calibrated: object
    as_built: object
    nominal: object
    case: object
    streams: ErrorStreams
    sources: ErrorSources
    tracker: TrackerErrorModel
    T_ref_ct: np.ndarray
    reg: object


def _prepared(out: Path, destination: Path, seed: int) -> _World:
    """The robot's round trip, the calibration, the phantom's plans and the registration,
    written into ``out``."""
    from workflow.study.world import phantom_case

    progress("robot: kinematics round trip and guide-tube solves")
    robot_info = robot_section(out, seed)
    progress("calibration: simulated laser-tracker session of an as-built robot")
    cal_info, calibrated, as_built = calibration_section(out, seed, destination)
    progress("phantom: pig spine L1-L6 and automatic plans (built once, then cached)")
    case = phantom_case(seed, progress=progress)
    save_plan(case.plans, out / "plan.json", str(case.folder))
    save_markups(case.plans, out / "plan.mrk.json", "LPS")
    streams = ErrorStreams.from_seed(seed)
    T_ref_ct = invert_transform(np.array(case.truth["ref"]["T_ct_ref"]))
    sources = ErrorSources()
    tracker = TrackerErrorModel.sample(streams.tracker, sources)
    progress("registration: fiducials localised in the CT and with the tracked pointer")
    reg = register_trial(case, T_ref_ct, sources, streams.registration, max_tre_mm=TOL.max_tre_mm)
    save_registration(reg, out / "registration.json", check_point(case, T_ref_ct, sources, seed))
    return _World(
        robot_info, cal_info, calibrated, as_built, default_robot(), case, streams, sources,
        tracker, T_ref_ct, reg,
    )  # fmt: skip


def _guided(out: Path, w: _World) -> tuple[list[dict], list[dict], list[Path], dict]:
    """Every screw guided and placed (tracked from rendered stereo images, one correction),
    then checked on post-operative C-arm shots: the report's rows, the review's entries, the
    section pictures, the post-operative check."""
    rig = default_rig()
    real_rig = miscalibrated(rig, w.streams.camera_rig, w.sources)
    T_tracker_ref = (
        tracker_over_patient()
        @ pose_to_matrix(np.array([20, 0, -30, 0.1, 0.1, 0.1]))
        @ invert_transform(w.T_ref_ct)
    )
    progress(f"guidance: {len(w.case.plans)} trajectories, tracked from rendered stereo images")
    # The review's display meshes and the section pictures are made in a second process
    # while the guidance runs.
    drawing = child_pool(1)
    try:
        levels = sorted({t.name.split()[0] for t in w.case.plans})
        display = drawing.submit(copy_for_review, w.case.folder, out / "phantom", levels)

        def retrack(scene, q):
            return track(rig, scene, q, w.streams.tracking, w.tracker, real_rig)

        advance, close_bar = progress_bar(len(w.case.plans), "screws")
        T_tracker_ct = T_tracker_ref @ w.T_ref_ct
        guided = GuidedScrews(
            out, w.case, w.reg.T_moving_fixed, T_tracker_ct, retrack, drawing, advance
        )
        place_screws(
            w.case, w.nominal, w.as_built, {"corrected": w.calibrated},
            (T_tracker_ref, w.T_ref_ct), w.reg, retrack, w.tracker, w.streams, w.sources,
            arm=HoldingArm(8.0, 6.0, 30.0), on_tools=guided.tools,
            before_drill=guided.measure, on_placed=guided.placed,
        )  # fmt: skip
        close_bar()
        results, extras, review = guided.results, guided.extras, guided.review
        write_screws_csv(out / "screws.csv", results, extras, TRACKED_COLUMNS)
        progress(
            "post-operative C-arm: the phantom's CT, AP and lateral shots, each screw measured"
        )
        from workflow.demo.postop import postop_section

        postop = (
            postop_section(out, w.case, review, w.T_ref_ct, w.reg, w.streams.imaging)
            if review
            else {}
        )
        # The report's and the summary's rows: the screws.csv rows as dicts.
        rows = [
            {"trajectory": f"{r.level} {r.side}", **asdict(r), **x}
            for r, x in zip(results, extras, strict=True)
        ]
        sections = guided.sections()
        display.result()
    finally:  # a failed step stops the drawing process too (no stray pool at exit)
        drawing.shutdown(cancel_futures=True)
    return rows, review, sections, postop


def _review_and_live(out: Path, review: list[dict]) -> dict:
    """The static review pages (the overview, the first screw's two views) written while a
    live session (tracker-sim and navigate) runs on the first placed screw; its summary."""
    from workflow.demo.live import live_session
    from workflow.review.scene import write_html_views

    live: dict = {}

    def live_run() -> None:
        try:
            live.update(live_session(out, review[0]["name"]))
        except BaseException as exc:  # re-raised in the demo's thread below
            live["error"] = exc

    if review:  # tracker-sim and navigate on the first placed screw, beside the review
        session = threading.Thread(target=live_run, daemon=True)
        session.start()

    resolved = load_review_data(out / "review_data.json")
    # The overview and the first screw's two views; `spine-nav review --screw` writes any other.
    views = [(out / "review.html", None, None)]
    if review:
        name = review[0]["name"]
        views += [
            (out / f"review_{name.replace(' ', '_')}_{view}.html", name, view)
            for view in ("axis", "side")
        ]
    write_html_views(resolved, views)
    if review:
        session.join(60)
        if "error" in live:
            raise live["error"]
    return live


def _display_robot(nominal, as_built):
    """The as-built robot with its tube where it physically is (for drawing the review)."""
    from calibration.pipeline import tool_fixed

    return tool_fixed(nominal, as_built.truth)
