"""The start of a 2D/3D registration found without one (issue 35): the pose the C-arm's views
imply, then a coarse global search about it at the registration's coarsest level.

The C-arm was aimed at the planned levels: the shots' central rays meet near them, and a shot
named ``ap``, ``lateral`` or ``oblique:DEG`` saw the patient as that view sees the CT
(:func:`navigation.imaging.carm.view_rotation`). The implied pose puts the targets' centre where the
central rays pass closest to one another (least squares) and turns the CT as the first named
view says. About it, translations on a grid (``SEARCH_MM`` either way, ``SEARCH_STEP_MM``
apart) are scored by gradient correlation at the coarsest level; the best distinct candidates
are refined by Powell's method over all six parameters (rotations within ``SEARCH_DEG``). Two
distinct optima that score alike are a neighbouring vertebra, which looks alike: refused
(:func:`check_unique_optimum`), never guessed between.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.optimize import minimize

from navigation.imaging.carm import view_rotation
from navigation.tolerances import TOL
from robot.transforms import (
    make_transform,
    matrix_to_pose,
    pose_to_matrix,
    rotvec_to_matrix,
    transform_points,
)

SEARCH_MM = 40.0
SEARCH_STEP_MM = 10.0  # the coarsest level's Powell captures ~10 mm: one step of the grid
SEARCH_DEG = 15.0
CANDIDATES = 4  # the grid's best distinct translations refined
DISTINCT_MM = 8.0  # optima whose targets lie further apart than this are distinct poses


def view_implied_start(shots: list, views: list[str], targets_ct: np.ndarray) -> np.ndarray:
    """``T_ref_ct`` (4, 4) the shots' views imply (module docstring).

    Parameters
    ----------
    shots : FluoroShot list (ref frame), two or more.
    views : each shot's view name (``carm-shot/1`` ``view``).
    targets_ct : (N, 3) the planned entries and tips, ct (mm).

    Raises
    ------
    ValueError
        No shot is named as a view of the patient (nothing tells how the patient lies).
    """
    named = [(s, v) for s, v in zip(shots, views, strict=True) if _is_view(v)]
    if not named:
        raise ValueError("no shot is named ap, lateral or oblique:DEG")
    shot, view = named[0]
    R_ref_ct = shot.T_ref_carm()[:3, :3] @ view_rotation(view).T
    # The point nearest every central ray: sum (I - d d^T) (x - s) = 0.
    A, b = np.zeros((3, 3)), np.zeros(3)
    for s in shots:
        T = s.T_ref_carm()
        Q = np.eye(3) - np.outer(T[:3, 2], T[:3, 2])
        A, b = A + Q, b + Q @ T[:3, 3]
    aim_ref = np.linalg.solve(A, b)
    centre = np.asarray(targets_ct, float).mean(axis=0)
    return make_transform(R_ref_ct, aim_ref - R_ref_ct @ centre)


def _is_view(view: str) -> bool:
    try:
        view_rotation(view)
    except Exception:
        return False
    return True


def global_search(score, centre: np.ndarray, T_nominal: np.ndarray, targets_ct: np.ndarray):
    """The distinct optima about ``T_nominal``, best first: [(score, x (6,)), ...].

    ``score(x)`` is the coarsest level's mean gradient correlation at the pose ``T_nominal @ C
    @ delta(x) @ C^-1`` (``x``: mm, deg about ``centre``, ct); the grid's best translations,
    ``DISTINCT_MM`` apart, are refined by Powell's method within ``SEARCH_DEG``."""
    seeds = grid_seeds(score, SEARCH_MM, SEARCH_STEP_MM, CANDIDATES)
    optima: list[tuple[float, np.ndarray]] = []
    for t in seeds:
        x = minimize(
            lambda x: -score(x) if np.all(np.abs(x[3:]) <= SEARCH_DEG) else 1.0,
            np.r_[t, 0.0, 0.0, 0.0],
            method="Powell",
            options={"xtol": 0.1, "ftol": 1e-3, "maxfev": 400},
        ).x
        optima.append((float(score(x)), x))
    optima.sort(key=lambda o: -o[0])
    C = make_transform(np.eye(3), centre)
    C_inv = make_transform(np.eye(3), -centre)

    def targets_at(x):
        delta = pose_to_matrix(np.concatenate([x[:3], np.radians(x[3:])]))
        return transform_points(T_nominal @ C @ delta @ C_inv, targets_ct)

    distinct: list[tuple[float, np.ndarray]] = []
    for s, x in optima:
        p = targets_at(x)
        if all(np.linalg.norm(p - targets_at(y), axis=1).max() > DISTINCT_MM for _, y in distinct):
            distinct.append((s, x))
    return distinct


def grid_seeds(
    score, half_mm: float, step_mm: float, count: int, away_mm: float = -1.0
) -> list[np.ndarray]:
    """The ``count`` best translations (mm, each (3,)) of a grid ``step_mm`` apart within
    ``half_mm`` either way along each axis, scored by ``score(x)`` (``x`` (6,): the translation,
    no rotation), best first, each further than ``DISTINCT_MM`` from the better ones and than
    ``away_mm`` from the grid's centre (a start already tried)."""
    axis = np.arange(-half_mm, half_mm + 1e-9, step_mm)
    grid = np.array(np.meshgrid(axis, axis, axis, indexing="ij")).reshape(3, -1).T
    grid = grid[np.linalg.norm(grid, axis=1) > away_mm]
    scores = np.array([score(np.r_[t, 0.0, 0.0, 0.0]) for t in grid])
    seeds: list[np.ndarray] = []
    for k in np.argsort(-scores):
        if len(seeds) >= count:
            break
        if all(np.linalg.norm(grid[k] - s) > DISTINCT_MM for s in seeds):
            seeds.append(grid[k])
    return seeds


def turned_about(delta: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
    """The registration's parameters (6,: mm, deg; :func:`navigation.imaging.fluoro_registration`'s
    pose about the targets' centre) of the pose ``delta`` (4, 4, about that centre) turned
    ``deg`` about the unit ``axis`` (3,) through the centre, in the CT's frame."""
    R = make_transform(rotvec_to_matrix(np.radians(deg) * np.asarray(axis, float))[0], np.zeros(3))
    p = matrix_to_pose(delta @ R)
    return np.r_[p[:3], np.degrees(p[3:])]


def check_unique_optimum(optima: list[tuple[float, np.ndarray]]) -> None:
    """Refuse (ValueError, one line) a search whose two best distinct optima score within
    ``TOL.fluoro_ambiguity_margin`` of each other: a neighbouring level, which looks alike."""
    if len(optima) >= 2 and optima[0][0] - optima[1][0] < TOL.fluoro_ambiguity_margin:
        (s0, x0), (s1, x1) = optima[:2]
        raise ValueError(
            f"two distinct optima score alike ({s0:.3f} and {s1:.3f}, "
            f"{np.linalg.norm(x0[:3] - x1[:3]):.0f} mm apart): a neighbouring level? "
            "give --init"
        )


def mask_of(drr: np.ndarray, n: int) -> np.ndarray:
    """Where the region of interest projects (its DRR over 0.05), eroded as the levels do."""
    return ndimage.binary_erosion(drr > 0.05, iterations=max(2, n // 16))
