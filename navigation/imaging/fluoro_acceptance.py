"""A 2D/3D registration's result (:class:`FluoroResult`, what
:mod:`navigation.imaging.fluoro_registration` finds) and its acceptance: pure checks on what an
optimum's figures say, with the bounds of its shot set
(``TOL.fluoro_shot_bounds``: each shot's view kind, from its beam in the CT)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import SpineNavError
from navigation.imaging.fluoro_similarity import oblique_views
from navigation.tolerances import TOL


@dataclass(frozen=True)
class FluoroResult:
    """``T_ref_ct``, the similarity at the optimum (1 = identical gradients; the shots' mean),
    evaluations, and each shot's similarity there."""

    T_ref_ct: np.ndarray
    similarity: float
    evaluations: int
    shot_similarity: tuple[float, ...]
    T_ref_ct_start: np.ndarray | None = None  # the start it used (searched, when not given)
    # Each shot registered alone from the joint optimum (:func:`view_agreement`): its own
    # similarity there, and how far (mm, the targets' largest move, in its detector's plane)
    # its own optimum lies from the joint one. None: not measured (refused before it).
    view_similarity: tuple[float, ...] | None = None
    view_disagreement_mm: tuple[float, ...] | None = None
    # The start it registered from, when the given one was refused: a grid start this far
    # (mm, translation) from it (:func:`_restarts`); 0: the given (or searched) start.
    restart_mm: float = 0.0
    restart_deg: float = 0.0  # and turned this much about the pedicles' axis (:func:`_turned`)
    # The tracker's error budget propagated to the targets: its ``TOL`` quantile (mm) of the
    # largest target error (:mod:`navigation.imaging.fluoro_uncertainty`); None: not predicted.
    predicted_tre_mm: float | None = None
    # Each shot's beam (unit) in the CT at the optimum: its view kind, and so its bounds
    # (``TOL.fluoro_shot_bounds``). None: not known, every shot judged as an AP or a lateral.
    beams_ct: tuple[tuple[float, ...], ...] | None = None


class FluoroRegistrationError(SpineNavError):
    """The registration failed its acceptance check (poor similarity, a far optimum).

    ``result`` is what was found and refused (for a benchmark's record; never to be used)."""

    def __init__(self, message: str, result: FluoroResult | None = None) -> None:
        super().__init__(message)
        self.result = result


def check_fluoro_result(found: FluoroResult, moved_mm: float) -> None:
    """Refuse a registration (:class:`FluoroRegistrationError`, carrying ``found``) whose
    optimum moved the targets ``moved_mm`` (their largest move from the start) more than a
    start can be off (``TOL.max_fluoro_change_mm``); whose similarity at the joint optimum is
    under the floor ``TOL.min_fluoro_similarity`` over the shots; in which a shot is under the
    floor, at the joint optimum (two shots) or registered alone (three or more:
    ``TOL.fluoro_joint_floor_shots``); whose shots, each registered alone from it, explain
    their images less well (their mean) than the mean of their kinds' bounds
    (``TOL.fluoro_shot_bounds``: an AP and a lateral ``TOL.min_fluoro_view_similarity``, an
    oblique ``TOL.min_fluoro_oblique_view_similarity``); or whose shots' own optima lie further
    from it than ``TOL.max_fluoro_view_disagreement_mm`` in their detectors' planes."""
    if moved_mm > TOL.max_fluoro_change_mm:
        raise FluoroRegistrationError(
            f"2D/3D registration: the optimum moves the targets {moved_mm:.1f} mm from the start, "
            f"more than a start can be off ({TOL.max_fluoro_change_mm:g} mm): another level "
            "(neighbouring vertebrae look alike), or a start that is not this patient's",
            found,
        )
    joint, floor, own_bound = shot_set_bounds(found)
    _check_joint(found, floor if joint else None)
    _check_views(found, None if joint else floor, own_bound)


def shot_set_bounds(found: FluoroResult) -> tuple[bool, float, float]:
    """The image bounds of ``found``'s shot set (``TOL.fluoro_shot_bounds``: where each shot's
    floor holds, at the joint optimum or alone; the floor; the bound on the mean of the shots'
    own similarity), each shot's view kind from its beam at the optimum; beams not known: each
    an AP or a lateral (their bound, the stricter)."""
    if found.beams_ct is None:
        oblique = (False,) * len(found.shot_similarity)
    else:
        oblique = oblique_views(found.beams_ct, TOL.fluoro_oblique_deg)
    return TOL.fluoro_shot_bounds(oblique)


def _check_joint(found: FluoroResult, floor: float | None) -> None:
    """The floor on the joint optimum's similarity over the shots, and in each one (``floor``;
    None: each shot's is checked alone, :func:`_check_views`)."""
    bound = TOL.min_fluoro_similarity
    similarity, shot_similarity = found.similarity, np.asarray(found.shot_similarity)
    if not similarity >= bound:
        raise FluoroRegistrationError(
            f"2D/3D registration: similarity {similarity:.2f} at the optimum, under the "
            f"acceptance bound {bound:.2f} (another level, a failed start, or a moved patient)",
            found,
        )
    # Each shot on its own: a pose that explains one shot and not the other is two poses (the
    # reference moved between the shots, a shot's pose from another session), or a CT that is
    # the patient in one view only (front to back: 0.73 in the lateral).
    worst = int(np.argmin(shot_similarity))
    if floor is not None and not shot_similarity[worst] >= floor:
        raise FluoroRegistrationError(
            f"2D/3D registration: shot {worst + 1} of {len(shot_similarity)} matches at "
            f"{shot_similarity[worst]:.2f}, under the acceptance bound {floor:.2f}, where the "
            "others match: the shots' poses disagree (the reference moved between them?) or "
            "the CT is not this patient's in that view",
            found,
        )


def _check_views(found: FluoroResult, floor: float | None, bound: float) -> None:
    """Each shot registered alone from the joint optimum (:func:`view_agreement`): each at
    least ``floor`` (None: held at the joint optimum instead), their mean at least ``bound``
    (their kinds' bounds' mean: the tracker's error absorbed, the CT must explain the images),
    and each own optimum near the joint one."""
    if found.view_similarity is None or found.view_disagreement_mm is None:
        raise FluoroRegistrationError(
            "2D/3D registration: the shots were not each registered alone (nothing to accept)",
            found,
        )
    alone = np.asarray(found.view_similarity)
    worst = int(np.argmin(alone))
    if floor is not None and not alone[worst] >= floor:
        raise FluoroRegistrationError(
            f"2D/3D registration: shot {worst + 1} of {len(alone)}, registered alone, matches at "
            f"{alone[worst]:.2f}, under the acceptance bound {floor:.2f}: the CT is not this "
            "patient's in that view, or its pose is another's",
            found,
        )
    own = float(alone.mean())
    if not own >= bound:
        raise FluoroRegistrationError(
            f"2D/3D registration: the shots, each registered alone, match at {own:.3f}, under "
            f"the acceptance bound {bound:.3f}: the CT does not explain them there (a "
            "neighbouring level, a failed start, another patient)",
            found,
        )
    apart = np.asarray(found.view_disagreement_mm)
    worst, limit = int(np.argmax(apart)), TOL.max_fluoro_view_disagreement_mm
    if not apart[worst] <= limit:
        raise FluoroRegistrationError(
            f"2D/3D registration: shot {worst + 1} registered alone lies {apart[worst]:.1f} mm "
            f"from the joint optimum, over the acceptance bound {limit:g} mm (the tracker's "
            "error): the shots' poses disagree (the reference moved between them?)",
            found,
        )
