"""The calibration pipeline (paper Fig. 8 and beyond): files in, calibrated robot out.

1. Read the commanded poses and the laser-tracker shots; turn shots into measured motions,
   excluding bad poses with their reasons (measurement scheme, eqs. 2-10).
2. Identifiability of the pose set (rank 36, O1, condition number, gauge).
3. k-fold validation: identify on k-1 folds, measure the error of the held-out poses before
   (nominal model) and after; for LM, also the extended model with per-leg actuator scales,
   kept only when its held-out error is lower.
4. The model must fit: the held-out errors against the noise floor
   (:mod:`calibration.fit_check`); refused with the likely cause otherwise.
5. Identify on all poses; the calibrated robot keeps its guide tube fixed to the tool interface
   (the gauge-invariant definition).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.data import BallTable, PoseTable
from calibration.error_model import analytic_jacobian, motion_model
from calibration.fit_check import CalibrationFitError, check_fit, check_progress, likely_cause
from calibration.identifiability import Identifiability, analyse, gauge_report
from calibration.identify import CalibrationData, Identification, identify_lm, identify_pso
from calibration.measurement import MeasuredMotions, measured_motions
from calibration.tolerances import TOL
from calibration.uncertainty import (
    INDEPENDENT,
    KFOLD,
    ToolPointUncertainty,
    propagate,
    tool_point_uncertainty,
)
from calibration.validation import kfold_indices, model_errors, noise_floor, tool_tip_fixture
from robot.errors import ForwardKinematicsError
from robot.learned_seed import workspace_samples
from robot.model import GuideTube, StewartRobot
from robot.transforms import invert_transform, pose_to_matrix

EXTENDED_GAIN_REQUIRED = TOL.extended_gain  # the extended model must cut held-out tip RMS by 5 %
UNCERTAINTY_WORKSPACE_POSES = 100  # workspace poses of the tool-point uncertainty map


@dataclass
class CalibrationOutcome:
    """Everything the calibration found, for the file, the report and the benchmarks."""

    robot: StewartRobot
    identification: Identification
    measured: MeasuredMotions
    identifiability: Identifiability
    gauge: list[tuple[str, float]]
    noise_tip_mm: float
    noise_rotation_deg: float
    heldout_before_mm: np.ndarray
    heldout_after_mm: np.ndarray
    heldout_before_deg: np.ndarray
    heldout_after_deg: np.ndarray
    heldout_pose_id: np.ndarray
    extended_tried: dict = field(default_factory=dict)
    fit_check: dict = field(default_factory=dict)
    independent: dict = field(default_factory=dict)
    uncertainty: object = None
    workspace_pose: np.ndarray | None = None
    folds: int = 0


def tool_point(outcome: CalibrationOutcome) -> ToolPointUncertainty | None:
    """The tool-point uncertainty a user sees: the propagated noise with the model inadequacy
    of the independent validation session when there is one (its poses sample the workspace),
    else of the k-fold held-out poses (:func:`calibration.uncertainty.tool_point_uncertainty`)."""
    if outcome.uncertainty is None:
        return None
    if outcome.independent:
        residual = np.asarray(outcome.independent["after_mm"])
        return tool_point_uncertainty(
            outcome.uncertainty, residual, outcome.noise_tip_mm, INDEPENDENT
        )
    return tool_point_uncertainty(
        outcome.uncertainty, outcome.heldout_after_mm, outcome.noise_tip_mm, KFOLD, outcome.folds
    )


def build_data(
    nominal: StewartRobot,
    poses: PoseTable,
    shots: BallTable,
    seat_tolerance_mm: float | None = None,
) -> tuple[CalibrationData, MeasuredMotions, float, float]:
    """Measured motions and the commanded model for every usable pose."""
    kwargs = {} if seat_tolerance_mm is None else {"seat_tolerance_mm": seat_tolerance_mm}
    measured = measured_motions(nominal, poses, shots, **kwargs)
    q = None if poses.q_mm is None else poses.q_mm[measured.pose_index]
    q_home = None if poses.q_mm is None else poses.q_mm[poses.index_of(0)]
    model = motion_model(nominal, poses.pose[measured.pose_index], q, q_home)
    floor = noise_floor(nominal, measured.ball_sigma_mm)
    data = CalibrationData(measured.pose_id, model, measured.Y, floor.pose_sigma)
    return data, measured, floor.tip_mm, floor.rotation_deg


def _fit(
    method: str,
    nominal: StewartRobot,
    data: CalibrationData,
    extended: bool,
    seed: int,
    pso_options: dict,
) -> Identification:
    if method == "lm":
        return identify_lm(nominal, data, extended=extended)
    return identify_pso(
        nominal, data, np.random.default_rng(seed), extended=extended, **pso_options
    )


def cross_validate(
    method: str,
    nominal: StewartRobot,
    data: CalibrationData,
    folds: int,
    extended: bool,
    seed: int,
    pso_options: dict,
    on_fold: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, ...]:
    """Held-out tool-tip (mm) and rotation (deg) errors before and after, per pose."""
    tip = tool_tip_fixture(nominal)
    n = len(data.pose_id)
    before_mm, after_mm = np.empty(n), np.empty(n)
    before_deg, after_deg = np.empty(n), np.empty(n)
    for k, held in enumerate(kfold_indices(n, folds, seed)):
        train = np.setdiff1d(np.arange(n), held)
        fit = _fit(method, nominal, data.subset(train), extended, seed + k, pso_options)
        test = data.subset(held)
        before_mm[held], before_deg[held] = model_errors(nominal, test, tip)
        after_mm[held], after_deg[held] = model_errors(fit.robot, test, tip)
        if on_fold is not None:
            on_fold(k + 1)
    return before_mm, after_mm, before_deg, after_deg


def tool_fixed(nominal: StewartRobot, robot: StewartRobot) -> StewartRobot:
    """``robot`` with the nominal guide tube kept fixed to the tool interface (fixture frame):
    its platform-frame pose re-expressed under ``robot``'s fixture transform (gauge invariant)."""
    N = nominal.params.T_fixture_platform()
    F = robot.params.T_fixture_platform()
    T = invert_transform(F) @ N @ nominal.guide.T_platform_guide()
    guide = GuideTube(T[:3, 3], T[:3, 2], nominal.guide.diameter_mm, x_platform=T[:3, 0])
    return dataclasses.replace(robot, guide=guide)


def sha256_files(*paths: str | Path) -> str:
    """sha256 over the bytes of the input files, in order."""
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()


def calibrate(
    nominal: StewartRobot,
    poses: PoseTable,
    shots: BallTable,
    method: str = "lm",
    folds: int = 5,
    seed: int = 0,
    try_extended: bool = True,
    pso_options: dict | None = None,
    progress: Callable[[str], None] | None = None,
) -> CalibrationOutcome:
    """Run the whole pipeline; see the module docstring."""
    say = progress or (lambda _msg: None)
    pso_options = pso_options or {}
    data, measured, floor_mm, floor_deg = build_data(nominal, poses, shots)
    say(f"measurement scheme: {len(data.pose_id)} poses usable, {len(measured.excluded)} excluded")
    ident = analyse(analytic_jacobian(nominal, data.model))
    gauge = gauge_report(ident, nominal.params.to_vector())
    folds = min(folds, len(data.pose_id))
    T_commanded = pose_to_matrix(poses.pose[measured.pose_index])
    run = _FoldRun(method, nominal, data, folds, seed, pso_options, say)
    cv = _validated(run, T_commanded)
    extended, tried = False, {}
    if method == "lm" and try_extended:
        cv, extended, tried = _extended_tried(run, cv)
    # The model must fit (held-out errors against the noise floor), or nothing is written.
    fit_report = check_fit(cv[1], floor_mm, data.Y_measured, T_commanded, data.pose_id)
    check_progress(cv[0], cv[1], floor_mm)
    say("identifying on all poses")
    fit = _fit(method, nominal, data, extended, seed, pso_options)
    robot = dataclasses.replace(
        tool_fixed(nominal, fit.robot), name=f"{nominal.name} (calibrated, {method})", metadata={}
    )
    # Honest uncertainty: the session's ball noise (shared home included) propagated.
    rows = {int(p): i for i, p in enumerate(shots.pose_id)}
    workspace, _ = workspace_samples(nominal, UNCERTAINTY_WORKSPACE_POSES, np.random.default_rng(3))
    uncertainty = propagate(
        nominal,
        fit.robot,
        data,
        shots.balls[rows[0]],
        shots.balls[[rows[int(p)] for p in data.pose_id]],
        measured.ball_sigma_mm,
        motion_model(nominal, workspace),
        extended,
    )
    return CalibrationOutcome(
        robot=robot,
        identification=fit,
        measured=measured,
        identifiability=ident,
        gauge=gauge,
        noise_tip_mm=floor_mm,
        noise_rotation_deg=floor_deg,
        heldout_before_mm=cv[0],
        heldout_after_mm=cv[1],
        heldout_before_deg=cv[2],
        heldout_after_deg=cv[3],
        heldout_pose_id=data.pose_id,
        extended_tried=tried,
        fit_check=fit_report,
        uncertainty=uncertainty,
        workspace_pose=workspace,
        folds=folds,
    )


@dataclasses.dataclass(frozen=True)
class _FoldRun:
    """What every k-fold validation of one session shares."""

    method: str
    nominal: StewartRobot
    data: object
    folds: int
    seed: int
    pso_options: dict
    say: Callable[[str], None]

    def validate(self, extended: bool, label: str) -> tuple:
        """The held-out errors (see :func:`cross_validate`) of the 48- or 54-parameter model."""
        return cross_validate(
            self.method,
            self.nominal,
            self.data,
            self.folds,
            extended,
            self.seed,
            self.pso_options,
            lambda k: self.say(f"{label} {k}/{self.folds}"),
        )


def _validated(run: _FoldRun, T_commanded: np.ndarray) -> tuple:
    """The 48-parameter model's held-out errors; a fit that runs away is refused naming the
    likely cause."""
    try:
        return run.validate(False, "validation fold")
    except (ForwardKinematicsError, ValueError) as exc:
        # Identification ran away from any consistent robot: the data cannot be fitted.
        data = run.data
        nominal_tip = model_errors(run.nominal, data, tool_tip_fixture(run.nominal))[0]
        raise CalibrationFitError(
            f"the calibrated model does not fit: identification failed ({str(exc)[:80]}); "
            f"likely cause: {likely_cause(data.Y_measured, T_commanded, nominal_tip, data.pose_id)}"
        ) from None


def _extended_tried(run: _FoldRun, cv: tuple) -> tuple[tuple, bool, dict]:
    """The extended model (per-leg actuator scale) kept when it lowers the held-out tip RMS by
    ``EXTENDED_GAIN_REQUIRED``: the held-out errors kept, whether extended, what was tried."""
    try:
        cv_ext = run.validate(True, "extended model, fold")
    except ValueError as exc:  # a parameter beyond its bound: the model is rejected
        return cv, False, {"kept": "48", "extended_rejected": str(exc)}
    rms48 = float(np.sqrt(np.mean(cv[1] ** 2)))
    rms54 = float(np.sqrt(np.mean(cv_ext[1] ** 2)))
    extended = rms54 < (1.0 - EXTENDED_GAIN_REQUIRED) * rms48
    tried = {
        "heldout_tip_rms_mm_48": rms48,
        "heldout_tip_rms_mm_54": rms54,
        "kept": "54 (actuator scales)" if extended else "48",
    }
    return (cv_ext if extended else cv), extended, tried


def independent_validation(
    nominal: StewartRobot, calibrated: StewartRobot, poses: PoseTable, shots: BallTable
) -> dict:
    """Tool-tip and orientation errors (per pose) of the nominal and the calibrated model on an
    independent validation session (poses no identification saw, measured apart)."""
    data, measured, _, _ = build_data(nominal, poses, shots)
    tip = tool_tip_fixture(nominal)
    before_mm, before_deg = model_errors(nominal, data, tip)
    after_mm, after_deg = model_errors(calibrated, data, tip)
    return {
        "pose_id": data.pose_id.tolist(),
        "excluded": [{"pose_id": e.pose_id, "reason": e.reason} for e in measured.excluded],
        "before_mm": before_mm,
        "after_mm": after_mm,
        "before_deg": before_deg,
        "after_deg": after_deg,
    }
