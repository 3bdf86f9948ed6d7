"""What a surgeon reviewing an automatic plan is told besides the screws (issue 36).

- :func:`check_one_body`: the mesh is one vertebra's outer surface (a second body refused, an
  inner cavity named);
- :func:`porcine_body`: the vertebra has a pig's proportions (the porcine level minimum of the
  length rule in :mod:`navigation.planning.sizing` applies);
- :func:`published_notes`: the length rule and a medial angle outside the level's published
  range (:data:`navigation.planning.levels.PUBLISHED_HUMAN`).
"""

from __future__ import annotations

import numpy as np
import trimesh

from navigation.formats.mesh import face_pieces
from navigation.planning.corridor import PlanningError
from navigation.planning.levels import published_medial_deg
from navigation.planning.raycast import raycasting_scene, signed_distance
from navigation.planning.vertebra_frame import VertebraFrame

# A porcine vertebra's body is taller than deep (height / depth 1.2-1.3 on the phantom's T10-L6,
# after Busscher 2010 and Dath 2007); a human thoracolumbar body is deeper than tall (0.7-0.9):
# the porcine level minimum applies only to a body both this tall for its depth and this shallow.
PORCINE_HEIGHT_TO_DEPTH = 1.05
PORCINE_BODY_DEPTH_MM = 25.0


def porcine_body(frame: VertebraFrame) -> bool:
    """Whether the vertebra's body has a pig's proportions (taller than deep, shallow)."""
    depth = frame.canal_center_vertebra[1] - frame.canal_half_depth_mm - frame.body_front_y_mm
    height = 2.0 * frame.body_half_height_mm
    return bool(depth < PORCINE_BODY_DEPTH_MM and height >= PORCINE_HEIGHT_TO_DEPTH * depth)


SECOND_BODY_FRACTION = 0.01  # a closed piece outside the bone this large is a second body
CAVITY_MM3 = 1.0  # a void inside the bone this large is named


def check_one_body(mesh: trimesh.Trimesh) -> list[str]:
    """What the mesh holds besides one vertebra's outer surface: a second closed body beside the
    bone (another vertebra, a screw, part of the table) is refused; an inner cavity (a closed
    surface inside the bone: a void) is named in the returned notes: the planner's and the
    judge's inside tests both read it as outside the bone, so a screw is planned around it as
    around a wall. Pieces outside the bone under ``SECOND_BODY_FRACTION`` of the main body's
    volume (marching-cubes specks) are ignored.

    Raises
    ------
    PlanningError
        A second body, named by its volume and where it lies (the mesh's frame, mm).
    """
    # One connected piece (the common case) is told by the face adjacency the mesh's checks
    # already computed, without the copy of the mesh that trimesh's split makes of each piece.
    if face_pieces(mesh).max(initial=0) == 0:
        return []
    pieces = mesh.split(only_watertight=False)
    if len(pieces) < 2:
        return []
    volumes = np.array([float(p.volume) for p in pieces])  # signed: negative faces inward
    main = int(np.argmax(np.abs(volumes)))
    main_scene = raycasting_scene(pieces[main])
    notes = []
    for k, piece in enumerate(pieces):
        if k == main:
            continue
        centre = np.round(piece.bounds.mean(axis=0), 1).tolist()
        sample = piece.vertices[:: max(1, len(piece.vertices) // 64)]
        inside = bool(np.all(signed_distance(main_scene, sample) < 0.0))
        # A void's surface faces into it (volume of the main body's opposite sign); a second
        # body overlapping the bone (a neighbour at the facets, a screw) faces out: refused.
        void = inside and volumes[k] * volumes[main] < 0.0
        if void and abs(volumes[k]) >= CAVITY_MM3:
            notes.append(
                f"the mesh has an inner cavity ({abs(volumes[k]):.0f} mm3 at {centre}): "
                "a void in the bone, planned around as outside it"
            )
        elif not void and abs(volumes[k]) >= SECOND_BODY_FRACTION * abs(volumes[main]):
            raise PlanningError(
                f"the mesh holds {len(pieces)} bodies: a second one ({abs(volumes[k]):.0f} mm3 "
                f"at {centre}, the main {abs(volumes[main]):.0f} mm3); one vertebra per mesh "
                "expected"
            )
    return notes


def published_notes(name: str, medial_deg: float, sizing: dict) -> list[str]:
    """What a surgeon reviewing the plan is told beside the screw (not a refusal): the length
    rule, and a medial angle outside the level's published human range with the reason (the
    widest screw that keeps the margin is centred among the lines that take it, which the bone
    puts there). A porcine vertebra is compared with no human table."""
    notes = [f"length: {sizing['length_rule']}"] if "length_rule" in sizing else []
    published = None if sizing.get("porcine") else published_medial_deg(name)
    if published is not None:
        _, (lo, hi), source = published
        if not lo <= medial_deg <= hi:
            notes.append(
                f"medial {medial_deg:.0f} deg, outside the published range for the level "
                f"({lo:.0f}-{hi:.0f} deg, {source}): the bone's lines that take the widest safe "
                "screw run there (convergent, in the vertebra's own frame)"
            )
    return notes
