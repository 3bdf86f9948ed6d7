"""A simulated C-arm session: shots of the phantom's CT with screws in it, written as a C-arm
writes them (``carm-shot/1``), for the post-operative check (the demo's closing shots, its
benchmark and its tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navigation.carm import CArm, attenuation, display_window, fluoroscope, render_drr, shot_at
from navigation.formats.carm import write_shot
from phantoms.ct import PhantomCT
from robot.transforms import invert_transform, transform_points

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
