"""The study's 2D/3D registration (issue 22 item 4): a trial's patient registered from a tracked
C-arm's AP and lateral shots, as Mazor's Renaissance registers, in place of the paired
fiducials (``spine-nav evaluate --registration 2d3d``).

The phantom's CT (:func:`phantoms.ct.phantom_ct`, made once per case and process) is the
pre-operative CT; the shots are of the same anatomy with the C-arm's own quantum noise, about
the planned screws; the registration
(:func:`navigation.imaging.fluoro_registration.register_fluoro`)
starts 10 mm / 5 deg off the truth in a random direction, the start a coarse alignment on the
table gives. A refused registration refuses the trial, as a refused fiducial registration does.
The C-arm's tracked pose is taken as exact: the arm measures the 2D/3D registration's error on
top of the same robot, tracking and drilling chain as the fiducial arm.
"""

from __future__ import annotations

import numpy as np

from navigation.formats.mesh import load_mesh
from navigation.imaging.fluoro_registration import register_fluoro
from navigation.registration.paired_points import Registration
from phantoms.ct import PhantomCT, phantom_ct
from phantoms.fluoroscopy import coarse_start, registration_shots
from workflow.study.world import PhantomCase

START_MM, START_DEG = 10.0, 5.0  # the coarse start's distance from the truth
_CT: dict[str, PhantomCT] = {}  # per process: one CT per phantom case


def case_ct(case: PhantomCase) -> PhantomCT:
    """The case's CT (its own scanner noise, seeded by the case), made once per process."""
    key = str(case.folder)
    if key not in _CT:
        levels = [level["level"] for level in case.truth["levels"]]
        meshes = [
            (lvl, case.outer[lvl], load_mesh(case.folder / f"{lvl}_inner.stl")) for lvl in levels
        ]
        fiducials = {f["name"]: np.array(f["center_mm"]) for f in case.truth["fiducials"]}
        rng = np.random.default_rng([int(case.truth["seed"]), 22])
        _CT.clear()  # one case's CT at a time: each is ~100 MB of HU and labels
        _CT[key] = phantom_ct(meshes, fiducials, case.truth["base_plate"]["top_y_mm"], rng)
    return _CT[key]


def register_trial_fluoro(
    case: PhantomCase,
    T_ref_ct: np.ndarray,
    targets: dict[str, np.ndarray],
    rng: np.random.Generator,
) -> Registration:
    """The trial's ``T_ref_ct`` from two tracked shots (``rng``: the shots' isocentres and
    noise, the start), as a :class:`Registration` with no predicted TRE (NaN: 2D/3D
    registration has no fiducial error model to predict it from).

    Raises
    ------
    FluoroRegistrationError
        The registration failed its acceptance checks (poor similarity, a far optimum).
    """
    ct = case_ct(case)
    points = np.array(list(targets.values()))
    shots = registration_shots(ct, points, rng, T_ref_ct)
    start = coarse_start(T_ref_ct, rng, START_MM, START_DEG)
    result = register_fluoro(ct.hu, ct.affine, shots, start, points)
    return Registration(
        T_moving_fixed=result.T_ref_ct,
        fre_mm=float("nan"),
        names=[],
        residuals_mm=np.empty(0),
        loo_errors_mm=np.empty(0),
        outliers=[],
        targets=dict.fromkeys(targets, float("nan")),
        fle_mm=float("nan"),
        warnings=[f"2D/3D registration: gradient correlation {result.similarity:.3f}"],
    )
