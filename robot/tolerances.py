"""The robot room's tolerances, in one object (trimesh's ``tol`` is the model).

Each module keeps its named constant for readability, set from :data:`TOL` here, the one
place the values live. The robot's motion limits are per robot (``stewart-robot/1``
``limits``), not here.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RobotTolerances:
    """Attributes

    fk_mm : FK converges when the largest leg-length residual is below this (mm).
    fk_iterations : the most Newton updates FK makes.
    assembly_mode_deg : a Newton result further than this from home is another assembly mode.
    singular_pivot : Gaussian elimination's smallest pivot before a Jacobian counts singular.
    ball_spacing_mm : fixture balls closer than this give a frame the tracker's noise tilts.
    """

    fk_mm: float = 1e-10
    fk_iterations: int = 30
    assembly_mode_deg: float = 75.0
    singular_pivot: float = 1e-12
    ball_spacing_mm: float = 10.0


TOL = RobotTolerances()
