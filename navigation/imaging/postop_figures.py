"""Pictures of the post-operative check (OpenCV, PNG): what a surgeon compares on the C-arm.

- a shot's overlay (``SHOT_check.png``): the shot, 8-bit, with each planned screw's axis (blue)
  and each measured one (green) drawn where the check put them (the shot's pose once aligned
  to its CT), its orientation stated (AP: the patient's left on the image's right; lateral:
  posterior on the right; cranial up);
- a screw's overlay (``SCREW.png``): that screw in every shot, cropped about its plan and
  enlarged side by side, the planned and measured axes drawn, its verdict written above.

The demo and ``spine-nav postop --figures`` write the same pictures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import atomic_write
from navigation.imaging.carm import project

PLAN_BGR, MEASURED_BGR, WHITE = (255, 160, 40), (60, 220, 60), (255, 255, 255)
SIDES = {"ap": ("R", "L"), "lateral": ("A", "P")}
SCREW_TILE_PX = 256
FIELD_MM = 30.0


def _grey(line_integrals: np.ndarray) -> np.ndarray:
    """The shot as 8-bit BGR, windowed from its 0.5th to 99.5th percentile (bone bright)."""
    import cv2

    lo, hi = np.percentile(line_integrals, [0.5, 99.5])
    image = np.clip((line_integrals - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)


def _axes(bgr, P: np.ndarray, plans, measured, scale=1.0, offset=(0.0, 0.0), width=1) -> None:
    """Draw each planned (entry, tip) and measured (head, tip) axis through ``P`` (ct)."""
    import cv2

    lines = [(PLAN_BGR, (t.entry_ct, t.tip_ct)) for t in plans]
    lines += [(MEASURED_BGR, (m.head_ct, m.tip_ct)) for m in measured if m.status == "measured"]
    for colour, ends in lines:
        a, b = np.rint((project(P, np.array(ends)) - offset) * scale).astype(int)
        cv2.line(bgr, tuple(map(int, a)), tuple(map(int, b)), colour, width, cv2.LINE_AA)


def shot_overlay(shot, plans, measured) -> np.ndarray:
    """A shot (:class:`navigation.imaging.postop_shots.PostopShot`, aligned) with every planned and
    measured axis and its orientation (h, w, 3 BGR uint8)."""
    import cv2

    bgr = _grey(shot.line_integrals)
    _axes(bgr, shot.P, plans, measured)
    h, w = bgr.shape[:2]
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(bgr, f"{shot.name.upper()}: plan blue, measured green", (8, 20), font, 0.5, WHITE)
    left, right = SIDES.get(shot.name, ("", ""))
    cv2.putText(bgr, left, (6, h // 2), font, 0.6, WHITE)
    cv2.putText(bgr, right, (w - 18, h // 2), font, 0.6, WHITE)
    cv2.putText(bgr, "cranial up", (8, h - 10), font, 0.45, WHITE)
    return bgr


def screw_overlay(shots, plan, measured) -> np.ndarray:
    """One planned screw (a ``Trajectory``) and its measurement (``MeasuredScrew``) in every
    shot: a tile a shot, cropped about the planned axis (1.6 times its projected length, at
    least ``FIELD_MM`` across),
    enlarged to ``SCREW_TILE_PX``, the verdict above ((h, w, 3) BGR uint8)."""
    import cv2

    tiles = []
    for shot in shots:
        ends = project(shot.P, np.array([plan.entry_ct, plan.tip_ct]))
        # At least 30 mm across at the screw: one seen end-on keeps its pedicle around it.
        reach = FIELD_MM / 2 * shot.px_per_mm(0.5 * (plan.entry_ct + plan.tip_ct))
        half = max(0.8 * float(np.linalg.norm(ends[1] - ends[0])), reach)
        offset = ends.mean(axis=0) - half
        scale = SCREW_TILE_PX / (2.0 * half)
        # The crop through an affine warp: a screw near the edge keeps its place in the tile.
        M = np.array([[scale, 0.0, -offset[0] * scale], [0.0, scale, -offset[1] * scale]])
        crop = cv2.warpAffine(
            shot.line_integrals.astype(np.float32),
            M,
            (SCREW_TILE_PX, SCREW_TILE_PX),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        tile = _grey(crop)  # windowed on the crop: the screw's metal and its bone both seen
        _axes(tile, shot.P, [plan], [measured], scale, offset, width=2)
        font = cv2.FONT_HERSHEY_SIMPLEX
        cv2.putText(tile, shot.name.upper(), (6, SCREW_TILE_PX - 8), font, 0.5, WHITE)
        tiles.append(tile)
    band = np.zeros((28, SCREW_TILE_PX * len(tiles), 3), np.uint8)
    cv2.putText(band, _verdict(measured), (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, WHITE)
    return np.vstack([band, np.hstack(tiles)])


def _verdict(m) -> str:
    if m.status != "measured":
        return f"{m.name}: {m.status}"
    return (
        f"{m.name}: {'on plan' if m.on_plan else 'OFF PLAN'}, entry {m.entry_deviation_mm:.1f} mm,"
        f" axis {np.degrees(m.angle_rad):.1f} deg"
    )


def file_stem(name: str) -> str:
    """A shot's or screw's name as a file name (``L3 left`` -> ``L3_left``)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def write_png(path: Path, bgr: np.ndarray) -> Path:
    """Encode ``bgr`` as PNG and write it atomically."""
    import cv2

    ok, encoded = cv2.imencode(".png", bgr)
    if not ok:
        raise InputError(str(path), "image", "an image OpenCV can encode as PNG", "refused")
    return atomic_write(path, lambda f: f.write(encoded.tobytes()), binary=True)


def write_postop_figures(folder: Path, shots, plans, measured) -> list[Path]:
    """Write ``SHOT_check.png`` for every shot and ``SCREW.png`` for every planned screw into
    ``folder``; returns the paths."""
    folder = Path(folder)
    out = [
        write_png(folder / f"{file_stem(s.name)}_check.png", shot_overlay(s, plans, measured))
        for s in shots
    ]
    by_name = {m.name: m for m in measured}
    for t in plans:
        picture = screw_overlay(shots, t, by_name[t.name])
        out.append(write_png(folder / f"{file_stem(t.name)}.png", picture))
    return out
