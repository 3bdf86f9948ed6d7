"""The model must fit, or nothing is written: the identified model against the measurements.

After identification the held-out tool-tip errors (k-fold: every pose predicted by a model that
never saw it) are compared with what the measurements can explain:

- a robot whose calibrated model is off by more than ``MAX_RESIDUAL_MM`` (1.0 mm RMS) at the
  tool tip cannot guide a pedicle screw, whose margin to the cortex is about 1 mm;
- a residual above ``MAX_NOISE_RATIO`` (100) times the noise floor is not a robot's unmodeled
  error (a lead or compliance error leaves 10-60x; the paper's robot about 60x) but an input
  error.

Refused, the message names the likely cause from the data itself: angles in radians under
``*_deg`` columns (measured rotations ~57.3x the commanded ones), lengths in metres (measured
translations ~1000x), or mislabelled poses (a few poses far worse than the rest: named), and
lists the worst poses.
"""

from __future__ import annotations

import numpy as np

from calibration.tolerances import TOL
from common.errors import SpineNavError
from robot.transforms import rotation_angle

MAX_RESIDUAL_MM = TOL.max_residual_mm
MAX_NOISE_RATIO = TOL.max_noise_ratio
MIN_PROGRESS = TOL.min_progress
PROGRESS_NOISE_RATIO = TOL.progress_noise_ratio


class CalibrationFitError(SpineNavError):
    """The identified model does not explain the measurements."""


def _ratio(measured: np.ndarray, commanded: np.ndarray) -> float:
    ok = commanded > 1e-6 * max(float(np.max(commanded, initial=0.0)), 1e-12)
    return float(np.median(measured[ok] / commanded[ok])) if ok.any() else float("nan")


def likely_cause(
    Y_measured: np.ndarray, T_commanded: np.ndarray, tip_errors: np.ndarray, pose_id: np.ndarray
) -> str:
    """The most likely input error behind a model that does not fit (one phrase)."""
    rot = _ratio(rotation_angle(Y_measured[:, :3, :3]), rotation_angle(T_commanded[:, :3, :3]))
    tr = _ratio(
        np.linalg.norm(Y_measured[:, :3, 3], axis=1), np.linalg.norm(T_commanded[:, :3, 3], axis=1)
    )
    if 40.0 < rot < 80.0:
        return (
            f"angles in radians under *_deg columns (measured rotations {rot:.1f}x the commanded)"
        )
    if 500.0 < tr < 2000.0:
        return f"poses in metres under *_mm columns (measured moves {tr:.0f}x the commanded)"
    if 5e-4 < tr < 2e-3:
        return f"poses in micrometres under *_mm columns (measured moves {tr:.4f}x the commanded)"
    order = np.argsort(tip_errors)[::-1]
    median = float(np.median(tip_errors))
    worst = [int(pose_id[k]) for k in order[:4] if tip_errors[k] > 10.0 * max(median, 1e-9)]
    if worst:
        return (
            f"pose_id {', '.join(map(str, worst))} disagree with their commands far beyond the "
            "others (mislabelled poses, or shots of another pose)"
        )
    return "the measurements and the commanded poses do not belong together"


def check_fit(
    heldout_tip_mm: np.ndarray,
    noise_tip_mm: float,
    Y_measured: np.ndarray,
    T_commanded: np.ndarray,
    pose_id: np.ndarray,
) -> dict:
    """The fit's figures, or :class:`CalibrationFitError` beyond the bounds (module docstring).

    Returns
    -------
    dict
        ``heldout_tip_rms_mm``, ``noise_ratio``, the bounds and ``passed``.
    """
    rms = float(np.sqrt(np.mean(np.asarray(heldout_tip_mm) ** 2)))
    ratio = rms / max(noise_tip_mm, 1e-9)
    if rms > MAX_RESIDUAL_MM or ratio > MAX_NOISE_RATIO:
        order = np.argsort(heldout_tip_mm)[::-1][:5]
        worst = ", ".join(f"{int(pose_id[k])} ({heldout_tip_mm[k]:.2f} mm)" for k in order)
        cause = likely_cause(Y_measured, T_commanded, np.asarray(heldout_tip_mm), pose_id)
        raise CalibrationFitError(
            f"the calibrated model does not fit: held-out tool-tip error {rms:.3f} mm RMS, "
            f"{ratio:.0f}x the noise floor (bounds {MAX_RESIDUAL_MM} mm, {MAX_NOISE_RATIO:.0f}x); "
            f"likely cause: {cause}; worst poses {worst}"
        )
    return {
        "heldout_tip_rms_mm": rms,
        "noise_ratio": ratio,
        "max_residual_mm": MAX_RESIDUAL_MM,
        "max_noise_ratio": MAX_NOISE_RATIO,
        "passed": True,
    }


def check_progress(heldout_before_mm: np.ndarray, heldout_after_mm: np.ndarray, noise_mm: float):
    """Refuse an identification that made no progress on the nominal model.

    A calibration whose held-out tool-tip error is not at least ``MIN_PROGRESS`` (10 %) below
    the nominal model's, while it is still more than ``PROGRESS_NOISE_RATIO`` (3) times the
    noise floor, returned the robot it started from (a swarm too small or too short, an
    optimiser that stopped at once): written, it would be a nominal robot labelled calibrated.

    Raises
    ------
    CalibrationFitError
    """
    before = float(np.sqrt(np.mean(np.asarray(heldout_before_mm) ** 2)))
    after = float(np.sqrt(np.mean(np.asarray(heldout_after_mm) ** 2)))
    if after > (1.0 - MIN_PROGRESS) * before and after > PROGRESS_NOISE_RATIO * noise_mm:
        raise CalibrationFitError(
            f"identification made no progress: held-out tool-tip error {before:.4f} -> "
            f"{after:.4f} mm RMS (less than {MIN_PROGRESS:.0%} lower, {after / noise_mm:.0f}x the "
            f"noise floor {noise_mm:.4f} mm); for --method pso, more --pso-particles or "
            "--pso-iterations"
        )
