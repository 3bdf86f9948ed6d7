"""A placed pedicle screw's head as the post-operative check models it (issue 35): the shank
(a cylinder from the entry to the tip, what :mod:`navigation.imaging.postop` fits) carries a
polyaxial head behind the entry, the tulip that seats the rod. The check does not fit the head:
it leaves out every pixel whose ray may cross one (its *neighbourhood*), in the shadows it
finds, in the pixels it fits and in the misfit it judges.

Why a mask and not a fit: a tulip's shape is the make's (a U-shaped housing, a set screw, a rod
in it or not, open or solid) and a polyaxial tulip turns on the screw's spherical head by up to
~25-30 deg, as the rod put it; a fitted head would need that shape and that angle, and a wrong
shape would pull the shank it joins. A mask needs only an upper bound of where the head may be:
the head as a capped cylinder coaxial with the shank from the entry back
``TOL.postop_head_height_mm``, ``TOL.postop_head_width_mm`` across (upper bounds of the usual
tulips: ~10-13 mm across, ~12-15 mm tall), both grown by ``TOL.postop_head_margin_mm`` (the
screw's start error, the tulip's angle over its height, the detector's blur), and reaching that
margin past the entry, where the screw's neck and spherical head sit. The shank behind the
head in a view along the screw (the AP) is left out with it; what is left of that view (the
shank's part beyond the head's outline) and the other views fit the shank, and the catalogue
length (the known component) ties its ends.
"""

from __future__ import annotations

import numpy as np

from navigation.imaging.carm import cylinder_chords, project
from navigation.tolerances import TOL


def head_cylinder(head_ct: np.ndarray, tip_ct: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The region a screw's head may occupy: a capped cylinder's ends (3,) ct and radius (mm)
    for the shank from ``head_ct`` (the entry, where it leaves the head) to ``tip_ct``."""
    head_ct, tip_ct = np.asarray(head_ct, float), np.asarray(tip_ct, float)
    w = (tip_ct - head_ct) / max(float(np.linalg.norm(tip_ct - head_ct)), 1e-9)
    margin = TOL.postop_head_margin_mm
    back = head_ct - (TOL.postop_head_height_mm + margin) * w
    front = head_ct + margin * w
    return back, front, TOL.postop_head_width_mm / 2.0 + margin


def head_rays(source: np.ndarray, dirs: np.ndarray, heads_tips: list[np.ndarray]) -> np.ndarray:
    """Which rays (N,) bool, from ``source`` (3,) along unit ``dirs`` (N, 3) ct, may cross the
    head of any of the screws ``heads_tips`` (each (6,): head and tip, ct mm)."""
    out = np.zeros(len(dirs), bool)
    for x in heads_tips:
        back, front, radius = head_cylinder(x[:3], x[3:])
        out |= cylinder_chords(source, dirs, back, front, radius) > 0.0
    return out


def head_pixels(shot, heads_tips: list[np.ndarray]) -> np.ndarray:
    """The pixels (h, w) bool of a :class:`navigation.imaging.postop_shots.PostopShot` whose
    rays may cross the head of any of the screws ``heads_tips`` (each (6,), ct mm): computed in
    each head's box only."""
    h, w = shot.line_integrals.shape
    out = np.zeros((h, w), bool)
    for x in heads_tips:
        back, front, radius = head_cylinder(x[:3], x[3:])
        ends = project(shot.P, np.array([back, front]))
        reach = radius * shot.px_per_mm(0.5 * (back + front)) * 1.5 + 2.0  # the box, generous
        lo = np.floor(ends.min(axis=0) - reach).astype(int).clip(0, [w - 1, h - 1])
        hi = np.ceil(ends.max(axis=0) + reach).astype(int).clip(0, [w - 1, h - 1])
        if np.any(hi <= lo):
            continue
        vv, uu = np.mgrid[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
        pix = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
        hit = cylinder_chords(shot.source, shot.rays(pix), back, front, radius) > 0.0
        out[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1] |= hit.reshape(uu.shape)
    return out
