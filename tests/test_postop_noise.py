"""The post-operative check on noisy shots (issue 35, s8): a shot's quantum noise, estimated
from the shot itself, neither masks its anatomy as metal (which pulled the alignment 1.2 mm)
nor counts as a fit's misfit (which refused screws measured within 0.4 mm); a fit that does
not explain its metal is still refused. Synthetic arrays only: no DRR, milliseconds."""

from __future__ import annotations

import numpy as np

from navigation.imaging.carm import cylinder_chords
from navigation.imaging.postop import _refine
from navigation.imaging.postop_shots import PostopShot, _metal_mask, photons_of
from navigation.tolerances import TOL

PHOTONS = 20000.0  # phantoms.fluoroscopy's dose: SD 0.045 at L = 3.7, 0.11 behind metal


def _noisy(L: np.ndarray, rng: np.random.Generator, photons: float = PHOTONS) -> np.ndarray:
    """Line integrals ``L`` as a fluoroscope counts them (Poisson, ``photons`` unattenuated)."""
    counts = rng.poisson(photons * np.exp(-L))
    return -np.log(np.maximum(counts, 1) / photons)


def _torso_shot(
    rng: np.random.Generator, photons: float = PHOTONS, metal: float = 1.2
) -> tuple[PostopShot, np.ndarray]:
    """A 200 px shot of smooth anatomy (L 3-4.5, a torso's) with one screw's bar of ``metal``
    (line integral, 14 px wide), the DRR without it; and the bar's pixels."""
    v, u = np.mgrid[0:200, 0:200].astype(float)
    anatomy = 3.0 + 1.5 * np.exp(-(((u - 100) / 60) ** 2 + ((v - 90) / 80) ** 2))
    bar = (np.abs(u - 100) < 7) & (np.abs(v - 100) < 40)
    L = _noisy(anatomy + metal * bar, rng, photons)
    sat = np.zeros(L.shape, bool)
    photons = photons_of(L, anatomy > 0.05)
    return PostopShot(L, anatomy, np.eye(3, 4), 1000.0, "ap", sat, photons=photons), bar


def test_the_shots_noise_is_estimated_from_the_shot():
    rng = np.random.default_rng(35)
    shot, _ = _torso_shot(rng)
    assert abs(shot.photons / PHOTONS - 1.0) < 0.1  # within 10 %: a median of 40,000 pixels
    quiet = _noisy(np.full((100, 100), 3.5), rng, photons=2e6)
    assert photons_of(quiet, np.ones(quiet.shape, bool)) > 1e6


def test_noise_is_not_taken_for_metal():
    # Before s8 the mask took every pixel whose top-hat passed 0.1: through a torso, most of
    # the field (the alignment then compared noise holes, 3.5 px off).
    # At a tenth of the dose (SD 0.17 at L = 4) a 5 x 5 median alone leaves noise over 0.1:
    # the mask's floor follows the shot's own noise.
    far = ~np.pad(np.ones((96, 30), bool), ((52, 52), (85, 85)))  # 8+ px from the bar
    for photons, metal in ((PHOTONS, 1.2), (PHOTONS / 10, 2.5)):
        shot, bar = _torso_shot(np.random.default_rng(36), photons, metal)
        mask = _metal_mask(shot, 31)
        assert mask[bar].mean() > 0.99, photons
        assert mask[far].mean() < 0.01, photons


def _two_views(head, tip, radius, c, rng, noise_sd, moved=None):
    """A screw's metal in an AP and a lateral (rays through a 0.5 mm grid about it), with
    noise; ``moved``: the lateral's screw moved so (mm) (a shot of another time)."""
    data = []
    for k, source in enumerate((np.array([0.0, -600.0, 20.0]), np.array([-600.0, 0.0, 20.0]))):
        s, t = np.meshgrid(np.arange(-8.0, 8.0, 0.5), np.arange(-6.0, 46.0, 0.5))
        plane = np.zeros((s.size, 3))
        plane[:, 0 if k == 0 else 1], plane[:, 2] = s.ravel(), t.ravel()
        dirs = plane - source
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        h, e = (head, tip) if (moved is None or k == 0) else (head + moved, tip + moved)
        clean = c * cylinder_chords(source, dirs, h, e, radius)
        var = np.full(len(dirs), noise_sd**2)
        data.append((source, dirs, clean + rng.normal(0.0, noise_sd, len(dirs)), var))
    return data


def test_a_fit_the_noise_explains_is_accepted_and_one_it_does_not_refused():
    rng = np.random.default_rng(37)
    head, tip = np.array([0.3, -0.2, 0.0]), np.array([1.0, 0.5, 40.0])
    start = [np.r_[head + [0.8, -0.6, 0.5], tip + [-0.5, 0.7, 0.0]]]
    c = 0.104  # titanium less the bone it displaced, 1/mm
    # Noise 0.15 (a torso's, behind metal): the residuals' RMS is half the metal's, the misfit
    # beyond the noise near 0; measured to 0.2 mm.
    noisy = _two_views(head, tip, 3.0, c, rng, 0.15)
    (x,), misfit = _refine(noisy, start, [6.0], [40.0])
    assert misfit <= TOL.postop_max_misfit
    assert np.linalg.norm(x[:3] - head) < 0.3 and np.linalg.norm(x[3:] - tip) < 0.3
    # The same screw 8 mm further along its axis in the lateral (a shot of another time; the
    # AP sees that axis too): refused, noise or not.
    for sd in (0.01, 0.15):
        other = _two_views(head, tip, 3.0, c, rng, sd, moved=np.array([0.0, 0.0, 8.0]))
        _, misfit = _refine(other, start, [6.0], [40.0])
        assert misfit > TOL.postop_max_misfit, sd
