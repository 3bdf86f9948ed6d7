"""A placed pedicle screw's head as the post-operative check knows it (issue 35): the shank (a
cylinder from the entry to the tip, what :mod:`navigation.imaging.postop` fits) carries a
polyaxial head behind the entry, the tulip that seats the rod. Its *region* is where such a
head may lie: a capped cylinder coaxial with the shank from the entry back
``TOL.postop_head_height_mm``, ``TOL.postop_head_width_mm`` across (upper bounds of the usual
tulips: ~10-13 mm across, ~12-15 mm tall), grown by ``TOL.postop_head_margin_mm`` all round
(the screw's start error, the tulip's angle on its shank, the detector's blur) and reaching
that margin past the entry, where the neck and the screw's spherical head sit.

The alignment of a shot to its CT leaves that region out with the shanks'
(:func:`navigation.imaging.postop_shots.footprint`): a head is metal the CT's DRR cannot show.
The screws' fit does not model heads (s9 measured a fitted coaxial tulip and a masked one and
both accepted wrong screws on shots without heads; the heads' metal is instead left to the
misfit, which refuses shots whose heads the shanks do not explain).
"""

from __future__ import annotations

import numpy as np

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
