"""The as-built robot: the nominal design with manufacturing errors and what the model misses.

Manufacturing errors (seeded; inside the 48-parameter model): joint centres, leg offsets and
the fixture mounting, about 0.5 mm / 0.3 deg by default. Errors the 48-parameter model does not
capture, each switchable: a per-leg actuator lead (scale) error, joint clearance (random play of
each leg's effective length at every move), and leg compliance under the payload's weight
(axial leg forces from the static balance ``J^T f = W``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from robot.fk import forward_kinematics
from robot.kinematics import home_pose, ik_jacobian, inverse_kinematics
from robot.model import KinematicParameters, StewartRobot
from robot.transforms import invert_transform, pose_to_matrix


@dataclass(frozen=True)
class ManufacturingErrors:
    """Standard deviations of the modelled errors."""

    joint_mm: float = 0.5
    leg_offset_mm: float = 0.5
    fixture_offset_mm: float = 0.5
    fixture_deg: float = 0.3


@dataclass(frozen=True)
class UnmodeledErrors:
    """Errors outside the 48-parameter model (all off by default).

    Attributes
    ----------
    actuator_scale_sd : float
        Per-leg lead-screw scale error, standard deviation (e.g. 2e-3 = 0.2 %).
    clearance_mm : float
        Joint play: each leg's effective length varies by N(0, clearance) at every move.
    compliance_mm_per_n : float
        Axial leg compliance, mm per N.
    payload_n : float
        Weight of platform, tool and guide tube, N, acting at the tube tip along base +z.
    """

    actuator_scale_sd: float = 0.0
    clearance_mm: float = 0.0
    compliance_mm_per_n: float = 0.0
    payload_n: float = 30.0

    @classmethod
    def preset(cls, level: str) -> UnmodeledErrors:
        """``none``, ``typical`` or ``paper-like``."""
        presets = {"none": cls, "typical": cls.typical, "paper-like": cls.paper_like}
        if level not in presets:
            raise ValueError(f"unmodeled errors: expected one of {sorted(presets)}, got {level!r}")
        return presets[level]()

    @classmethod
    def typical(cls) -> UnmodeledErrors:
        """A realistic set: 0.3 % lead error, 15 um play, 2 um/N legs, 3 kg payload."""
        return cls(actuator_scale_sd=3e-3, clearance_mm=0.015, compliance_mm_per_n=2e-3)

    @classmethod
    def paper_like(cls) -> UnmodeledErrors:
        """Errors large enough for the paper's regime (about 1 mm -> 0.5 mm after calibration):
        0.8 % lead error, 0.12 mm joint play, 10 um/N legs."""
        return cls(actuator_scale_sd=8e-3, clearance_mm=0.12, compliance_mm_per_n=1e-2)


def scaled_unmodeled(errors: UnmodeledErrors, factor: float) -> UnmodeledErrors:
    """Every unmodeled error times ``factor`` (the payload kept)."""
    return dataclasses.replace(
        errors,
        actuator_scale_sd=errors.actuator_scale_sd * factor,
        clearance_mm=errors.clearance_mm * factor,
        compliance_mm_per_n=errors.compliance_mm_per_n * factor,
    )


@dataclass(frozen=True, eq=False)
class AsBuiltRobot:
    """The robot as it really is: the truth behind the simulated measurements.

    Attributes
    ----------
    truth : StewartRobot
        True parameters (48 + the actuator scales, when switched on).
    unmodeled : UnmodeledErrors
    T_design_tube : (4, 4) ndarray
        The guide tube's mounting error: its real pose in its design pose's frame (the seat
        in the tool holder; identity when mounted exactly). The calibration never sees it (it
        measures the fixture's balls); the tube calibration through the tracker does.
    """

    truth: StewartRobot
    unmodeled: UnmodeledErrors
    T_design_tube: np.ndarray = field(default_factory=lambda: np.eye(4))

    def with_tube_mounting(
        self, rng: np.random.Generator, rms_mm: float, rms_deg: float
    ) -> AsBuiltRobot:
        """This robot with its tube seated off its design pose: a translation of RMS (3D)
        ``rms_mm`` and a rotation of RMS ``rms_deg`` about a random axis through the tip."""
        shift = rng.normal(0.0, rms_mm / np.sqrt(3.0), 3)
        turn = rng.normal(0.0, np.deg2rad(rms_deg) / np.sqrt(3.0), 3)
        return dataclasses.replace(
            self, T_design_tube=pose_to_matrix(np.concatenate([shift, turn]))
        )

    def achieved(self, q_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """True platform poses in the base frame for commanded displacements (K, 6) mm.

        Returns
        -------
        (K, 4, 4) ndarray
            ``T_base_platform`` of the real robot.
        """
        q = np.atleast_2d(np.asarray(q_mm, dtype=float))
        extra = np.zeros_like(q)
        u = self.unmodeled
        if u.clearance_mm > 0:
            extra += rng.normal(0.0, u.clearance_mm, q.shape)
        T = self._solve(q, extra)
        if u.compliance_mm_per_n > 0:
            extra = extra + u.compliance_mm_per_n * self._leg_forces(T)
            T = self._solve(q, extra)
        return T

    def fixture_motion(
        self, nominal: StewartRobot, pose: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """What the robot really does when commanded home, then each pose: the fixture-frame
        motions from home (K, 4, 4), joint play and compliance included.

        Parameters
        ----------
        pose : (K, 6) ndarray
            Commanded poses relative to home (mm, rad), joint values from the nominal IK
            as the controller computes them.
        """
        pose = np.asarray(pose, dtype=float)
        q = inverse_kinematics(nominal, pose_to_matrix(np.vstack([np.zeros(6), pose])))
        q[0] = 0.0
        T = self.achieved(q, rng)
        F = self.truth.params.T_fixture_platform()
        return F @ invert_transform(T[0]) @ T[1:] @ invert_transform(F)

    def _solve(self, q: np.ndarray, extra_mm: np.ndarray) -> np.ndarray:
        # FK works on displacements: express the extra length as extra displacement.
        q_eff = q + extra_mm / (1.0 + self.truth.actuator_scale)
        seed = np.broadcast_to(np.eye(4), (len(q), 4, 4))
        result = forward_kinematics(self.truth, q_eff, seed, fallback=False)
        result.raise_if_failed("as-built robot")
        return home_pose(self.truth.params) @ result.T_home_platform

    def _leg_forces(self, T_base_platform: np.ndarray) -> np.ndarray:
        """Axial leg forces (N, tension positive) holding the payload: ``f = J^-T W``."""
        J = ik_jacobian(self.truth.params, T_base_platform)
        tip = np.einsum("nij,j->ni", T_base_platform[:, :3, :3], self.truth.guide.tip_platform)
        force = np.array([0.0, 0.0, self.unmodeled.payload_n])
        W = np.concatenate([np.broadcast_to(force, tip.shape), np.cross(tip, force)], axis=1)
        return np.linalg.solve(np.swapaxes(J, 1, 2), W[:, :, None])[:, :, 0]


def make_as_built(
    nominal: StewartRobot,
    seed: int,
    errors: ManufacturingErrors | None = None,
    unmodeled: UnmodeledErrors | None = None,
) -> AsBuiltRobot:
    """Draw an as-built robot around a nominal design (seeded)."""
    errors = errors or ManufacturingErrors()
    unmodeled = unmodeled or UnmodeledErrors()
    rng = np.random.default_rng(seed)
    p = nominal.params
    params = KinematicParameters(
        base_joints=p.base_joints + rng.normal(0, errors.joint_mm, (6, 3)),
        platform_joints=p.platform_joints + rng.normal(0, errors.joint_mm, (6, 3)),
        leg_length_at_zero=p.leg_length_at_zero + rng.normal(0, errors.leg_offset_mm, 6),
        fixture_euler_zyx=p.fixture_euler_zyx + np.deg2rad(rng.normal(0, errors.fixture_deg, 3)),
        fixture_offset=p.fixture_offset + rng.normal(0, errors.fixture_offset_mm, 3),
    )
    scale = rng.normal(0, unmodeled.actuator_scale_sd, 6) if unmodeled.actuator_scale_sd else 0.0
    truth = dataclasses.replace(
        nominal,
        params=params,
        name=f"as-built truth (seed {seed})",
        actuator_scale=np.zeros(6) + scale,
        metadata={},
    )
    return AsBuiltRobot(truth, unmodeled)
