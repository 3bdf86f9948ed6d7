"""The levels of a spine label map and whether they are plausible, before any is planned.

A segmentation (TotalSegmentator, a VerSe-style map, a person with a brush) numbers the
vertebrae; a wrong number plans a screw on the wrong level. Every level's label is measured
(voxels, volume, centroid, height along the spine, its connected pieces) and checked against
its neighbours, the way a reviewer reads a label map:

- **order**: along the spine the levels must run cranial to caudal in their anatomical order
  (the spine's axis from the levels' centroids, its cranial end the patient's superior);
  out of order, the map's numbering cannot be trusted: the map is refused;
- **doubled**: one level's label on two separate vertebrae (two large pieces a vertebra's
  height apart): refused likewise;
- **merged**: one label much larger and taller than its neighbours (two levels in one
  label): that level is refused;
- **small**: one label much smaller than its neighbours (cut by the scan's edge, a partial
  label): that level is refused (neighbours: the median of up to two levels either side);
- **missing**: a level absent between two present ones: noted; when the two are adjacent
  vertebrae (one level's spacing apart) the numbering skips a level, and both are refused;
- **counted from the sacrum**: radiologists number the lumbar spine up from the sacrum, so
  when the map holds the sacrum (``S1``) the vertebra directly above it (one disc apart) must
  be L5 (or a transitional L6); any other name (L5 called L4: every level above it numbered
  one too high) refuses the whole map. A single vertebra's shape cannot say this: the
  pedicle widths and angles of adjacent levels overlap (Zindrick 1987), and on the shared
  mean L4 and L5 the planner's isthmus widths run opposite to the published means.

The thresholds are :data:`SPINE_LABEL_TOL`'s. Pure functions on the map's arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from common.errors import InputError
from navigation.planning.levels import all_levels, level_index


@dataclass(frozen=True)
class SpineLabelTolerances:
    """Attributes

    small_fraction : a level whose volume is below this fraction of its neighbours' median is
        refused (a vertebra cut by the scan's edge is a fraction of one).
    merged_volume, merged_height : a level whose volume and height along the spine both exceed
        these multiples of its neighbours' medians holds two vertebrae (two levels are 2x and
        about 2x; adjacent human levels differ by 10-20 %).
    doubled_piece : a label whose second piece holds more than this fraction of its voxels,
        and lies more than ``doubled_spacing`` of the level spacing from the first, is on two
        vertebrae (segmentation noise is a few per cent).
    adjacent_spacing : two present levels with a level missing between them whose centroids are
        less than this multiple of the median level spacing apart are adjacent vertebrae.
    disc_spacing : a level whose lowest voxels lie less than this multiple of the level spacing
        above the sacrum's highest is directly above it (a disc is a third of a level's
        spacing; a vertebra between them would make it more than one).
    """

    small_fraction: float = 0.5
    merged_volume: float = 1.6
    merged_height: float = 1.4
    doubled_piece: float = 0.25
    doubled_spacing: float = 0.6
    adjacent_spacing: float = 1.5
    disc_spacing: float = 0.5


SPINE_LABEL_TOL = SpineLabelTolerances()
SACRUM_NEIGHBOURS = ("L5", "L6")  # the vertebra directly above the sacrum
# A human spine's levels; T13 and L6 are transitional (a few per cent of people).
HUMAN_LEVELS = frozenset(
    [f"C{k}" for k in range(1, 8)]
    + [f"T{k}" for k in range(1, 13)]
    + [f"L{k}" for k in range(1, 6)]
)


@dataclass(frozen=True)
class LevelLabel:
    """One level's label in a map (LPS, mm)."""

    name: str
    label: int
    voxels: int
    volume_mm3: float
    centroid_lps: np.ndarray
    points_lps: np.ndarray = field(repr=False)  # a sample of its voxel centres (K, 3)
    pieces: tuple[tuple[int, np.ndarray], ...] = field(repr=False)  # (voxels, centroid)
    box: tuple[slice, ...] = field(default=(), repr=False)  # where it lies in the map (voxels)


@dataclass(frozen=True)
class LevelReview:
    """What the checks found: the levels to plan, those refused and why, and notes."""

    planned: list[str]
    refused: dict[str, str]
    notes: list[str]


def measure_levels(
    data: np.ndarray, affine: np.ndarray, table: dict[str, int], names: list[str] | None = None
) -> list[LevelLabel]:
    """Every level of ``table`` (name -> label) present in the map (or only ``names``).

    ``data`` holds integer labels; ``affine`` maps voxel indices to RAS world mm.
    """
    wanted = {v: k for k, v in table.items() if names is None or k in names}
    values = [v for v in wanted if v <= int(data.max(initial=0))]
    boxes = ndimage.find_objects(np.where(np.isin(data, values), data, 0))
    voxel_mm3 = float(abs(np.linalg.det(affine[:3, :3])))
    out = []
    for value in values:
        box = boxes[value - 1] if value - 1 < len(boxes) else None
        if box is None:
            continue
        mask = data[box] == value
        labels, _ = ndimage.label(mask, structure=np.ones((3, 3, 3)))
        sizes = np.bincount(labels.ravel())[1:]
        offset = np.array([s.start for s in box])

        def lps(ijk: np.ndarray, offset: np.ndarray = offset) -> np.ndarray:
            ras = (ijk + offset) @ affine[:3, :3].T + affine[:3, 3]
            return ras * np.array([-1.0, -1.0, 1.0])

        pieces = tuple(
            (int(sizes[k]), lps(np.argwhere(labels == k + 1).mean(axis=0)[None])[0])
            for k in np.argsort(-sizes)[:2]
        )
        idx = np.argwhere(mask)
        step = max(1, len(idx) // 4000)
        out.append(
            LevelLabel(
                wanted[value],
                value,
                int(mask.sum()),
                float(mask.sum()) * voxel_mm3,
                lps(idx.mean(axis=0)[None])[0],
                lps(idx[::step].astype(float)),
                pieces,
                box,
            )
        )
    return sorted(out, key=lambda x: level_index(x.name))


def spine_axis(levels: list[LevelLabel]) -> np.ndarray:
    """The spine's cranial direction (unit, LPS) from the levels' centroids (the patient's
    superior axis with fewer than three levels)."""
    if len(levels) < 3:
        return np.array([0.0, 0.0, 1.0])
    c = np.array([x.centroid_lps for x in levels])
    _, _, Vt = np.linalg.svd(c - c.mean(axis=0))
    axis = Vt[0]
    return axis if axis[2] >= 0 else -axis


def review_levels(
    levels: list[LevelLabel],
    source: str,
    expected: set[str] | None = None,
    tol: SpineLabelTolerances = SPINE_LABEL_TOL,
) -> LevelReview:
    """Check the levels (cranial to caudal) as the module docstring says. ``expected``: the
    levels a spine of this scheme has (a level between two present ones is missing only if
    expected; default every human level, without the transitional T13 and L6).

    Raises
    ------
    InputError
        Levels out of order along the spine, or a level's label on two vertebrae.
    """
    if not levels:
        raise InputError(source, "labels", "at least one vertebra of the scheme", "none")
    expected = HUMAN_LEVELS if expected is None else expected
    axis = spine_axis(levels)
    height = np.array([x.centroid_lps @ axis for x in levels])
    _check_order(levels, height, source)
    spacing = _level_spacing(levels, height, expected)
    _check_doubled(levels, spacing, source, tol)
    _check_sacral_count(levels, axis, spacing, source, tol)
    refused = _implausible_sizes(levels, axis, tol)
    notes = _gaps(levels, height, spacing, expected, refused, tol)
    notes += [f"{name} refused: {why}" for name, why in refused.items()]
    return LevelReview([x.name for x in levels if x.name not in refused], refused, notes)


def _check_order(levels: list[LevelLabel], height: np.ndarray, source: str) -> None:
    """Levels must run cranial to caudal along the spine (``height``: mm along its axis)."""
    for a, b, ha, hb in zip(levels, levels[1:], height, height[1:], strict=False):
        if hb >= ha:
            raise InputError(
                source,
                "labels",
                "levels in anatomical order along the spine (cranial to caudal)",
                f"{b.name} lies above {a.name}",
            )


def _level_spacing(levels: list[LevelLabel], height: np.ndarray, expected: set[str]) -> float:
    """The spine's level spacing (mm): the median between neighbours one level apart (all
    neighbours when none are; inf for one level)."""
    spacing = float(np.median(-np.diff(height))) if len(levels) > 1 else np.inf
    order = [n for n in all_levels() if n in expected or n in {x.name for x in levels}]
    rank = [order.index(x.name) for x in levels]
    unit = [
        h0 - h1
        for h0, h1, r0, r1 in zip(height, height[1:], rank, rank[1:], strict=False)
        if r1 - r0 == 1
    ]
    return float(np.median(unit)) if unit else spacing


def _check_doubled(
    levels: list[LevelLabel], spacing: float, source: str, tol: SpineLabelTolerances
) -> None:
    """A level's label on two vertebrae (a second piece of its size, a level's spacing
    away) is refused."""
    for x in levels:
        if len(x.pieces) > 1 and x.pieces[1][0] > tol.doubled_piece * x.voxels:
            apart = float(np.linalg.norm(x.pieces[0][1] - x.pieces[1][1]))
            if apart > tol.doubled_spacing * spacing:
                raise InputError(
                    source,
                    "labels",
                    "one vertebra per level label",
                    f"{x.name} (label {x.label}) is on two vertebrae {apart:.0f} mm apart",
                )


def _implausible_sizes(
    levels: list[LevelLabel], axis: np.ndarray, tol: SpineLabelTolerances
) -> dict[str, str]:
    """Levels refused for their size against up to two neighbours either side (their median
    is not thrown by one implausible level): much smaller (cut, partial), or two in one."""
    refused: dict[str, str] = {}
    extents = [_extent(x, axis) for x in levels]
    for k, x in enumerate(levels):
        near = [j for j in (k - 2, k - 1, k + 1, k + 2) if 0 <= j < len(levels)]
        if not near:
            continue
        volume = float(np.median([levels[j].volume_mm3 for j in near]))
        tall = float(np.median([extents[j] for j in near]))
        ratio = x.volume_mm3 / volume
        if ratio < tol.small_fraction:
            refused[x.name] = (
                f"{x.name} is much smaller than its neighbours (volume x{ratio:.2f}): cut by "
                "the scan's edge or a partial label"
            )
        elif ratio > tol.merged_volume and extents[k] > tol.merged_height * tall:
            refused[x.name] = (
                f"{x.name} looks like two vertebrae in one label (volume x{ratio:.1f}, height "
                f"x{extents[k] / tall:.1f} of its neighbours)"
            )
    return refused


def _gaps(
    levels: list[LevelLabel],
    height: np.ndarray,
    spacing: float,
    expected: set[str],
    refused: dict[str, str],
    tol: SpineLabelTolerances,
) -> list[str]:
    """Expected levels missing between two present ones: adjacent vertebrae (the numbering
    skips: both refused, in ``refused``) or a real gap (a note)."""
    notes: list[str] = []
    index = [level_index(x.name) for x in levels]
    for (a, ia, ha), (b, ib, hb) in zip(
        zip(levels, index, height, strict=True),
        zip(levels[1:], index[1:], height[1:], strict=True),
        strict=False,
    ):
        missing = [n for n in all_levels()[ia + 1 : ib] if n in expected]
        if not missing:
            continue
        gap = (ha - hb) / spacing if np.isfinite(spacing) and spacing > 0 else np.inf
        if gap < tol.adjacent_spacing:
            reason = (
                f"{a.name} and {b.name} are adjacent vertebrae ({gap:.1f} level spacings apart): "
                f"the numbering skips {', '.join(missing)}"
            )
            refused.setdefault(a.name, reason)
            refused.setdefault(b.name, reason)
        else:
            notes.append(
                f"{', '.join(missing)} not in the label map (between {a.name} and {b.name}, "
                f"{gap:.1f} level spacings apart): not planned"
            )
    return notes


def _check_sacral_count(
    levels: list[LevelLabel],
    axis: np.ndarray,
    spacing: float,
    source: str,
    tol: SpineLabelTolerances,
) -> None:
    """The vertebra one disc above the sacrum is L5 (or L6): else the map is refused.

    Raises
    ------
    InputError
        Another level lies directly above ``S1`` (the gap between its lowest voxels and the
        sacrum's highest under ``tol.disc_spacing`` level spacings: no vertebra between)."""
    names = [x.name for x in levels]
    if "S1" not in names or names.index("S1") == 0:
        return
    above, sacrum = levels[names.index("S1") - 1], levels[names.index("S1")]
    if above.name in SACRUM_NEIGHBOURS:
        return
    gap = float(
        np.percentile(above.points_lps @ axis, 2) - np.percentile(sacrum.points_lps @ axis, 98)
    )
    if np.isfinite(spacing) and gap < tol.disc_spacing * spacing:
        raise InputError(
            source,
            "labels",
            "L5 (or a transitional L6) directly above the sacrum (S1): the lumbar levels are "
            "counted up from it",
            f"{above.name} lies one disc above S1 ({gap:.0f} mm): L5 labelled {above.name}? "
            "every level above it would be numbered one too high",
        )


def _extent(level: LevelLabel, axis: np.ndarray) -> float:
    h = level.points_lps @ axis
    return float(np.percentile(h, 95) - np.percentile(h, 5))
