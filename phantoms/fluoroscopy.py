"""A simulated C-arm session: shots of the phantom's CT with screws in it, written as a C-arm
writes them (``carm-shot/1``), for the post-operative check (the demo's closing shots, its
benchmark and its tests); and a tracked C-arm's shots for 2D/3D registration, with the coarse
start a registration begins from (its benchmark and the study)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from navigation.formats.carm import write_shot
from navigation.imaging.carm import (
    CArm,
    attenuation,
    display_window,
    fluoroscope,
    render_drr,
    shot_at,
)
from navigation.imaging.fluoro_registration import FluoroShot
from phantoms.ct import PhantomCT
from robot.transforms import invert_transform, make_transform, transform_points

PHOTONS = 20000.0  # per pixel unattenuated: a fluoroscope's dose per shot


def take_shots(
    ct: PhantomCT,
    screws: list[tuple[np.ndarray, np.ndarray, float]],
    rng: np.random.Generator,
    folder: Path,
    views: tuple[str, ...] = ("ap", "lateral"),
    T_ref_ct: np.ndarray | None = None,
    jitter_mm: float = 3.0,
    stem: str = "",
) -> list[Path]:
    """Shots (512 px, quantum noise) of the CT with ``screws`` (entry, tip, diameter; ct) in
    it, each about the screws' centre jittered ``jitter_mm`` RMS per axis, written as
    ``folder/<stem><view>.png`` with their JSON: in ct, or in ref (a tracked C-arm) when
    ``T_ref_ct`` (4, 4) is given. Returns the PNGs' paths."""
    mu = attenuation(ct.hu)
    centre = np.mean([p for s in screws for p in s[:2]], axis=0)
    paths = []
    for view in views:
        s = shot_at(CArm(), view, centre + rng.normal(0.0, jitter_mm, 3))
        L = fluoroscope(render_drr(mu, ct.affine, s, screws), PHOTONS, rng)
        P, source, frame = s.P, s.source_ct, "ct"
        if T_ref_ct is not None:
            P = s.P @ invert_transform(T_ref_ct)
            source, frame = transform_points(T_ref_ct, s.source_ct[None])[0], "ref"
        png, _ = write_shot(
            folder / f"{stem}{view}.png",
            L,
            P,
            source,
            view,
            s.carm.sid_mm,
            s.carm.pixel_mm,
            display_window(L),
            frame=frame,
        )
        paths.append(png)
    return paths


def registration_shots(
    ct: PhantomCT,
    targets_ct: np.ndarray,
    rng: np.random.Generator,
    T_ref_ct: np.ndarray,
    pixels: int = 256,
    views: tuple[str, ...] = ("ap", "lateral"),
    jitter_mm: float = 5.0,
) -> list[FluoroShot]:
    """A tracked C-arm's shots (quantum noise) of the patient whose CT is ``ct``, for 2D/3D
    registration: about the targets' centre (ct, (N, 3)) jittered ``jitter_mm`` RMS per axis,
    each ``P`` from ref (the patient's true ``T_ref_ct``, (4, 4))."""
    mu = attenuation(ct.hu)
    T_ct_ref = invert_transform(T_ref_ct)
    centre = np.asarray(targets_ct, float).mean(axis=0)
    shots = []
    for view in views:
        s = shot_at(CArm(pixels=pixels), view, centre + rng.normal(0.0, jitter_mm, 3))
        L = fluoroscope(render_drr(mu, ct.affine, s, pixels=pixels), PHOTONS, rng)
        shots.append(FluoroShot(L, s.P @ T_ct_ref, CArm(pixels=pixels)))
    return shots


def coarse_start(
    T_ref_ct: np.ndarray, rng: np.random.Generator, mm: float = 10.0, deg: float = 5.0
) -> np.ndarray:
    """A registration's start ``mm`` and ``deg`` off the truth (4, 4) in random directions (in
    ct): what a coarse alignment on the table gives a 2D/3D registration to begin from."""
    d, r = rng.normal(size=3), rng.normal(size=3)
    offset = make_transform(
        Rotation.from_rotvec(np.radians(deg) * r / np.linalg.norm(r)).as_matrix(),
        mm * d / np.linalg.norm(d),
    )
    return T_ref_ct @ offset
