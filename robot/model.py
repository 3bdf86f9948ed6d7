"""The Stewart robot model: the 48 kinematic parameters and the robot around them.

The 48-parameter order is the one of docs/design.md section 4 and is defined here only: every other
module reaches the vector through :meth:`KinematicParameters.to_vector`,
:meth:`KinematicParameters.from_vector`, :func:`parameter_names` and the layout below
(:data:`LEG_BLOCK`, :func:`leg_base`, :func:`leg_platform`, :func:`leg_length`,
:data:`FIXTURE_ANGLES`, :data:`FIXTURE_OFFSET`, :data:`N_LEG_PARAMETERS`; the extended
model's six actuator scales follow at :func:`actuator_scale`).

====================  ==========================================================
index                 meaning
====================  ==========================================================
``7(i-1) + 0..2``     ``b_i`` x, y, z (mm), base joint of leg i in the base frame
``7(i-1) + 3..5``     ``p_i`` x, y, z (mm), platform joint of leg i, platform frame
``7(i-1) + 6``        ``l0_i`` (mm), leg length at zero actuator displacement
``42..44``            fixture Euler angles alpha, beta, gamma (rad), frame B in A
``45..47``            fixture offset n1, n2, n3 (mm): origin of B in A
====================  ==========================================================
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.errors import InputError
from common.files import numbers
from common.geometry import closest_pair, line_likeness, perpendicular_basis
from robot.tolerances import TOL
from robot.transforms import euler_to_matrix, make_transform

N_LEGS = 6
LEG_BLOCK = 7  # per leg: b_i (3), p_i (3), l0_i (1)
N_LEG_PARAMETERS = N_LEGS * LEG_BLOCK  # 42: the leg blocks come first
FIXTURE_ANGLES = slice(N_LEG_PARAMETERS, N_LEG_PARAMETERS + 3)  # alpha, beta, gamma (rad)
FIXTURE_OFFSET = slice(N_LEG_PARAMETERS + 3, N_LEG_PARAMETERS + 6)  # n1, n2, n3 (mm)
N_PARAMETERS = N_LEG_PARAMETERS + 6  # 48
N_ACTUATOR_SCALES = N_LEGS  # the extended model appends one scale per leg (54 in all)
MODEL = "robot model"  # the source the model's own checks name (readers restate it: robot.formats)
MAX_ACTUATOR_SCALE = 0.5  # |s_i| beyond this is not a scale error but a wrong actuator


def leg_base(i: int) -> slice:
    """Indices of ``b_i`` (x, y, z) of leg ``i`` (0-based) in the parameter vector."""
    return slice(LEG_BLOCK * i, LEG_BLOCK * i + 3)


def leg_platform(i: int) -> slice:
    """Indices of ``p_i`` (x, y, z) of leg ``i`` (0-based)."""
    return slice(LEG_BLOCK * i + 3, LEG_BLOCK * i + 6)


def leg_length(i: int) -> int:
    """Index of ``l0_i`` of leg ``i`` (0-based)."""
    return LEG_BLOCK * i + 6


def actuator_scale(i: int, start: int = N_PARAMETERS) -> int:
    """Index of leg ``i``'s actuator scale: appended after ``start`` parameters (the 48, or
    the 42 leg parameters in a block without the fixture)."""
    return start + i


def _frozen_array(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A read-only finite array of ``shape``; an InputError (a ValueError) naming ``name``."""
    array = numbers(value, shape, MODEL, name)
    array.setflags(write=False)
    return array


def _check_balls(balls: np.ndarray) -> None:
    """Refuse fixture balls too close together or on one line (no fixture frame)."""
    i, j, closest = closest_pair(balls)
    if closest < TOL.ball_spacing_mm:
        raise InputError(
            MODEL,
            "balls_mm",
            f"ball centres at least {TOL.ball_spacing_mm:.0f} mm apart",
            f"balls {i + 1} and {j + 1} {closest:.3f} mm apart",
        )
    if line_likeness(balls) < 0.1:  # nearly on one line: the roll about it is not defined
        raise InputError(
            MODEL,
            "balls_mm",
            "three distinct, non-collinear ball centres",
            f"a spread ratio of {line_likeness(balls):.3f} off their line",
        )


def parameter_names() -> list[str]:
    """Names of the 48 parameters in vector order, with units, e.g. ``"b3_y_mm"``."""
    names = []
    for i in range(1, N_LEGS + 1):
        names += [f"b{i}_{axis}_mm" for axis in "xyz"]
        names += [f"p{i}_{axis}_mm" for axis in "xyz"]
        names.append(f"l0_{i}_mm")
    names += ["fixture_alpha_rad", "fixture_beta_rad", "fixture_gamma_rad"]
    names += ["fixture_n1_mm", "fixture_n2_mm", "fixture_n3_mm"]
    return names


@dataclass(frozen=True, eq=False)
class KinematicParameters:
    """The 48 parameters of the paper's error model (docs/design.md section 4).

    Attributes
    ----------
    base_joints : (6, 3) ndarray
        Base joint centres ``b_i``, base frame, mm.
    platform_joints : (6, 3) ndarray
        Platform joint centres ``p_i``, platform frame, mm.
    leg_length_at_zero : (6,) ndarray
        Leg lengths ``l0_i`` at zero actuator displacement, mm.
    fixture_euler_zyx : (3,) ndarray
        Platform frame B in fixture frame A, ZYX Euler angles (alpha, beta, gamma), rad
        (paper eq. 11).
    fixture_offset : (3,) ndarray
        Origin of B in A, ``[n1, n2, n3]``, mm (paper eq. 12).
    """

    base_joints: np.ndarray
    platform_joints: np.ndarray
    leg_length_at_zero: np.ndarray
    fixture_euler_zyx: np.ndarray
    fixture_offset: np.ndarray

    def __post_init__(self) -> None:
        shapes = {
            "base_joints": (N_LEGS, 3),
            "platform_joints": (N_LEGS, 3),
            "leg_length_at_zero": (N_LEGS,),
            "fixture_euler_zyx": (3,),
            "fixture_offset": (3,),
        }
        for name, shape in shapes.items():
            object.__setattr__(self, name, _frozen_array(getattr(self, name), shape, name))
        if np.any(self.leg_length_at_zero <= 0):
            raise InputError(
                MODEL,
                "leg_length_at_zero",
                "positive lengths",
                str(self.leg_length_at_zero.tolist()),
            )

    def to_vector(self) -> np.ndarray:
        """The 48-vector in the documented order (module docstring), mm and rad."""
        legs = np.concatenate(
            [self.base_joints, self.platform_joints, self.leg_length_at_zero[:, None]], axis=1
        )
        return np.concatenate([legs.ravel(), self.fixture_euler_zyx, self.fixture_offset])

    @classmethod
    def from_vector(cls, vector: np.ndarray) -> KinematicParameters:
        """Inverse of :meth:`to_vector`: a (48,) vector, mm and rad."""
        vector = np.asarray(vector, dtype=float)
        if vector.shape != (N_PARAMETERS,):
            raise InputError(
                MODEL, "parameter vector", f"shape ({N_PARAMETERS},)", str(list(vector.shape))
            )
        return cls(
            base_joints=np.array([vector[leg_base(i)] for i in range(N_LEGS)]),
            platform_joints=np.array([vector[leg_platform(i)] for i in range(N_LEGS)]),
            leg_length_at_zero=np.array([vector[leg_length(i)] for i in range(N_LEGS)]),
            fixture_euler_zyx=vector[FIXTURE_ANGLES],
            fixture_offset=vector[FIXTURE_OFFSET],
        )

    def T_fixture_platform(self) -> np.ndarray:
        """Platform frame B in fixture frame A, (4, 4) (paper eqs. 11-12)."""
        return make_transform(euler_to_matrix(self.fixture_euler_zyx), self.fixture_offset)

    def key(self) -> bytes:
        """Bytes that identify the parameter values (for caches)."""
        return self.to_vector().tobytes()


@dataclass(frozen=True, eq=False)
class Limits:
    """Every limit a commanded pose must respect (docs/design.md section 4).

    Attributes
    ----------
    stroke_mm : (2,) ndarray
        Actuator displacement range ``[min, max]``, mm.
    orientation_max : float
        Bound on each ZYX angle of the pose relative to home, rad (paper: 20 deg).
    base_cone : float
        Largest angle between a leg and its base joint's neutral axis, rad.
    platform_cone : float
        Largest angle between a leg and its platform joint's neutral axis, rad.
    condition_max : float
        Bound on the condition number of the scaled IK Jacobian (distance to singularity).
    """

    stroke_mm: np.ndarray
    orientation_max: float = float(np.deg2rad(20.0))
    base_cone: float = float(np.deg2rad(40.0))
    platform_cone: float = float(np.deg2rad(40.0))
    condition_max: float = 25.0

    def __post_init__(self) -> None:
        stroke = _frozen_array(self.stroke_mm, (2,), "stroke_mm")
        if not stroke[0] < 0.0 < stroke[1]:
            raise InputError(
                MODEL, "stroke_mm", "[min, max] with min < 0 < max", str(stroke.tolist())
            )
        object.__setattr__(self, "stroke_mm", stroke)
        for name in ("orientation_max", "base_cone", "platform_cone"):
            value = float(numbers(getattr(self, name), (), MODEL, name))
            if not 0.0 < value < np.pi / 2:
                raise InputError(
                    MODEL, name, "an angle in (0, 90) deg", f"{np.rad2deg(value):.6g} deg"
                )
            object.__setattr__(self, name, value)
        condition = float(numbers(self.condition_max, (), MODEL, "condition_max"))
        if not condition > 1.0:
            raise InputError(MODEL, "condition_max", "a number > 1", f"{condition:.6g}")
        object.__setattr__(self, "condition_max", condition)


@dataclass(frozen=True, eq=False)
class GuideTube:
    """The guide tube on the platform.

    Attributes
    ----------
    tip_platform : (3,) ndarray
        Tube tip (the ``guide`` frame origin), platform frame, mm (default 80 mm along the
        platform's z axis: the shipped robot's, and a file's without ``tip_mm``).
    axis_platform : (3,) ndarray
        Unit insertion direction (the ``guide`` frame z axis), platform frame (default +z).
    diameter_mm : float
        Inner diameter of the tube, mm.
    x_platform : (3,) ndarray or None
        The guide frame's x axis (its roll about the tube), platform frame; None: the platform
        x axis made perpendicular to the tube. A calibrated robot states it, so that the guide
        frame stays the one fixed to the tool interface.
    """

    tip_platform: np.ndarray = (0.0, 0.0, 80.0)
    axis_platform: np.ndarray = (0.0, 0.0, 1.0)
    diameter_mm: float = 6.5
    x_platform: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "tip_platform", _frozen_array(self.tip_platform, (3,), "tip_mm"))
        axis = numbers(self.axis_platform, (3,), MODEL, "axis")
        norm = np.linalg.norm(axis)
        if norm < 1e-9:
            raise InputError(MODEL, "axis", "a non-zero direction", str(axis.tolist()))
        object.__setattr__(self, "axis_platform", _frozen_array(axis / norm, (3,), "axis"))
        diameter = float(numbers(self.diameter_mm, (), MODEL, "diameter_mm"))
        if not diameter > 0.0:
            raise InputError(MODEL, "diameter_mm", "a positive diameter", f"{diameter:.6g}")
        object.__setattr__(self, "diameter_mm", diameter)
        if self.x_platform is not None:
            x = _frozen_array(self.x_platform, (3,), "x_axis")
            x_norm = np.linalg.norm(x)
            if x_norm < 1e-9 or np.linalg.norm(np.cross(x, axis / norm)) < 1e-6 * x_norm:
                raise InputError(
                    MODEL, "x_axis", "a direction not along the tube axis", str(x.tolist())
                )
            object.__setattr__(self, "x_platform", x)

    def T_platform_guide(self) -> np.ndarray:
        """The guide frame in the platform frame, (4, 4): origin at the tip, z along the axis.

        x is ``x_platform`` (or the platform x axis; platform y if that is nearly parallel)
        made perpendicular to z.
        """
        z = self.axis_platform
        u, v = perpendicular_basis(z, self.x_platform)
        R = np.column_stack([v, -u, z])  # x: the reference made perpendicular to z
        return make_transform(R, self.tip_platform)


@dataclass(frozen=True)
class MarkerArray:
    """The robot's tracked marker array on the tool interface, as designed.

    The tool interface carries the calibration fixture while the robot is calibrated, then the
    guide tube and this array; the optical tracker sees the array, never the tube. The tube's
    roll about its axis cannot be measured by sliding a pointer down it, so guidance takes it
    from here (:func:`navigation.live.guidance.tube_in_marker`).

    Attributes
    ----------
    euler_zyx : (3,) ndarray
        The array's frame in the fixture frame A: ZYX Euler angles, rad.
    offset : (3,) ndarray
        The array's origin in frame A, mm.
    """

    euler_zyx: np.ndarray
    offset: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "euler_zyx", _frozen_array(self.euler_zyx, (3,), "euler_zyx"))
        object.__setattr__(self, "offset", _frozen_array(self.offset, (3,), "offset_mm"))

    def T_fixture_marker(self) -> np.ndarray:
        """The array's frame in the fixture frame A, (4, 4)."""
        return make_transform(euler_to_matrix(self.euler_zyx), self.offset)


@dataclass(frozen=True, eq=False)
class StewartRobot:
    """A Stewart robot: the 48 parameters plus what is not identified.

    Attributes
    ----------
    name : str
        Free text.
    params : KinematicParameters
        The 48 kinematic and fixture parameters.
    fixture_balls : (B, 3) ndarray
        The three laser-tracker target balls in the fixture frame A, mm: ball 1 at the origin,
        ball 2 on +x, ball 3 in the xy plane (paper sec. II-B).
    limits : Limits
        Stroke, orientation, joint cones and singularity bound.
    guide : GuideTube
        The guide tube on the platform.
    actuator_scale : (6,) ndarray
        Per-leg actuator scale error ``s_i`` (extended calibration model): a commanded
        displacement ``q_i`` lengthens leg i by ``q_i (1 + s_i)``. Zero for a nominal robot.
    metadata : dict
        Further blocks of the file kept as they are (calibration provenance, uncertainty).
    marker : MarkerArray or None
        The tracked marker array's mounting on the tool interface (design); None when the file
        does not state it.
    """

    name: str
    params: KinematicParameters
    fixture_balls: np.ndarray
    limits: Limits
    guide: GuideTube
    actuator_scale: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS))
    metadata: dict = field(default_factory=dict)
    marker: MarkerArray | None = None

    def __post_init__(self) -> None:
        raw = self.fixture_balls
        rows = len(raw) if isinstance(raw, list | tuple | np.ndarray) and len(raw) >= 3 else 3
        balls = _frozen_array(raw, (rows, 3), "balls_mm")  # three balls or more
        _check_balls(balls)
        object.__setattr__(self, "fixture_balls", balls)
        scale = _frozen_array(self.actuator_scale, (N_LEGS,), "actuator_scale")
        if np.any(np.abs(scale) >= MAX_ACTUATOR_SCALE):
            raise InputError(
                MODEL,
                "actuator_scale",
                f"6 scale errors with |s| < {MAX_ACTUATOR_SCALE:g}",
                str(scale.tolist()),
            )
        object.__setattr__(self, "actuator_scale", scale)

    def leg_lengths_for(self, q: np.ndarray) -> np.ndarray:
        """Leg lengths (mm) that displacements ``q`` (..., 6) mm produce: ``l0 + q (1 + s)``."""
        return self.params.leg_length_at_zero + np.asarray(q, dtype=float) * (
            1.0 + self.actuator_scale
        )

    def displacements_for(self, lengths: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`leg_lengths_for`: displacements (mm) for leg lengths (..., 6) mm."""
        return (np.asarray(lengths, dtype=float) - self.params.leg_length_at_zero) / (
            1.0 + self.actuator_scale
        )

    def with_params(self, params: KinematicParameters) -> StewartRobot:
        """The same robot with other kinematic parameters."""
        return dataclasses.replace(self, params=params)

    def with_vector(self, vector: np.ndarray) -> StewartRobot:
        """The same robot with the parameters of a 48-vector (see module docstring)."""
        return self.with_params(KinematicParameters.from_vector(vector))

    def platform_radius(self) -> float:
        """RMS distance of the platform joints from the platform origin, mm.

        The length that makes the IK Jacobian's rotational columns commensurate with its
        translational ones (condition-number limit).
        """
        return float(np.sqrt(np.mean(np.sum(self.params.platform_joints**2, axis=1))))
