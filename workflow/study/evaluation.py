"""The phantom accuracy study: many trials, three arms, every screw graded against the truth.

A trial is one as-built robot (calibrated from its own simulated laser-tracker session), one
fiducial registration (tracked-pointer localisation error), one phantom from a pool, and the
robot placed over each trajectory by the passive holding arm (a few mm and degrees off). Each
planned screw is placed three ways:

- ``nominal``: guided with the uncalibrated (nominal) model;
- ``calibrated``: guided with the calibrated model;
- ``corrected``: the calibrated move plus one tracked correction step.

Every error source comes from one :class:`phantoms.error_sources.ErrorSources`. The tracker of
each trial is a :class:`~phantoms.error_sources.TrackerErrorModel` (a systematic,
position-dependent field plus jitter, sized to the Polaris Vega data sheet); markers are seen
through it, averaged over ``frames`` frames, and the poses re-fitted, as the image pipeline
does (the demo runs the full image pipeline through the same model). Each trial calibrates its
tools as a user does (pointer pivot, then the pointer slid down the guide tube) through that
tracker, and guides with the calibrated tube, error included; the world's true tube is used
only to drill. Fiducials carry the pointer's and the CT's localisation errors. The drill follows the
tube the as-built robot really reaches; the achieved screw is compared with the plan (entry,
tip and angular error) and graded on the phantom's true cortex (breach, Gertzbein-Robbins).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.errors import InputError, SpineNavError
from navigation.interlocks import check_plan
from navigation.live.guidance import DEFAULT_STANDOFF_MM, TrackedScene, command_for, goal_guide_ct
from navigation.planning.margins import screw_margins
from navigation.registration.paired_points import Registration, register
from navigation.screws import Trajectory
from navigation.tolerances import TOL
from phantoms.error_sources import ErrorSources, TrackerErrorModel, skived
from phantoms.markers import REF_MARKERS_MM, ROBOT_MARKERS_MM
from phantoms.streams import ErrorStreams
from phantoms.surgical_scene import SurgicalScene, place_robot_over, tracker_over_patient
from phantoms.tool_sim import calibrate_tools, simulate_pivot, simulate_tube, touched_points
from robot.model import StewartRobot
from robot.transforms import invert_transform, pose_to_matrix, rotation_angle, transform_points
from workflow.study.results import REGISTRATIONS, ScrewResult, one_line, refused_row, refused_trial
from workflow.study.world import PhantomCase, RobotCase


def tracked(
    scene: SurgicalScene,
    q: np.ndarray,
    tracker: TrackerErrorModel,
    frames: int,
    rng: np.random.Generator,
) -> TrackedScene:
    """What the tracker reports of both arrays with the robot at legs ``q``."""
    true = scene.tracked(q, rng)
    return TrackedScene(
        tracker.pose(true.T_tracker_ref, np.array(REF_MARKERS_MM), rng, frames),
        tracker.pose(true.T_tracker_robot_marker, np.array(ROBOT_MARKERS_MM), rng, frames),
    )


def calibrate_tube(
    scene: SurgicalScene,
    tracker: TrackerErrorModel,
    sources: ErrorSources,
    rng: np.random.Generator,
    pointer_tip_mm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``T_robot_marker_guide`` as the user's tool calibration gives it (robot at home), and
    the pointer's tip (its marker frame, mm): from the pivot calibration before it, or the
    one the pointer was calibrated with already (``pointer_tip_mm``)."""
    T_tracker_rm = scene.tracked(np.zeros(6), rng).T_tracker_robot_marker
    if pointer_tip_mm is None:
        pivot, tube = calibrate_tools(
            tracker, rng, T_tracker_rm, scene.T_robot_marker_guide, sources
        )
        return tube.T_robot_marker_guide, pivot.tip_mm
    tube = simulate_tube(
        tracker, rng, T_tracker_rm, scene.T_robot_marker_guide, pointer_tip_mm, sources
    )
    return tube.T_robot_marker_guide, np.asarray(pointer_tip_mm, float)


def plan_targets(plans: list[Trajectory]) -> dict[str, np.ndarray]:
    """Every planned entry and screw tip, named ``"<trajectory> entry|tip"`` (ct, mm)."""
    return {
        f"{t.name} {k}": p for t in plans for k, p in (("entry", t.entry_ct), ("tip", t.tip_ct))
    }


def register_trial(
    case: PhantomCase,
    T_ref_ct: np.ndarray,
    sources: ErrorSources,
    rng: np.random.Generator,
    max_tre_mm: float = TOL.max_tre_mm,
    touch: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Registration:
    """The phantom's fiducials localised in the CT (voxel error) and in ref, registered with
    the combined FLE stated, with the predicted TRE at every planned entry and tip. In ref
    ``touch(points_ref)`` localises them (the study: the pointer through the tracker,
    :func:`phantoms.tool_sim.touched_points`); without it, an isotropic ``pointer_fle_mm``."""
    true = {f["name"]: np.array(f["center_mm"]) for f in case.truth["fiducials"]}
    ct_sigma = sources.ct_fle_mm / np.sqrt(3)
    fixed = {n: p + rng.normal(0, ct_sigma, 3) for n, p in true.items()}
    names = list(true)
    in_ref = transform_points(T_ref_ct, np.array([true[n] for n in names]))
    if touch is None:
        in_ref = in_ref + rng.normal(0, sources.pointer_fle_mm / np.sqrt(3), in_ref.shape)
    else:
        in_ref = touch(in_ref)
    moving = dict(zip(names, in_ref, strict=True))
    return register(
        fixed, moving, sources.registration_fle_mm, plan_targets(case.plans), max_tre_mm=max_tre_mm
    )


def achieved_screw(
    scene: SurgicalScene, q: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Entry and axis (ct) of the screw drilled through the tube the real robot holds."""
    T = scene.true_guide_ct(q, rng)
    axis = T[:3, 2]
    return T[:3, 3] + DEFAULT_STANDOFF_MM * axis, axis


@dataclass(frozen=True)
class Placement:
    """One screw guided, drilled and graded: the achieved entry and axis (ct, mm), the final
    legs, the first command's platform pose, the margins on the true cortex and the errors
    against the plan."""

    entry_ct: np.ndarray
    axis_ct: np.ndarray
    q_mm: np.ndarray
    T_home_platform: np.ndarray
    margins: object
    entry_error_mm: float
    tip_error_mm: float
    angle_error_deg: float

    @property
    def tilt_deg(self) -> float:
        """The first command's platform tilt from home, deg."""
        return float(np.rad2deg(rotation_angle(self.T_home_platform[:3, :3])))


def place_screw(
    case: PhantomCase,
    scene: SurgicalScene,
    model: StewartRobot,
    traj: Trajectory,
    T_ref_ct_est: np.ndarray,
    T_rmg: np.ndarray,
    observe: Callable[[np.ndarray], TrackedScene],
    rng: np.random.Generator,
    sources: ErrorSources,
    correct: bool,
    before_drill: Callable[[np.ndarray, TrackedScene | None], None] | None = None,
    margin_mm: float = TOL.margin_mm,
) -> Placement:
    """Guide (with the calibrated tube ``T_rmg``), move, optionally correct once from what
    ``observe(q)`` tracks, drill (the tube the real robot holds, skiving included) and grade
    one screw on the true cortex. The study and the demo place every screw with this; they
    differ in ``observe`` (the tracker's error model, or rendered images through the image
    pipeline). ``before_drill(q, seen)`` is called with the final legs and the tracking the
    correction used (the demo measures the alignment there).

    Raises
    ------
    LimitError
        The robot refuses the trajectory.
    SpineNavError
        Another refusal (e.g. an array not tracked).
    """
    check_plan([traj], margin_mm)  # the interlock guide applies: grade A with the margin
    q0 = np.zeros(6)
    cmd = command_for(model, q0, observe(q0), T_ref_ct_est, T_rmg, traj, DEFAULT_STANDOFF_MM)
    q, seen = cmd.q_mm, None
    if correct:
        seen = observe(q)
        q = command_for(model, q, seen, T_ref_ct_est, T_rmg, traj, DEFAULT_STANDOFF_MM).q_mm
    if before_drill is not None:
        before_drill(q, seen)
    entry, axis = achieved_screw(scene, q, rng)
    level = traj.name.split()[0]
    entry, axis = skived(case.scenes[level], entry, axis, sources)
    e, t, a, m = grade_screw(case, level, traj, entry, axis)
    return Placement(entry, axis, q, cmd.solution.T_home_platform, m, e, t, a)


def placed_row(
    arm: str, trial: int, traj: Trajectory, placement: Placement, tre_mm: float
) -> ScrewResult:
    """The ``screws.csv`` row of a placed screw."""
    level, side = traj.name.split()
    m = placement.margins
    return ScrewResult(
        arm,
        trial,
        level,
        side,
        placement.entry_error_mm,
        placement.tip_error_mm,
        placement.angle_error_deg,
        m.breach_mm,
        m.grade,
        m.margin_mm,
        placement.tilt_deg,
        tre_mm,
        "placed",
    )


def grade_screw(
    case: PhantomCase, level: str, traj: Trajectory, entry: np.ndarray, axis: np.ndarray
) -> tuple[float, float, float, object]:
    tip = entry + traj.screw.length_mm * axis
    m = screw_margins(case.scenes[level], entry, axis, traj.screw.length_mm, traj.screw.diameter_mm)
    angle = float(np.rad2deg(np.arccos(np.clip(axis @ traj.direction, -1.0, 1.0))))
    return (
        float(np.linalg.norm(entry - traj.entry_ct)),
        float(np.linalg.norm(tip - traj.tip_ct)),
        angle,
        m,
    )


@dataclass(frozen=True)
class HoldingArm:
    """Where the passive holding arm leaves the robot over a trajectory before guidance: off
    the goal by ``normal(0, mm)`` along each axis and ``normal(0, deg)`` about each, the roll
    about the tube uniform within +/- ``roll_deg`` (the demo: 30 deg, where its rendered
    tracker keeps both arrays in view), or anywhere on the circle (``None``: the study)."""

    mm: float = 8.0
    deg: float = 6.0
    roll_deg: float | None = None

    def set_up(
        self,
        traj: Trajectory,
        nominal: StewartRobot,
        as_built: object,
        T_tracker_ref: np.ndarray,
        T_ref_ct: np.ndarray,
        rng: np.random.Generator,
    ) -> SurgicalScene:
        """The room with the robot placed by the arm over ``traj`` (tracker frame, mm)."""
        offset = np.concatenate([rng.normal(0, self.mm, 3), np.deg2rad(rng.normal(0, self.deg, 3))])
        if self.roll_deg is None:
            offset[3] = rng.uniform(-np.pi, np.pi)
        else:
            offset[3] = np.deg2rad(rng.uniform(-self.roll_deg, self.roll_deg))
        start = goal_guide_ct(traj, DEFAULT_STANDOFF_MM) @ pose_to_matrix(offset)
        return place_robot_over(nominal, as_built, start, T_tracker_ref, T_ref_ct)


@dataclass(frozen=True)
class ScrewPlacement:
    """One screw in one arm: its row, and (when placed) the trajectory, the room and the
    placement."""

    row: ScrewResult
    traj: Trajectory | None = None
    scene: SurgicalScene | None = None
    placement: Placement | None = None


def place_screws(
    case: PhantomCase,
    nominal: StewartRobot,
    as_built: object,
    models: dict[str, StewartRobot],
    room: tuple[np.ndarray, np.ndarray],
    reg: Registration,
    observe: Callable[[SurgicalScene, np.ndarray], TrackedScene],
    tracker: TrackerErrorModel,
    streams: ErrorStreams,
    sources: ErrorSources,
    trial: int = 0,
    arm: HoldingArm | None = None,
    on_tools: Callable[[np.ndarray, np.ndarray], None] | None = None,
    before_drill: Callable[..., None] | None = None,
    on_placed: Callable[[ScrewPlacement], None] | None = None,
    pointer_tip_mm: np.ndarray | None = None,
    margin_mm: float = TOL.margin_mm,
) -> list[ScrewPlacement]:
    """Every screw of the case in every arm of ``models`` (``{"corrected": calibrated}`` in
    the demo; nominal, calibrated and corrected in the study): the one placement engine.

    For each pedicle in order: a row ``unplannable`` where the planner found no safe screw;
    else the holding arm sets the robot up (``arm``), the tools are calibrated through the
    tracker on the first set-up (``on_tools(T_robot_marker_guide, pointer_tip)``), and each arm
    places the screw with :func:`place_screw` (``observe(scene, q)``: what the tracker
    reports; ``before_drill(scene, traj, T_rmg, q, seen)``, the demo's alignment
    measurement), a refusal becoming its row. ``room`` is ``(T_tracker_ref, T_ref_ct)``
    (true); ``on_placed`` sees each result as it comes. The set-ups, the tool calibration and
    the drilling draw from their own streams (``streams.setup``, ``.tools``, ``.drilling``).
    A pointer already pivot-calibrated (``pointer_tip_mm``) calibrates the tube; ``margin_mm``
    is the margin the guide interlock requires (at least the plan's own).
    """
    arm = arm or HoldingArm()
    T_tracker_ref, T_ref_ct = room
    T_rmg = None
    out: list[ScrewPlacement] = []

    def emit(result: ScrewPlacement) -> None:
        out.append(result)
        if on_placed is not None:
            on_placed(result)

    planned = {t.name: t for t in case.plans}
    for name in case.screw_names:
        if name not in planned:
            reason = case.unplannable.get(name, "not planned")
            for a in models:
                emit(ScrewPlacement(ScrewResult.not_placed(a, trial, name, "unplannable", reason)))
            continue
        traj = planned[name]
        scene = arm.set_up(traj, nominal, as_built, T_tracker_ref, T_ref_ct, streams.setup)
        if T_rmg is None:  # the tools are calibrated once, on the first set-up
            T_rmg, tip = calibrate_tube(scene, tracker, sources, streams.tools, pointer_tip_mm)
            if on_tools is not None:
                on_tools(T_rmg, tip)
        tre_tip = reg.targets[f"{traj.name} tip"]
        hook = None
        if before_drill is not None:

            def hook(q, seen, scene=scene, traj=traj, T_rmg=T_rmg) -> None:
                before_drill(scene, traj, T_rmg, q, seen)

        for a, model in models.items():
            try:
                placement = place_screw(
                    case,
                    scene,
                    model,
                    traj,
                    reg.T_moving_fixed,
                    T_rmg,
                    lambda q, scene=scene: observe(scene, q),
                    streams.drilling,
                    sources,
                    a == "corrected",
                    hook,
                    margin_mm,
                )
            except SpineNavError as exc:
                emit(ScrewPlacement(refused_row(a, trial, name, exc, tre_tip), traj, scene))
                continue
            row = placed_row(a, trial, traj, placement, tre_tip)
            emit(ScrewPlacement(row, traj, scene, placement))
    return out


def run_trial(
    trial: int,
    nominal: StewartRobot,
    case: PhantomCase,
    robot: RobotCase,
    seed: int,
    sources: ErrorSources | None = None,
    placement_mm: float = 8.0,
    placement_deg: float = 6.0,
    margin_mm: float = TOL.margin_mm,
    registration: str = "fiducial",
) -> list[ScrewResult]:
    """All screws of one trial, in the three arms, the patient registered by ``registration``:
    ``"fiducial"`` (paired points touched with the pointer) or ``"2d3d"`` (tracked AP and
    lateral C-arm shots, :mod:`workflow.study.fluoro_trial`).

    The robot's tube sits off its design by the mounting error; the pointer is
    pivot-calibrated beside the patient through the tracker, then localises the fiducials
    through the tracker (:func:`phantoms.tool_sim.touched_points`) and calibrates the tube.
    Every error source draws from its own stream (:class:`phantoms.streams.ErrorStreams`).
    """
    sources = sources or ErrorSources()
    streams = ErrorStreams.from_seed(seed)
    tracker = TrackerErrorModel.sample(streams.tracker, sources)
    T_ct_ref = np.array(case.truth["ref"]["T_ct_ref"])
    T_ref_ct = invert_transform(T_ct_ref)
    # The tracker above the patient, 1.2-1.7 m away, a little off-axis.
    room = streams.room
    T_tracker_ct = tracker_over_patient(room.uniform(1200, 1700)) @ pose_to_matrix(
        np.array([*room.uniform(-100, 100, 3), *room.uniform(-0.3, 0.3, 3)])
    )
    T_tracker_ref = T_tracker_ct @ T_ct_ref
    if not case.plans:
        return refused_trial(trial, case, "no planned screw")
    as_built = robot.as_built.with_tube_mounting(
        streams.robot, sources.tube_mount_mm, sources.tube_mount_deg
    )
    divot = T_tracker_ref[:3, 3] + streams.tools.uniform(-60.0, 60.0, 3)
    pointer = simulate_pivot(tracker, streams.tools, divot, sources)

    def touch(points_ref: np.ndarray) -> np.ndarray:
        return touched_points(
            tracker, streams.registration, T_tracker_ref, points_ref, pointer.tip_mm, sources
        )

    if registration not in REGISTRATIONS:
        raise InputError("registration", "registration", f"one of {REGISTRATIONS}", registration)
    try:
        if registration == "2d3d":
            from workflow.study.fluoro_trial import register_trial_fluoro

            targets = plan_targets(case.plans)
            reg = register_trial_fluoro(case, T_ref_ct, targets, streams.imaging)
        else:
            reg = register_trial(case, T_ref_ct, sources, streams.registration, touch=touch)
    except SpineNavError as exc:
        return refused_trial(trial, case, f"registration: {one_line(exc)}")
    models = {"nominal": nominal, "calibrated": robot.calibrated, "corrected": robot.calibrated}
    placed = place_screws(
        case,
        nominal,
        as_built,
        models,
        (T_tracker_ref, T_ref_ct),
        reg,
        lambda scene, q: tracked(scene, q, tracker, sources.frames, streams.tracking),
        tracker,
        streams,
        sources,
        trial,
        HoldingArm(placement_mm, placement_deg),
        pointer_tip_mm=pointer.tip_mm,
        margin_mm=margin_mm,
    )
    return [p.row for p in placed]
