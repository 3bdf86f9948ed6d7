"""The calibration room's tolerances, in one object (trimesh's ``tol`` is the model).

Each module keeps its named constant for readability, set from :data:`TOL` here, the one
place the values live.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CalibrationTolerances:
    """Attributes

    seat_mm : a fixture ball's fitted position may sit this far from the nominal fixture
        (mm) before the pose is excluded as mis-seated.
    shot_outlier_sigmas : a laser-tracker shot this many repeatability sigmas (3D) from its
        ball's median is dropped.
    rank : relative singular value below which a direction is unidentifiable.
    lm : Levenberg-Marquardt's relative step and cost change at convergence.
    max_residual_mm : the fit check refuses a model whose residual RMS exceeds this (mm).
    max_noise_ratio : ... or exceeds this many times the measurement noise.
    extended_gain : the 54-parameter model must cut the held-out tip RMS by this fraction.
    min_progress, progress_noise_ratio : a calibration must cut the nominal model's held-out
        tool-tip error by this fraction, unless that error is already within this many times
        the noise floor (a robot built to its design).
    pose_count_range, shots_range, folds_range, pso_particles_range, pso_iterations_range :
        what the command line accepts (inclusive): a session needs enough poses to identify
        the 36 identifiable combinations with folds held out, a k-fold at least two folds, a
        swarm at least two particles and one iteration.
    """

    seat_mm: float = 0.25
    shot_outlier_sigmas: float = 6.0
    rank: float = 1e-8
    lm: float = 1e-8
    max_residual_mm: float = 1.0
    max_noise_ratio: float = 100.0
    extended_gain: float = 0.05
    min_progress: float = 0.1
    progress_noise_ratio: float = 3.0
    pose_count_range: tuple[int, int] = (20, 2000)
    shots_range: tuple[int, int] = (1, 100)
    folds_range: tuple[int, int] = (2, 20)
    pso_particles_range: tuple[int, int] = (2, 100_000)
    pso_iterations_range: tuple[int, int] = (1, 10_000_000)


TOL = CalibrationTolerances()
