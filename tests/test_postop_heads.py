"""The post-operative check on shots it did not render (issue 35, s9): screws with polyaxial
heads (tulips) behind the entry, which the check's fit does not model, are refused, never
measured wrong; the shot is compared with its CT only about its screws (tissue beyond the CT's
field elsewhere does not decide), on a smooth background; a head's wide metal is masked. The
shots are synthetic, their metal ray-marched here through an implicit screw and head (samples
along each ray, not the product's analytic chords), on a smooth anatomy the DRR holds."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from common.errors import InputError
from navigation.imaging.carm import project
from navigation.imaging.postop import check_screws
from navigation.imaging.postop_shots import (
    PostopShot,
    _metal_mask,
    anatomy_similarity,
    footprint,
    screws_band,
)
from navigation.imaging.screw_heads import head_cylinder
from navigation.tolerances import TOL

MU = 0.104  # titanium less the bone it displaced, 1/mm
PIXELS, FOCAL_PX, DEPTH_MM = 192, 1500.0, 600.0  # 2.5 px/mm at the screw
HEAD_RADIUS_MM, HEAD_HEIGHT_MM = 5.5, 14.0  # an 11 x 14 mm tulip
STEP_MM = 0.25  # the ray-march's step (mm)


def _camera(beam: np.ndarray, up: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``P`` (3, 4) of a pinhole ``DEPTH_MM`` from ``centre`` (3,) along ``beam``, its third row
    the depth (mm)."""
    b = beam / np.linalg.norm(beam)
    v = up - (up @ b) * b
    v /= np.linalg.norm(v)
    u = np.cross(v, b)
    R = np.array([u, v, b])
    source = centre - DEPTH_MM * b
    K = np.array([[FOCAL_PX, 0, PIXELS / 2 - 0.5], [0, FOCAL_PX, PIXELS / 2 - 0.5], [0, 0, 1]])
    return K @ np.column_stack([R, -R @ source])


def _inside(points: np.ndarray, head, tip, radius_mm, head_on: bool) -> np.ndarray:
    """Which points (N, 3) lie in the shank (``radius_mm``, head to tip) or its head."""
    w = (tip - head) / np.linalg.norm(tip - head)
    rel = points - head
    t = rel @ w
    r = np.linalg.norm(rel - np.outer(t, w), axis=1)
    shank = (t >= 0) & (t <= np.linalg.norm(tip - head)) & (r <= radius_mm)
    if not head_on:
        return shank
    return shank | ((t < 0) & (t >= -HEAD_HEIGHT_MM) & (r <= HEAD_RADIUS_MM))


def _metal(P: np.ndarray, head, tip, radius_mm, head_on=True) -> np.ndarray:
    """The screw's line integral (PIXELS, PIXELS): each pixel's ray sampled every
    ``STEP_MM`` over 80 mm about the screw, the samples inside counted."""
    M = P[:, :3]
    source = -np.linalg.solve(M, P[:, 3])
    v, u = np.mgrid[0:PIXELS, 0:PIXELS]
    pix = np.column_stack([u.ravel(), v.ravel(), np.ones(u.size)])
    dirs = np.linalg.solve(M, pix.T).T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    middle = 0.5 * (head + tip)
    out = np.zeros(len(dirs))
    for s in np.arange(-40.0, 40.0, STEP_MM):
        depth = float(np.linalg.norm(middle - source)) + s
        out += _inside(source + depth * dirs, head, tip, radius_mm, head_on)
    return (MU * STEP_MM * out).reshape(PIXELS, PIXELS)


def _shots(head, tip, radius_mm, head_on=True, moved=None) -> list[PostopShot]:
    """An AP (the screw seen nearly along its axis, under its head) and a lateral."""
    middle = 0.5 * (head + tip) - 4.0 * (tip - head) / np.linalg.norm(tip - head)
    v, u = np.mgrid[0:PIXELS, 0:PIXELS].astype(float)
    anatomy = 2.0 + 1.2 * np.exp(-(((u - 90) / 50) ** 2 + ((v - 100) / 70) ** 2))
    shots = []
    for name, beam, up in (
        ("ap", np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])),
        ("lateral", np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])),
    ):
        P = _camera(beam, up, middle)
        h, t = (head, tip) if (moved is None or name == "ap") else (head + moved, tip + moved)
        L = anatomy + _metal(P, h, t, radius_mm, head_on)
        sat = np.zeros(L.shape, bool)
        shots.append(PostopShot(L, anatomy, P, FOCAL_PX, name, sat))
    return shots


HEAD = np.array([20.0, -30.0, 5.0])
AXIS = np.array([np.sin(np.radians(15.0)), np.cos(np.radians(15.0)), 0.08])
TIP = HEAD + 40.0 * AXIS / np.linalg.norm(AXIS)
ROW = ("L3 left", HEAD + [0.6, -0.4, 0.5], TIP + [-0.5, 0.5, 0.4], 6.0, 40.0)


def test_a_screw_under_its_head_is_refused_never_measured_wrong():
    # Without its head the ray-marched screw is measured (the two methods agree) ...
    (m,) = check_screws(_shots(HEAD, TIP, 3.0, head_on=False), [ROW])
    assert np.linalg.norm(m.head_ct - HEAD) < 0.5 and np.linalg.norm(m.tip_ct - TIP) < 0.5  # mm
    # ... with it, the AP's shank lies under the head, metal the fit does not model: refused,
    # or (were heads ever modelled) measured as well.
    try:
        (m,) = check_screws(_shots(HEAD, TIP, 3.0), [ROW])
    except InputError:
        return
    assert np.linalg.norm(m.head_ct - HEAD) < 0.5 and np.linalg.norm(m.tip_ct - TIP) < 0.5


def test_the_head_region_lies_behind_the_entry_and_holds_the_usual_tulips():
    back, front, radius = head_cylinder(HEAD, TIP)
    w = (TIP - HEAD) / np.linalg.norm(TIP - HEAD)
    assert (HEAD - back) @ w >= 15.0  # the tallest usual tulip, 15 mm
    assert 0.0 < (front - HEAD) @ w <= 3.0  # a little past the entry: the neck
    assert radius >= 6.5  # the widest usual tulip, 13 mm
    # The alignment leaves it out with the shank: 10 mm behind the entry, in the lateral.
    P = _camera(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 0.5 * (HEAD + TIP))
    empty = np.zeros((PIXELS, PIXELS))
    shot = PostopShot(empty, empty, P, FOCAL_PX, "lateral", empty > 0)
    u, v = np.rint(project(P, (HEAD - 10.0 * w)[None])[0]).astype(int)
    assert footprint(shot, [ROW])[v, u]


def _anatomy_shot(beyond: bool) -> tuple[PostopShot, list]:
    """A lateral of a smooth anatomy with edges (vertebrae-like blocks) the DRR holds, seen on a
    ramp (the torso's chord across); ``beyond``: with tissue the CT lacks far from the screw
    (a strong edge across the field's foot, 30 mm below the screw)."""
    P = _camera(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 0.5 * (HEAD + TIP))
    v, u = np.mgrid[0:PIXELS, 0:PIXELS].astype(float)
    blocks = sum(
        0.6 * ((np.abs(u - cu) < 22) & (np.abs(v - cv) < 16))
        for cu in (70, 120)
        for cv in (60, 130)
    )
    drr = 2.0 + ndimage_smooth(blocks)
    line = 0.9 * drr + 0.3 + 0.004 * u + 0.002 * v + 1e-5 * (u - 96) ** 2
    if beyond:
        line = line + 1.0 * ndimage_smooth((v > 174).astype(float))
    shot = PostopShot(line, drr, P, FOCAL_PX, "lateral", np.zeros(line.shape, bool))
    return shot, [ROW]


def ndimage_smooth(image: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    return ndimage.gaussian_filter(image, 1.5)


def test_tissue_beyond_the_ct_far_from_the_screws_does_not_decide():
    shot, rows = _anatomy_shot(beyond=True)
    band = screws_band(shot, rows)
    assert not band[-24:, :].any()  # the tissue lies outside it
    assert anatomy_similarity(replace(shot, region=band), 15) >= TOL.postop_min_similarity
    # The whole field: that tissue's edges, which the DRR cannot show, pull it down.
    assert anatomy_similarity(shot, 15) < anatomy_similarity(replace(shot, region=band), 15)


def test_a_head_wider_than_the_top_hats_square_is_masked():
    shot, _ = _anatomy_shot(beyond=False)
    v, u = np.mgrid[0:PIXELS, 0:PIXELS].astype(float)
    disc = np.hypot(u - 96, v - 96) < 16  # a tulip seen end on, 32 px across
    shot = replace(shot, line_integrals=shot.line_integrals + 1.2 * disc)
    assert _metal_mask(shot, 15)[disc].all()  # the square: 15 px, half the disc


def test_a_smooth_background_the_ct_lacks_is_fitted_beside_the_drr():
    # The torso beyond a lateral's CT: a chord that grows smoothly across the field (curved,
    # 0.5-1.5 in line integral over it); a DRR fitted by scale and offset alone scores 0.71.
    shot, rows = _anatomy_shot(beyond=False)
    v, u = np.mgrid[0:PIXELS, 0:PIXELS].astype(float)
    curved = shot.line_integrals + 1e-4 * ((u - 96) ** 2 + (v - 80) ** 2)
    shot = replace(shot, line_integrals=curved, region=screws_band(shot, rows))
    assert anatomy_similarity(shot, 15) >= TOL.postop_min_similarity
