"""The post-operative check (issue 22): each placed screw measured from two or more C-arm shots
taken after placement (AP and lateral, as the seed's surgeons took them) and compared with its
plan: the check they made by eye, made by number.

1. **The metal.** Each shot less the pre-operative CT's DRR at the shot's pose (mapped through a
   line fitted on what is not metal: a fluoroscope's line integrals are a DRR's to a scale and an
   offset), then its white top-hat (``scipy.ndimage.white_tophat``) over a square wider than any
   screw's shadow. The anatomy must match the shot (gradient correlation, metal left out, at
   least ``TOL.postop_min_similarity``): a recorded pose that is not the shot's, or a CT in
   another orientation, is refused (:func:`check_pose`).
2. **Each screw's shadow.** The metal (above ``TOL.postop_metal_fraction`` of the titanium
   ``mu d`` a ray across the axis meets) within ``TOL.postop_search_mm`` at the patient of where
   its plan projects: centroid, principal direction, extent. Its line back-projects to a plane
   through the source; the axis is where the planes meet. Written as one least-squares fit of
   head and tip (ct, mm): the projected ends' distance from each shadow's line, their position
   along it against its extent (the end caps' outline reaches ``r sqrt(1 - (w.e)^2)`` beyond
   them), a shadow hardly longer than wide (a screw seen nearly end-on) weighted by how
   uncertain its direction is, and the catalogue length (SD 2 mm). This is the start.
3. **The known component.** The screws whose shadows overlap in some shot (the left and right
   of one level in the lateral) are fitted together to every shot's metal, pixel by pixel: each
   ray's titanium in the screws' cylinders (:func:`navigation.imaging.carm.cylinder_chords`)
   against the
   metal measured (Uneri et al. 2015, known-component registration; ``least_squares``). Two
   overlapping screws are told apart by their sum: the other shots, and the overlap's double
   metal where they cross.

Plausibility: the fitted screws must explain their metal (misfit, the residuals' RMS beyond
the shots' own quantum noise over the metal's, within ``TOL.postop_max_misfit``); the measured
length must be the screw's within ``TOL.postop_length_mm`` (a screw partly hidden, two screws
taken as one). A screw seen in one shot only, or a plan none of whose screws is in the shots,
is refused; one outside a shot's field is reported so, not measured.

Written by hand: no maintained library fits a cylinder to its projections (OpenCV triangulates
points, not cylinders with extents and overlaps).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from common.errors import InputError
from common.geometry import perpendicular_basis
from navigation.imaging.carm import MU_TITANIUM_PER_MM, camera_centre, cylinder_chords, project
from navigation.imaging.postop_shots import (
    PostopShot,
    metal_image,
    near_segment,
    noise_variance,
    segment_distance,
)
from navigation.tolerances import TOL

FIT_TOLERANCES = {"ftol": 1e-5, "xtol": 1e-5, "gtol": 1e-5}  # 1e-5 of ~100 mm: 1 um
DEPTH_START_MM = 1.5  # the overlapping screws' other starts, along their axes
MU_CANCELLOUS_PER_MM = 0.026  # the bone a screw displaces (300 HU), the contrast's start
SIGMA_PERP_PX = 0.5  # a shadow's line, across (pixels, RMS): quantisation of a fitted edge
SIGMA_ALONG_PX = 1.0  # its ends, along (pixels, RMS): one pixel's quantisation per end


@dataclass(frozen=True)
class Shadow:
    """A screw's metal in one shot (pixels): centroid (2,), unit direction (2,) from the head's
    end to the tip's, extent ``(s_head, s_tip)`` along it from the centroid, the length/width
    ratio, the pixel count, and the other screws whose shadows it overlaps."""

    centroid: np.ndarray
    direction: np.ndarray
    extent: tuple[float, float]
    elongation: float
    pixels: int
    overlaps: tuple[str, ...] = ()


@dataclass(frozen=True)
class MeasuredScrew:
    """One planned screw's check: ``status`` ``"measured"``, ``"absent"`` (no metal where it was
    planned, in any shot) or ``"outside"`` (not in every shot's field: not measured); the
    measured head and tip (ct, mm), the deviations from the plan (entry and tip distance, mm;
    axis angle, radians), the length measured, the fit's misfit and the shots' shadows."""

    name: str
    status: str
    head_ct: np.ndarray | None = None
    tip_ct: np.ndarray | None = None
    entry_deviation_mm: float = float("nan")
    tip_deviation_mm: float = float("nan")
    angle_rad: float = float("nan")
    length_mm: float = float("nan")
    misfit: float = float("nan")
    shadows: dict[str, Shadow] = field(default_factory=dict)

    @property
    def on_plan(self) -> bool:
        """Within ``TOL.postop_entry_mm`` at the entry and ``TOL.postop_angle_deg``."""
        return bool(
            self.status == "measured"
            and self.entry_deviation_mm <= TOL.postop_entry_mm
            and np.degrees(self.angle_rad) <= TOL.postop_angle_deg
        )


def find_shadow(
    metal: np.ndarray, shot: PostopShot, entry_ct: np.ndarray, tip_ct: np.ndarray, diameter: float
) -> Shadow | None:
    """The metal within ``TOL.postop_search_mm`` of where the planned screw projects, or None
    when there is too little of it to be a screw (under a fifth of the expected shadow)."""
    a, b = project(shot.P, np.array([entry_ct, tip_ct]))
    mag = shot.px_per_mm(0.5 * (entry_ct + tip_ct))
    reach = (TOL.postop_search_mm + diameter / 2.0) * mag
    vv, uu = np.nonzero(near_segment(metal.shape, a, b, reach))
    pix = np.column_stack([uu, vv]).astype(float)
    threshold = TOL.postop_metal_fraction * MU_TITANIUM_PER_MM * diameter
    keep = metal[vv, uu] > threshold
    expected = max(float(np.linalg.norm(b - a)), 1.0) * diameter * mag
    if keep.sum() < max(12, 0.2 * expected):
        return None
    p = pix[keep]
    centroid = p.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((p - centroid).T))
    direction = evecs[:, 1]
    if direction @ (b - a) < 0:
        direction = -direction
    s = (p - centroid) @ direction
    # Each pixel stands for its square: the extent reaches half a pixel past the outermost.
    extent = (float(s.min()) - 0.5, float(s.max()) + 0.5)
    elongation = float(np.sqrt(evals[1] / max(evals[0], 1e-9)))
    return Shadow(centroid, direction, extent, elongation, int(keep.sum()))


def _outline_reach(P: np.ndarray, head: np.ndarray, tip: np.ndarray, radius: float):
    """The axis's ends moved out along the image's axis direction by what the end caps' outline
    reaches beyond their centres (ct, mm): ``r sqrt(1 - (w.e)^2)``, e the unit vector in the
    plane normal to the ray through the screw's middle, along the projected axis."""
    mid = 0.5 * (head + tip)
    w = (tip - head) / max(float(np.linalg.norm(tip - head)), 1e-9)
    ray = mid - camera_centre(P)
    ray /= np.linalg.norm(ray)
    e = w - (w @ ray) * ray
    n = float(np.linalg.norm(e))
    if n < 1e-9:
        return head, tip
    e /= n
    reach = radius * np.sqrt(max(0.0, 1.0 - float(w @ e) ** 2))
    return head - reach * e, tip + reach * e


def _residuals(x: np.ndarray, seen: list, radius: float, length_mm: float) -> np.ndarray:
    """The geometric residuals of a head and tip ``x`` (6,) against the shadows (each in SDs):
    across each shadow's line (a shadow hardly longer than wide: its direction uncertain, the
    across SD grows with the distance from its centroid), along it at the ends, and the
    catalogue length (SD 2 mm: the known component)."""
    head, tip = x[:3], x[3:]
    out = []
    for shot, sh in seen:
        n = np.array([-sh.direction[1], sh.direction[0]])
        half = 0.5 * (sh.extent[1] - sh.extent[0])
        sigma_angle = 0.05 / max(sh.elongation - 1.0, 0.05)  # rad: the direction's SD
        across = SIGMA_PERP_PX + half * sigma_angle
        ph, pt = project(shot.P, np.array([head, tip]))
        out += [n @ (ph - sh.centroid) / across, n @ (pt - sh.centroid) / across]
        eh, et = project(shot.P, np.array(_outline_reach(shot.P, head, tip, radius)))
        along = SIGMA_ALONG_PX * (1.0 + 1.0 / max(sh.elongation - 1.0, 0.05))
        out += [
            (sh.direction @ (eh - sh.centroid) - sh.extent[0]) / along,
            (sh.direction @ (et - sh.centroid) - sh.extent[1]) / along,
        ]
    out.append((np.linalg.norm(tip - head) - length_mm) / 2.0)
    return np.array(out)


def _first_guess(name, shots, shadows, entry_ct, tip_ct, diameter_mm, length_mm) -> np.ndarray:
    """Head and tip (6,) from the shadows' lines and extents (see the module)."""
    seen = [(s, shadows[s.name]) for s in shots if s.name in shadows]
    if len(seen) < 2:
        missing = [s.name for s in shots if s.name not in shadows]
        raise InputError(
            "--shots", name, "a screw seen in two shots", f"not found in {', '.join(missing)}"
        )
    fit = least_squares(
        _residuals,
        np.concatenate([entry_ct, tip_ct]),
        args=(seen, diameter_mm / 2.0, length_mm),
    )
    return fit.x


def _roi(shot: PostopShot, heads_tips: list[np.ndarray], diameter: float) -> np.ndarray:
    """Pixel centres (N, 2) within a screw's radius + 3 mm (at the patient) of the screws'
    projected axes, not saturated."""
    keep = np.zeros(shot.line_integrals.shape, bool)
    for x in heads_tips:
        a, b = project(shot.P, x.reshape(2, 3))
        reach = (diameter / 2.0 + 3.0) * shot.px_per_mm(0.5 * (x[:3] + x[3:]))
        keep |= near_segment(keep.shape, a, b, reach)
    keep &= ~shot.saturated
    v, u = np.nonzero(keep)
    return np.column_stack([u, v]).astype(float)


def _refine_data(
    shots: list[PostopShot], metals: list[np.ndarray], x0: list[np.ndarray], diameter: float
) -> list[tuple]:
    """What :func:`_refine` fits a group of screws to: per shot, its source (3,), the rays
    (N, 3) through the pixels of the group's region (:func:`_roi`, about the starts ``x0``
    for screws up to ``diameter`` mm), their metal (N,) and its quantum-noise variance (N,)
    (:func:`navigation.imaging.postop_shots.noise_variance`)."""
    rois = [_roi(s, x0, diameter) for s in shots]
    return [
        (
            s.source,
            s.rays(roi),
            m[roi[:, 1].astype(int), roi[:, 0].astype(int)],
            noise_variance(s, roi),
        )
        for s, m, roi in zip(shots, metals, rois, strict=True)
    ]


def _misfit(residuals: np.ndarray, data: list, scale: float) -> float:
    """The residuals' RMS beyond the shots' quantum noise (what the noise alone leaves, taken
    out in quadrature) over the metal's RMS ``scale``: 0 for a fit the noise explains. A
    screw behind a torso is seen through 0.05-0.15 of noise in line integral (more behind
    its own metal), a third of its metal's RMS: s8's rows, where the check measured such
    screws within 0.4 mm and refused them on the noise alone."""
    noise = float(np.mean(np.concatenate([d[3] for d in data])))
    excess = max(float(np.mean(residuals**2)) - noise, 0.0)
    return float(np.sqrt(excess)) / scale


def _chords_memo(data: list, diameters: list[float]):
    """``chords(j, k, head, tip)``: screw ``k``'s chords through shot ``j``'s rays
    (:func:`navigation.imaging.carm.cylinder_chords`), each kept for the head and tip it was
    computed at: a finite-difference Jacobian moves one screw's parameters at a time (or only
    the contrasts), and the others' chords are then the ones already computed, the same
    floats."""
    memo: dict[tuple[int, int], list] = {}

    def chords(j: int, k: int, head: np.ndarray, tip: np.ndarray) -> np.ndarray:
        key = (head.tobytes(), tip.tobytes())
        kept = memo.setdefault((j, k), [])
        for held, value in kept:
            if held == key:
                return value
        source, dirs = data[j][:2]
        value = cylinder_chords(source, dirs, head, tip, diameters[k] / 2)
        kept.insert(0, (key, value))
        del kept[4:]  # the base point and the latest steps
        return value

    return chords


def _refine(
    data: list, x0: list[np.ndarray], diameters: list[float], lengths: list[float]
) -> tuple[list[np.ndarray], float]:
    """Heads and tips of a group of screws (their shadows overlap in some shot) fitted jointly
    to the shots' metal (``data``, the group's rays and metal per shot: :func:`_refine_data`):
    each pixel's metal against the titanium its ray crosses in the group's cylinders
    (:func:`navigation.imaging.carm.cylinder_chords`; Uneri et al. 2015, known-component
    registration, by least squares), each at its catalogue length (head and direction: 5
    parameters; two screws over each other in a shot cannot then trade length for depth), and
    their contrast. When that leaves the metal unexplained (misfit beyond
    ``TOL.postop_max_misfit``), heads and tips free (the length measured). Returns the fits and
    the misfit (:func:`_misfit`: the residuals' RMS beyond the noise over the metal's RMS
    within the region)."""
    n = len(diameters)
    chords = _chords_memo(data, diameters)

    def residuals(ends: list[tuple[np.ndarray, np.ndarray]], contrast: np.ndarray) -> np.ndarray:
        out = []
        for j, (_, dirs, observed, _) in enumerate(data):
            predicted = np.zeros(len(dirs))
            for k, ((head, tip), c) in enumerate(zip(ends, contrast, strict=True)):
                predicted += c * chords(j, k, head, tip)
            out.append(predicted - observed)
        return np.concatenate(out)

    starts = [(x[:3], (x[3:] - x[:3]) / np.linalg.norm(x[3:] - x[:3])) for x in x0]
    rigid = _catalogue_ends(starts, lengths)
    observed = np.concatenate([d[2] for d in data])
    scale = max(float(np.sqrt(np.mean(observed**2))), 1e-9)
    fit = _best_rigid_fit(residuals, rigid, starts)
    misfit = _misfit(fit.fun, data, scale)
    x = np.concatenate([*(np.r_[h, t] for h, t in rigid(fit.x)), fit.x[5 * n :]])
    if misfit > TOL.postop_max_misfit:
        # The catalogue's screws do not explain the metal: heads and tips free (a screw of
        # another length, or one partly hidden; the length check then names it).
        def free(x: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
            return [(x[6 * k : 6 * k + 3], x[6 * k + 3 : 6 * k + 6]) for k in range(n)]

        fit = least_squares(
            lambda x: residuals(free(x), x[6 * n :]), x, diff_step=1e-4, **FIT_TOLERANCES
        )
        misfit = _misfit(fit.fun, data, scale)
        x = fit.x
    return [x[6 * k : 6 * k + 6] for k in range(n)], misfit


def _catalogue_ends(starts: list[tuple[np.ndarray, np.ndarray]], lengths: list[float]):
    """The heads and tips of screws of catalogue ``lengths`` (mm) from 5 parameters each (the
    head, ct mm; the axis tilted from its start ``w0`` by ``a e1 + b e2``)."""
    frames = [perpendicular_basis(w) for _, w in starts]

    def rigid(p: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        ends = []
        for k, ((_, w0), (e1, e2), L) in enumerate(zip(starts, frames, lengths, strict=True)):
            head, a, b = p[5 * k : 5 * k + 3], p[5 * k + 3], p[5 * k + 4]
            w = w0 + a * e1 + b * e2
            ends.append((head, head + L * w / np.linalg.norm(w)))
        return ends

    return rigid


def _best_rigid_fit(residuals, rigid, starts: list[tuple[np.ndarray, np.ndarray]]):
    """The least-squares fit of the catalogue screws (and each one's contrast, 1/mm:
    titanium less the bone it displaced, less what the beam's hardening takes; a real shot's
    metal is not the DRR's) from the best of several depth starts: screws over each other in
    a shot share one start (their union's extent), and which is deeper is then a near tie the
    fit can settle either way, so each is also started ``DEPTH_START_MM`` deeper and
    shallower than the others (a pair: both ways)."""
    n = len(starts)
    c0 = np.full(n, MU_TITANIUM_PER_MM - MU_CANCELLOUS_PER_MM)
    best = None
    for depth in _depth_starts(n):
        p0 = np.concatenate(
            [*(np.r_[h + dz * w, 0.0, 0.0] for (h, w), dz in zip(starts, depth, strict=True)), c0]
        )
        fit = least_squares(
            lambda p: residuals(rigid(p), p[5 * n :]), p0, diff_step=1e-4, **FIT_TOLERANCES
        )
        if best is None or fit.cost < best.cost:
            best = fit
    return best


def _depth_starts(n: int) -> list[np.ndarray]:
    """The depths (n,) mm along their axes the fit of ``n`` overlapping screws starts from:
    as found, then each screw ``DEPTH_START_MM`` deeper and shallower than the others."""
    starts = [np.zeros(n)]
    for k in range(n if n > 1 else 0):
        for sign in (1.0, -1.0):
            depth = np.full(n, -sign * DEPTH_START_MM / max(n - 1, 1))
            depth[k] = sign * DEPTH_START_MM
            starts.append(depth)
    return starts


def _groups(names: list[str], found: dict[str, dict[str, Shadow]]) -> list[list[str]]:
    """The screws in groups whose shadows overlap in some shot (connected components)."""
    left, groups = list(names), []
    while left:
        group, todo = [], [left.pop(0)]
        while todo:
            n = todo.pop()
            group.append(n)
            for sh in found[n].values():
                for o in sh.overlaps:
                    if o in left:
                        left.remove(o)
                        todo.append(o)
        groups.append(sorted(group, key=names.index))
    return groups


def element_px(shots: list[PostopShot], screws: list[tuple], margin: float = 1.5) -> int:
    """The top-hat's square (odd, pixels): wider than any screw's shadow in any shot."""
    widest = max(
        shot.px_per_mm(0.5 * (entry + tip)) * diameter
        for shot in shots
        for _, entry, tip, diameter, _ in screws
    )
    size = int(np.ceil(margin * widest)) + 2
    return size + 1 - size % 2


def check_screws(
    shots: list[PostopShot],
    screws: list[tuple],
    refine: bool = True,
    on_progress: Callable[[int, int], None] | None = None,
) -> list[MeasuredScrew]:
    """Measure every planned screw from the shots.

    Parameters
    ----------
    shots : list of PostopShot
        Two or more, ``P`` from ct.
    screws : list of (name, entry (3,), tip (3,), diameter_mm, length_mm)
        The plan (ct, mm).
    refine : bool
        Fit the screws to the metal (step 3); False: the shadows' lines alone (the benchmark's
        peer; no misfit check).
    on_progress : callable (done, total), optional
        Called as the fits go (screws fitted so far, screws to fit): a progress bar's.

    Returns
    -------
    list of MeasuredScrew, in the plan's order (``"absent"``: no metal where it was planned in
    any shot; ``"outside"``: not in every shot's field, not measured).

    Raises
    ------
    InputError
        A screw seen in only one shot, a fit that does not explain its shots' metal (shots of
        other poses or times), a length unlike the screw's.
    """
    size = element_px(shots, screws)
    metals = [metal_image(shot, size) for shot in shots]
    outside = {name for name, entry, tip, *_ in screws if not _in_every_field(shots, entry, tip)}
    inside = [row for row in screws if row[0] not in outside]
    if not inside:
        raise InputError(
            "--shots", "screws", "shots of the plan's screws", "no planned screw in their field"
        )
    found: dict[str, dict[str, Shadow]] = {name: {} for name, *_ in inside}
    for shot, metal in zip(shots, metals, strict=True):
        for name, entry, tip, diameter, _ in inside:
            sh = find_shadow(metal, shot, entry, tip, diameter)
            if sh is not None:
                found[name][shot.name] = sh
        _mark_overlaps(found, shot, inside)
    by_name = {row[0]: row for row in screws}
    # Seen in one shot only, and there on another screw's shadow: that screw's metal, this one
    # not placed. Seen alone in one shot and not in another: refused (by _first_guess).
    present = [
        name
        for name, *_ in inside
        if len(found[name]) >= 2 or any(not sh.overlaps for sh in found[name].values())
    ]
    if not present:
        raise InputError(
            "--shots",
            "screws",
            "shots of the plan's screws",
            "no planned screw's metal where it was planned (another level, or before placement?)",
        )
    first = {n: _first_guess(n, shots, found[n], *by_name[n][1:]) for n in present}
    for name in set(found) - set(present):
        found[name] = {}
    if refine:
        fitted = _fitted(shots, metals, _groups(present, found), first, by_name, on_progress)
    else:
        fitted = {n: (first[n], 0.0) for n in present}
    if on_progress is not None:
        on_progress(len(present), len(present))
    out = []
    for name, entry, tip, _, length in screws:
        if name not in fitted:
            out.append(MeasuredScrew(name, "outside" if name in outside else "absent"))
            continue
        x, misfit = fitted[name]
        out.append(_checked(name, x, misfit, entry, tip, length, found[name]))
    return out


def _fitted(shots, metals, groups, first, by_name, on_progress) -> dict[str, tuple]:
    """Each group's screws fitted to the metal (:func:`_refine`), one group after another;
    ``{name: (head and tip (6,), misfit)}``."""
    out: dict[str, tuple] = {}
    total = sum(len(g) for g in groups)
    for group in groups:
        if on_progress is not None:
            on_progress(len(out), total)
        x0 = [first[n] for n in group]
        diameters = [by_name[n][3] for n in group]
        data = _refine_data(shots, metals, x0, max(diameters))
        xs, misfit = _refine(data, x0, diameters, [by_name[n][4] for n in group])
        out |= {n: (x, misfit) for n, x in zip(group, xs, strict=True)}
    return out


def _in_every_field(shots: list[PostopShot], entry: np.ndarray, tip: np.ndarray) -> bool:
    """Whether the planned screw projects inside every shot (by its search reach)."""
    for shot in shots:
        h, w = shot.line_integrals.shape
        ends = project(shot.P, np.array([entry, tip]))
        reach = TOL.postop_search_mm * shot.px_per_mm(0.5 * (entry + tip))
        if np.any(ends < reach) or np.any(ends > np.array([w - 1, h - 1]) - reach):
            return False
    return True


def _checked(name, x, misfit, entry_ct, tip_ct, length_mm, shadows) -> MeasuredScrew:
    """The measured screw, after its plausibility checks (see :func:`check_screws`)."""
    head, tip = x[:3], x[3:]
    if not misfit <= TOL.postop_max_misfit:
        raise InputError(
            "--shots",
            name,
            f"shots one screw explains (misfit within {TOL.postop_max_misfit:g})",
            f"misfit {misfit:.2f}: shots of other poses or times, or not the plan's CT",
        )
    measured = float(np.linalg.norm(tip - head))
    if not abs(measured - length_mm) <= TOL.postop_length_mm:
        raise InputError(
            "--shots",
            name,
            f"its {length_mm:g} mm screw (within {TOL.postop_length_mm:g} mm)",
            f"{measured:.1f} mm measured (partly hidden, or two screws as one)",
        )
    planned = (tip_ct - entry_ct) / np.linalg.norm(tip_ct - entry_ct)
    axis = (tip - head) / measured
    return MeasuredScrew(
        name,
        "measured",
        head,
        tip,
        float(np.linalg.norm(head - entry_ct)),
        float(np.linalg.norm(tip - tip_ct)),
        float(np.arccos(np.clip(planned @ axis, -1.0, 1.0))),
        measured,
        misfit,
        shadows,
    )


def _mark_overlaps(found: dict, shot: PostopShot, screws: list[tuple]) -> None:
    """Name, on each shadow, the other screws whose planned shadows run within a screw's width
    of it over a third of its length in this shot (they share its pixels)."""
    segs = {}
    for name, entry, tip, diameter, _ in screws:
        a, b = project(shot.P, np.array([entry, tip]))
        segs[name] = (a, b, diameter * shot.px_per_mm(0.5 * (entry + tip)))
    for name, (a, b, width) in segs.items():
        if shot.name not in found[name]:
            continue
        samples = a + np.linspace(0.0, 1.0, 9)[:, None] * (b - a)
        others = []
        for other, (c, d, w2) in segs.items():
            if (
                other != name
                and np.mean(segment_distance(samples, c, d) < (width + w2) / 2) > 1 / 3
            ):
                others.append(other)
        if others:
            sh = found[name][shot.name]
            found[name][shot.name] = Shadow(
                sh.centroid, sh.direction, sh.extent, sh.elongation, sh.pixels, tuple(others)
            )
