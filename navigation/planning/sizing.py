"""The largest safe screw in a pedicle, and the length rule (used by
:mod:`navigation.planning.autoplan`).

**Length rule** (issue 36: the screw a surgeon would choose). The vertebra bounds the length
from below, not the line: the depth D is the path from the entry to the anterior cortex along the
vertebra's own pedicle axis (the line through the isthmus centre along the pedicle, turned to
converge: medial >= 0), or the corridor's chord where that is longer, measured before any screw
line is chosen. The shortest acceptable screw
is the shortest catalogue length that reaches ``DEPTH_FRACTION`` (70 %) of D (rounded up: the
length nearest 70 % could be 2.5 mm short of it, a 20 mm screw in a 31 mm porcine axis, 65 %),
never below the catalogue's level minimum (lumbar and sacral 35 mm, thoracic 25 mm, a porcine
vertebra 20 mm); the longest is the longest within ``length_fraction`` (80 %) of D. Where that
minimum is above 80 % of D (no catalogue length between 70 and 80 %, or the level minimum
longer), the minimum itself if it stops ``TIP_CLEARANCE_MM`` short of the cortex, else the side
is refused with the depth and the minimum. Every screw keeps the rule on its own line too: a line
whose path is too short for the minimum (a diverging line whose chord is 28 mm) is no candidate,
so no screw is ever planned short. Between the lengths, **diameter comes first** (pull-out
strength grows with the diameter); then the longest length that keeps the margin.

**Largest diameter.** The bone decides it, not the isthmus width or a per-level prior:

1. seeds: the corridor's fan (every line the corridor search evaluated) at the shortest
   acceptable length, its best line and the corridor's centre;
2. a hill climb about each seed on the grid: fans of the pivot moved across the line and the
   angles turned one step each way (steps from 1.5 mm and 3 deg down to 0.2 mm and
   0.4 deg), each measured with a screw of the size the previous fan found (the grid's
   margins are exact for the radius they are measured with);
3. from the largest catalogue diameter the measured room allows (plus the grid's
   ``SIZE_SLACK_MM``) down: for each length, longest first, each finest fan's best line
   that takes it (and, when that one misses the margin by at most ``NEAR_MISS_MM``, the
   next ones up to ``EXACT_TRIES``), checked with the exact margins
   (:func:`navigation.planning.margins.screw_margins`: grade A, the required margin, the whole
   circumference inside within ``MAX_ENTRY_ZONE_MM`` of the entry). The first that passes is the
   size. A smaller screw on the line that failed is no answer: the margin is judged from 2 mm
   past the full entry, which a thinner screw reaches sooner, nearer the entry cortex, so on
   one line a 4.5 mm screw can keep no more margin than an 8.5 mm one; the next lines can.
   Among the lines that take the size, the centre of the lines about the corridor is chosen
   (the screw centred in the pedicle, stable for a moved copy of the bone).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from navigation.planning.corridor import (
    TIP_CLEARANCE_MM,
    LineRooms,
    SdfGrid,
    direction_from_angles,
    line_paths,
    screw_rooms,
)
from navigation.planning.margins import BreachContext, screw_margins
from navigation.planning.screw_lines import (
    Fan,
    Line,
    local_fan,
    moves,
)
from navigation.screws import Catalogue, Screw

MAX_ENTRY_ZONE_MM = 10.0  # a screw must be fully inside the bone within this depth
SIZE_SLACK_MM = 0.25  # the exact check may allow a screw this much thicker than the grid
# The shortest acceptable screw reaches this fraction of the pedicle axis's depth to the
# anterior cortex: 70-80 % of the way is the common teaching (Krag et al., J Spinal Disord
# 1988;1:287-294: pull-out grows with the depth of insertion; 80 % is the planner's longest).
DEPTH_FRACTION = 0.7
# The level minimum (mm) when the catalogue names none: a lumbar screw that does not reach the
# body is a stub (lumbar screws are 40-55 mm, thoracic 30-45 mm). A porcine vertebra (body taller
# than deep) takes the porcine entry: its pedicle axis is some 30 mm deep (Busscher et al., Eur
# Spine J 2010; Dath et al., Clin Biomech 2007), 70 % of which is 21 mm.
DEFAULT_LEVEL_MIN_MM = {"lumbar": 35.0, "sacral": 35.0, "thoracic": 25.0, "porcine": 20.0}
UNNAMED_MIN_MM = 25.0  # cervical or a vertebra without a level name
LOCAL_STEPS = ((1.5, 3.0), (0.75, 1.5), (0.35, 0.7), (0.2, 0.4))  # (pivot mm, angle deg)
CLIMBS = 3  # local fans at one step while the best line is not the centre
CENTRE_ALTERNATIVES = 3  # lines nearest the centre tried when the centre itself fails
EXACT_TRIES = 3  # a fan's best lines checked exactly for a size before the next size down
NEAR_MISS_MM = 0.1  # ... when the best fell short of the margin by no more than this
# A size whose best line missed the margin by no more than REFINE_MISS_MM: the line moved one
# step at a time (pivot across the line, each angle), checked exactly, while the margin grows
# (the grid's room can miss a wall the exact check sees near the entry cortex, on a terraced
# surface from a label map: a neighbouring line keeps it). At most REFINED_SIZES sizes.
REFINE_MISS_MM = 0.25
EXACT_STEPS = ((0.5, 1.0), (0.25, 0.5))  # (pivot mm, angle deg)
EXACT_CLIMBS = 3
REFINED_SIZES = 3


@dataclass(frozen=True)
class LengthWindow:
    """The lengths a pedicle's screw may have (catalogue, mm), from the pedicle axis's depth.

    ``lengths_mm`` (descending) run from ``minimum_mm`` (never below it) to the longest within
    ``fraction`` of the depth (or the minimum itself where the level's minimum is longer and
    stops ``TIP_CLEARANCE_MM`` short of the cortex)."""

    lengths_mm: tuple[float, ...]  # descending
    depth_mm: float
    minimum_mm: float  # the shortest acceptable screw
    level_min_mm: float  # the catalogue's minimum for the level
    fraction: float

    def allows(self, length_mm: float, path_mm: float) -> bool:
        """Whether a screw of ``length_mm`` keeps the length rule on a line whose path to the
        anterior cortex is ``path_mm``: not below the minimum, and within ``fraction`` of the
        line's own path (where the level's minimum is above ``fraction`` of the depth, the
        minimum may instead stop ``TIP_CLEARANCE_MM`` short of it)."""
        return bool(self.allows_paths(length_mm, np.asarray([path_mm], float))[0])

    def allows_paths(self, length_mm: float, path_mm: np.ndarray) -> np.ndarray:
        """:meth:`allows` for one length on lines with paths ``path_mm`` (N,), mm."""
        path = np.asarray(path_mm, float)
        if length_mm < self.minimum_mm - 1e-9:
            return np.zeros(path.shape, bool)
        forced = self.minimum_mm > self.fraction * self.depth_mm + 1e-9
        short_enough = length_mm <= self.fraction * path + 1e-9
        if forced and length_mm <= self.minimum_mm + 1e-9:
            short_enough |= length_mm <= path - TIP_CLEARANCE_MM
        return short_enough

    def describe(self) -> str:
        """The rule in one phrase, for the plan's notes."""
        return (
            f"pedicle axis {self.depth_mm:.1f} mm deep to the anterior cortex: "
            f"{self.minimum_mm:.0f}-{self.lengths_mm[0]:.0f} mm "
            f"({DEPTH_FRACTION:.0%}-{self.fraction:.0%} of it, level minimum "
            f"{self.level_min_mm:.0f} mm)"
        )


def level_minimum_mm(region: str | None, catalogue: Catalogue, porcine: bool = False) -> float:
    """The catalogue's shortest screw for a level's region (mm): its ``min_length_mm``
    entry, else :data:`DEFAULT_LEVEL_MIN_MM`; a porcine vertebra takes the porcine entry."""
    table = {**DEFAULT_LEVEL_MIN_MM, **(catalogue.min_length_mm or {})}
    key = "porcine" if porcine else (region or "")
    return float(table.get(key, UNNAMED_MIN_MM))


def length_window(
    depth_mm: float,
    region: str | None,
    catalogue: Catalogue,
    fraction: float,
    porcine: bool = False,
) -> tuple[LengthWindow | None, str]:
    """The catalogue lengths a pedicle whose axis is ``depth_mm`` deep may take (longest
    first), or None and why not.

    The shortest acceptable is the shortest catalogue length at or above ``DEPTH_FRACTION``
    of the depth and the level's minimum; the longest is the longest within ``fraction``, or
    the minimum itself when it is longer and stops ``TIP_CLEARANCE_MM`` short of the anterior
    cortex."""
    lengths = catalogue.lengths_mm
    level_min = level_minimum_mm(region, catalogue, porcine)
    if not any(n >= level_min - 1e-9 for n in lengths):
        return None, f"the catalogue has no screw of the level's {level_min:.0f} mm minimum"
    # Rounded up, never to the nearest: the minimum is a floor (a screw under 70 % of the
    # axis's depth is not acceptable), and with 5 mm steps the nearest may lie 2.5 mm under it.
    aim = DEPTH_FRACTION * depth_mm
    reaching = [n for n in lengths if n >= max(aim, level_min) - 1e-9]
    if not reaching:
        return None, (
            f"the pedicle axis is {depth_mm:.1f} mm deep to the anterior cortex: the catalogue's "
            f"longest screw ({max(lengths):.0f} mm) is short of {100 * DEPTH_FRACTION:.0f} % of it"
        )
    low = min(reaching)
    top = catalogue.longest_length(fraction * depth_mm)
    if top is None or top < low:
        if low > depth_mm - TIP_CLEARANCE_MM:
            return None, (
                f"the pedicle axis is {depth_mm:.1f} mm deep to the anterior cortex: the shortest "
                f"acceptable screw ({low:.0f} mm, level minimum {level_min:.0f} mm) does not fit"
            )
        top = low
    window = tuple(n for n in lengths[::-1] if low <= n <= top)
    return LengthWindow(window, depth_mm, low, level_min, fraction), ""


@dataclass(frozen=True)
class Sized:
    """The chosen screw on its line (vertebra frame), with what the search measured."""

    screw: Screw
    entry: np.ndarray
    direction: np.ndarray
    path_mm: float
    grid_diameter_mm: float  # the largest diameter the grid allowed at the chosen length
    exact_checks: int


def _measure(
    sdf: SdfGrid, sign: float, lines: list[Line], radius: float, longest: float, arch_y: float
) -> LineRooms:
    p = np.array([x.pivot for x in lines])
    d = direction_from_angles(
        sign, np.array([x.medial for x in lines]), np.array([x.sagittal for x in lines])
    )
    return screw_rooms(sdf, p, d, radius, longest, arch_y, fine=True)


def _fit(
    rooms: LineRooms,
    probe: float,
    length: float,
    margin_mm: float,
    arch_y: float,
    window: LengthWindow,
) -> np.ndarray:
    """The diameter (mm) each line takes on the grid at ``length``: its room for the probe
    radius it was measured with, less the margin; -inf where the screw is not wholly inside
    within the entry zone, does not enter through the posterior elements, or breaks the
    length rule on the line's own path (the climb follows only lines the exact check can
    accept: a line whose path is too short for the length is no candidate, however roomy)."""
    fit = 2.0 * (rooms.margin(length) + probe - margin_mm)
    usable = entry_ok(rooms.full_entry_mm, rooms.entry, arch_y)
    usable &= window.allows_paths(length, rooms.path_mm)
    return np.where(usable, fit, -np.inf)


def entry_ok(full_entry_mm: np.ndarray, entry: np.ndarray, arch_y: float) -> np.ndarray:
    """The planner's entry rule: the screw's whole circumference inside the bone within
    ``MAX_ENTRY_ZONE_MM`` of the entry, and the entry through the posterior elements, behind
    the canal's posterior wall (``arch_y`` along the vertebra's posterior axis): a line that
    enters the side of the body is not a pedicle screw (vertebra frame, mm)."""
    return (np.asarray(full_entry_mm) <= MAX_ENTRY_ZONE_MM) & (np.asarray(entry)[..., 1] >= arch_y)


def rule_failures(
    m: object,
    entry: np.ndarray,
    path_mm: float,
    length_mm: float,
    window: LengthWindow,
    arch_y: float,
    margin_mm: float,
) -> list[str]:
    """What a screw breaks of the planner's rule, each in words a surgeon reads (vertebra
    frame): the margin (grade A, at least ``margin_mm`` past the full entry), the full entry
    (the whole circumference in bone within ``MAX_ENTRY_ZONE_MM`` of the entry), the entry
    behind the canal's posterior wall, and the length rule on the line's own path."""
    out = []
    if m.grade != "A" or m.margin_mm < margin_mm - 1e-6:
        out.append(f"under the required {margin_mm:.1f} mm margin")
    if m.full_entry_mm > MAX_ENTRY_ZONE_MM:
        out.append(
            f"not wholly in bone until {m.full_entry_mm:.1f} mm past the entry "
            f"(the rule: within {MAX_ENTRY_ZONE_MM:.0f} mm)"
        )
    if entry[1] < arch_y:
        out.append("its entry lies in front of the canal's posterior wall (the side of the body)")
    if not window.allows(length_mm, path_mm):
        out.append(
            f"its line's path to the anterior cortex ({path_mm:.1f} mm) is too short for "
            f"{length_mm:.0f} mm"
        )
    return out


def sized_on_line(
    sdf: SdfGrid,
    scene_v: o3d.t.geometry.RaycastingScene,
    context_v: BreachContext,
    sign: float,
    line: Line,
    length_mm: float,
    diameter_mm: float,
    window: LengthWindow,
    margin_mm: float,
) -> tuple[tuple[Screw, np.ndarray, np.ndarray, float, object], list[str]]:
    """A screw of this size on this line, measured exactly (vertebra frame): ``((screw,
    entry, direction, path_mm, margins), broken)``, ``broken`` the parts of the rule it
    breaks (:func:`rule_failures`; empty: it may be planned)."""
    d = direction_from_angles(sign, line.medial, line.sagittal)
    ok, entry, path = line_paths(sdf, line.pivot[None], d[None])
    screw = Screw(diameter_mm, length_mm)
    if not ok[0]:
        return (screw, line.pivot, d, 0.0, None), ["no path through the pedicle on this line"]
    m = screw_margins(scene_v, entry[0], d, length_mm, diameter_mm, None, context_v, sdf)
    broken = rule_failures(
        m, entry[0], float(path[0]), length_mm, window, context_v.arch_front_y_mm, margin_mm
    )
    return (screw, entry[0], d, float(path[0]), m), broken


def largest_screw(
    sdf: SdfGrid,
    scene_v: o3d.t.geometry.RaycastingScene,
    context_v: BreachContext,
    sign: float,
    seeds: list[tuple[Line, float, float]],
    corridor: Line,
    window: LengthWindow,
    catalogue: Catalogue,
    margin_mm: float,
) -> Sized | None:
    """The largest catalogue screw (diameter first, then length) that keeps ``margin_mm`` on
    a line near the seeds (vertebra frame); None when none passes the exact check.

    ``seeds`` are ``(line, length, radius)``: a line of the corridor's fan with the most room
    for a screw of that length, and the screw radius that room suggests. About each, local
    fans, coarse to fine, follow the room for that length, each measured with the size the
    previous one found (the grid's margins are exact for the radius they are measured with).
    """
    arch_y = context_v.arch_front_y_mm
    finest = _climb_seeds(sdf, sign, seeds, window, catalogue, margin_mm, arch_y)
    # Each length's grid fit on every finest fan, once (the exact checks and the search read it).
    fit_at = {
        n: [_fit(rooms, probe, n, margin_mm, arch_y, window) for _, rooms, probe, _ in finest]
        for n in window.lengths_mm
    }
    exact = _Exact(sdf, scene_v, context_v, sign, window, margin_mm, fit_at)
    found = _climbed(exact, [fan for fan, *_ in finest], catalogue, window, sign)
    if found is None:
        return None
    return _centred(exact, found, sdf, corridor, catalogue) or found


def _climb_seeds(
    sdf: SdfGrid,
    sign: float,
    seeds: list[tuple[Line, float, float]],
    window: LengthWindow,
    catalogue: Catalogue,
    margin_mm: float,
    arch_y: float,
) -> list[tuple[list[Line], LineRooms, float, Line]]:
    """The hill climb on the grid about each distinct seed (:func:`largest_screw`): its finest
    fan, that fan's rooms, the probe radius they were measured with, and the best line."""
    longest = window.lengths_mm[0]
    r_lo, r_hi = catalogue.diameters_mm[0] / 2.0, catalogue.diameters_mm[-1] / 2.0 + 0.5
    finest: list[tuple[list[Line], LineRooms, float, Line]] = []
    unique = {(*np.round(x.pivot, 6), x.medial, x.sagittal): (x, n, r) for x, n, r in seeds[::-1]}
    for line, objective, radius in list(unique.values())[::-1]:
        radius = float(np.clip(radius, r_lo, r_hi))
        for pivot_mm, angle_deg in LOCAL_STEPS:
            for _ in range(CLIMBS):
                fan = local_fan(sign, line, pivot_mm, angle_deg)
                rooms = _measure(sdf, sign, fan, radius, longest, arch_y)
                fit = _fit(rooms, radius, objective, margin_mm, arch_y, window)
                k = int(np.argmax(fit))
                line, probe = fan[k], radius
                if np.isfinite(fit[k]):  # measure the next fan with the size this one found
                    radius = float(np.clip(fit[k] / 2.0 + margin_mm, r_lo, r_hi))
                if k == 0:
                    break
        finest.append((fan, rooms, probe, line))
    return finest


@dataclass
class _Exact:
    """The exact check of a screw on a line (vertebra frame; :func:`sized_on_line`'s, with the
    grid's estimate), counting the checks; ``shortfall``: how far the last check fell short of
    the margin (0: it passed, or another rule failed). ``fit_at``: each length's grid fit on
    the finest fans, for the grid's largest diameter a :class:`Sized` reports."""

    sdf: SdfGrid
    scene_v: o3d.t.geometry.RaycastingScene
    context_v: BreachContext
    sign: float
    window: LengthWindow
    margin_mm: float
    fit_at: dict[float, list[np.ndarray]]
    checks: int = 0
    shortfall: float = 0.0

    @property
    def top_grid(self) -> float:
        """The grid's largest fit at any length, mm."""
        return max(float(f.max()) for fits in self.fit_at.values() for f in fits)

    def __call__(self, line: Line, length: float, diameter: float) -> Sized | None:
        self.shortfall = 0.0
        d = direction_from_angles(self.sign, line.medial, line.sagittal)
        ok, entry, path = line_paths(self.sdf, line.pivot[None], d[None])
        if not ok[0] or not self.window.allows(length, float(path[0])):
            return None  # the line's own chord: a moved line may be shorter than the corridor's
        self.checks += 1
        m = screw_margins(
            self.scene_v, entry[0], d, length, diameter, None, self.context_v, self.sdf
        )
        arch_y = self.context_v.arch_front_y_mm
        broken = rule_failures(
            m, entry[0], float(path[0]), length, self.window, arch_y, self.margin_mm
        )
        if broken:
            if len(broken) == 1 and m.grade == "A" and m.margin_mm < self.margin_mm:
                self.shortfall = self.margin_mm - m.margin_mm  # else another rule
            return None
        # The grid's largest at this length (a line the exact climb reached may be the only
        # one that keeps the length rule there: then the grid's largest at any length).
        grid = max(float(f.max()) for f in self.fit_at[length])
        top = self.top_grid
        grid = grid if np.isfinite(grid) else (top if np.isfinite(top) else 0.0)
        return Sized(Screw(diameter, length), entry[0], d, float(path[0]), grid, self.checks)


def _climbed(
    exact: _Exact, fans: list[list[Line]], catalogue: Catalogue, window: LengthWindow, sign: float
) -> Sized | None:
    """From the largest diameter the grid allows down, the first line of the finest ``fans``
    (longest length first) that passes the exact check; when a size's lines all missed the
    margin by no more than ``REFINE_MISS_MM``, the nearest miss moved by the exact climb (for
    at most ``REFINED_SIZES`` sizes)."""
    top_grid = exact.top_grid
    refined = 0
    for diameter in [x for x in catalogue.diameters_mm if x <= top_grid + 2 * SIZE_SLACK_MM][::-1]:
        near: list[tuple[float, Line, float]] = []  # (shortfall, line, length)
        for length in window.lengths_mm:
            for fan, fit in zip(fans, exact.fit_at[length], strict=True):
                order = np.argsort(-fit, kind="stable")[:EXACT_TRIES]
                for rank, k in enumerate(order[fit[order] >= diameter - 2 * SIZE_SLACK_MM]):
                    if rank > 0 and exact.shortfall > NEAR_MISS_MM:
                        break  # the line before missed by far: its neighbours will too
                    sized = exact(fan[int(k)], length, diameter)
                    if sized is not None:
                        return sized
                    if 0.0 < exact.shortfall <= REFINE_MISS_MM:
                        near.append((exact.shortfall, fan[int(k)], length))
        if near and refined < REFINED_SIZES:
            refined += 1
            _, line, length = min(near, key=lambda x: x[0])
            sized = _exact_climb(exact, lambda: exact.shortfall, sign, line, length, diameter)
            if sized is not None:
                return sized
    return None


def _centred(
    exact: _Exact, found: Sized, sdf: SdfGrid, corridor: Line, catalogue: Catalogue
) -> Sized | None:
    """The line for the size found: the centre of the lines about the corridor's centre that
    take it at the longest length any of them takes it (the screw centred in the pedicle, not
    wherever the climb stopped: a moved copy gets the same line), checked exactly with its
    nearest lines. A size that fits only off the corridor (a sliver the climb found) gives way
    to the next smaller one, centred: the size at most one step below the largest found. None
    if neither centres (then the climbed line)."""
    window, margin_mm, arch_y = exact.window, exact.margin_mm, exact.context_v.arch_front_y_mm
    cf = Fan.about(exact.sign, corridor)
    smaller = [x for x in catalogue.diameters_mm if x < found.screw.diameter_mm][-1:]
    for diameter in [found.screw.diameter_mm, *smaller]:
        rooms = screw_rooms(sdf, cf.p, cf.d, diameter / 2.0, window.lengths_mm[0], arch_y)
        for length in window.lengths_mm:  # each length's margin from the same stations
            excess = _fit(rooms, diameter / 2.0, length, margin_mm, arch_y, window) - (
                diameter - 2 * SIZE_SLACK_MM
            )
            centre = cf.centre(excess)
            if centre is None:
                continue
            for line in [centre, *cf.nearest(excess, centre, CENTRE_ALTERNATIVES)]:
                centred = exact(line, length, diameter)
                if centred is not None:
                    return centred
    return None


def _exact_climb(exact, shortfall, sign: float, line: Line, length: float, diameter: float):
    """Move ``line`` one step at a time (the pivot across it, the medial and the sagittal
    angle, each way; :data:`EXACT_STEPS` coarse to fine), each move checked exactly by
    ``exact`` (``shortfall()``: how far the last check fell short of the margin), toward the
    least shortfall while it shrinks; the first move that passes (a :class:`Sized`), or None."""
    best = shortfall()
    for pivot_mm, angle_deg in EXACT_STEPS:
        for _ in range(EXACT_CLIMBS):
            scored = []
            for move in moves(sign, line, pivot_mm, angle_deg):
                sized = exact(move, length, diameter)
                if sized is not None:
                    return sized
                if shortfall() > 0.0:  # only the margin missed
                    scored.append((shortfall(), move))
            if not scored or min(s for s, _ in scored) >= best - 0.01:
                break
            best, line = min(scored, key=lambda x: x[0])
    return None
