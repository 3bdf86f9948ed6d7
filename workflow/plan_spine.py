"""``plan --seg labels.nii.gz --levels T10-L5``: every labelled vertebra in one call, one plan.

The map is read once; its levels are measured and checked against each other
(:mod:`navigation.planning.spine_labels`: order, doubled, merged, small, missing) before anything is
planned; each plausible level's box is cut out of the map and planned, its surface and both
screws, by this process and one child beside it (two lanes on this machine, the child forked
before the map is read, so it starts with the planner imported; spawned where a fork is not
safe: :class:`common.processes.Lanes`). A pedicle
without a safe screw is refused with the best screw found; the plan names every refusal and
note.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
import trimesh

from common.errors import InputError, SpineNavError
from common.processes import Lanes
from navigation.planning.autoplan import PlanSettings, VertebraPlan, plan_safe_screws
from navigation.planning.labelmap import LABEL_SCHEMES, read_label_map, surface_of
from navigation.planning.levels import level_index, parse_range
from navigation.planning.spine_labels import LevelLabel, measure_levels, review_levels
from navigation.planning.trilinear import load_kernel
from navigation.screws import Trajectory

CROP_PAD_VOXELS = 4


@dataclass
class SpinePlan:
    """Every level's screws, surfaces and frames, and what was refused or noted."""

    trajectories: list[Trajectory] = field(default_factory=list)
    refused: dict[str, str] = field(default_factory=dict)  # "T11" or "T11 left" -> reason
    notes: list[str] = field(default_factory=list)
    meshes: dict[str, trimesh.Trimesh] = field(default_factory=dict)
    plans: dict[str, VertebraPlan] = field(default_factory=dict)
    levels: list[LevelLabel] = field(default_factory=list)


def _crop(data: np.ndarray, affine: np.ndarray, level: LevelLabel) -> tuple[np.ndarray, np.ndarray]:
    """The box of one label (padded) and its affine, so a worker gets only its vertebra (the
    box from :func:`navigation.planning.spine_labels.measure_levels`: the map is scanned once)."""
    lo = np.maximum([s.start - CROP_PAD_VOXELS for s in level.box], 0)
    hi = np.minimum([s.stop + CROP_PAD_VOXELS for s in level.box], data.shape)
    box = data[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    crop = np.where(box == level.label, level.label, 0)
    shifted = affine.copy()
    shifted[:3, 3] = affine[:3, :3] @ lo + affine[:3, 3]
    return crop.astype(np.int32), shifted


def _plan_level(job: tuple) -> tuple:
    crop, affine, value, name, source, settings = job
    try:
        surface = surface_of(crop, affine, value, name, source)
    except SpineNavError as exc:
        return name, None, None, [], {name: str(exc)}
    plan, safe, refused = plan_safe_screws(surface.mesh, name, settings)
    # The surface goes back to the plan without what trimesh cached while it was planned
    # (edges, adjacency, normals: ~24 MB a lumbar level to pickle from a child, where the
    # vertices and faces are 2 MB); the figures and the CT check read the vertices and faces.
    mesh = trimesh.Trimesh(surface.mesh.vertices, surface.mesh.faces, process=False)
    return name, mesh, plan, safe, refused


def plan_spine(
    seg: str, levels_text: str, scheme: str, settings: PlanSettings, workers: int = 2
) -> SpinePlan:
    """Plan the levels ``levels_text`` selects (``all``, ``T10-L5``, ``L3``) of a label map.

    Raises
    ------
    InputError
        An unreadable map; levels out of order or a label on two vertebrae; a level the
        scheme does not have or the map does not hold.
    PlanningError
        Not one screw could be planned.
    """
    table = LABEL_SCHEMES[scheme]
    _check_scheme_names(levels_text, table, scheme)
    # The planning child starts now, forked before anything is computed here (it has the
    # planner imported and its compiled kernel loaded at once), or spawned where a fork is not
    # safe (then its start-up, the planner's imports, overlaps the reading of the map); this
    # process plans beside it (common.processes.Lanes).
    load_kernel()
    with Lanes(workers, modules=(__name__,), fork=True) as lanes:
        out, jobs, reviewed = _review(seg, levels_text, table, settings)
        # The largest boxes first (the costliest levels: lumbar before thoracic), so that no
        # lane starts a long level when the other has nothing left; results in the map's order.
        order = sorted(range(len(jobs)), key=lambda k: -jobs[k][0].size)
        done = dict(zip(order, lanes.map(_plan_level, [jobs[k] for k in order]), strict=True))
    for name, mesh, plan, safe, refused in (done[k] for k in range(len(jobs))):
        if mesh is not None:
            out.meshes[name] = mesh
        if plan is not None:
            out.plans[name] = plan
        out.trajectories += safe
        out.refused.update(refused)
    out.notes += [f"{n} refused: {why}" for n, why in out.refused.items() if n not in reviewed]
    out.trajectories.sort(key=lambda t: (level_index(t.name.split()[0]), t.name))
    return out


def _review(
    seg: str, levels_text: str, table: dict[str, int], settings: PlanSettings
) -> tuple[SpinePlan, list, set[str]]:
    """The map read and its levels reviewed: the plan with the review's notes and refusals,
    one planning job (the level's box, cut out) per level to plan, and the levels the review
    refused."""
    data, affine = read_label_map(seg)
    present = measure_levels(data, affine, table)
    names = parse_range(levels_text, [x.name for x in present])
    review = review_levels(present, str(seg))
    out = SpinePlan(levels=present, notes=list(review.notes))
    out.refused.update({n: why for n, why in review.refused.items() if n in names})
    by_name = {x.name: x for x in present}
    jobs = [
        (*_crop(data, affine, by_name[n]), table[n], n, f"{seg} label {table[n]}", settings)
        for n in names
        if n in review.planned
    ]
    return out, jobs, set(review.refused)


def _check_scheme_names(text: str, table: dict[str, int], scheme: str) -> None:
    """A level named in ``--levels`` that the scheme has no label for is refused by name."""
    for name in re.findall(r"[A-Za-z]+\d+", text):
        key = name.upper()
        try:
            level_index(key)
        except InputError:
            continue  # parse_range says what a level name is
        if key not in table:
            levels = sorted(table, key=level_index)
            raise InputError(
                "--levels",
                "levels",
                f"levels of the {scheme} scheme ({levels[0]}-{levels[-1]})",
                f"{key} is not one",
            )
