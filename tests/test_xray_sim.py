"""The validation projector (issue 35): exact chords, materials, beam hardening, scatter, the
threaded screw, the C-arm's geometry against the product's convention, its independence."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from phantoms.patient_world import (
    ScrewShape,
    Torso,
    World,
    elliptic_cylinder,
    patient_ct,
    shank_volume,
    thread_radius,
    threaded_screw,
)
from phantoms.xray_materials import Spectrum, hounsfield, mu_per_mm
from phantoms.xray_sim import (
    MATERIALS,
    Detector,
    Exposure,
    _pair_hits,
    detector_rays,
    material_paths,
    mesh_intervals,
    simulate_shot,
    tracked_pose_error,
    transmission,
)
from robot.transforms import make_transform


def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(hi - lo)
    m.apply_translation((lo + hi) / 2)
    return m


def _slab_world(screw: trimesh.Trimesh | None = None) -> World:
    """Nested boxes: skin, fat, muscle shells; a 'vertebra' (outer, inner) in the muscle."""
    shells = tuple(_box([-60 + d, -40 + d, -60 + d], [60 - d, 40 - d, 60 - d]) for d in (0, 2, 10))
    vertebra = ("L3", _box([-15, -15, -15], [15, 15, 15]), _box([-12, -12, -12], [12, 12, 12]))
    return World(shells, (vertebra,), None, (screw,) if screw is not None else ())


def _carm_looking_down_y(sod: float = 600.0) -> np.ndarray:
    """T_ct_carm: the source at y = -sod, the beam along +y, u along x, v along -z."""
    R = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    return make_transform(R, np.array([0.0, -sod, 0.0]))


def test_a_slabs_chord_is_its_thickness_over_the_cosine():
    slab = _box([-200, -5, -200], [200, 5, 200])  # 10 mm thick across y
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(500, 3)) * [0.15, 0.0, 0.15] + [0.0, 1.0, 0.0]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    (iv,) = mesh_intervals([slab], np.array([0.0, -300.0, 0.0]), dirs)
    L = iv.lengths(len(dirs))
    np.testing.assert_allclose(L, 10.0 / dirs[:, 1], atol=1e-3)  # mm
    assert not len(iv.odd)


def test_a_spheres_chord_matches_the_analytic_within_its_facets():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=10.0)
    b = np.linspace(0.0, 8.0, 9)  # impact parameters (mm)
    dirs = np.tile([0.0, 1.0, 0.0], (len(b), 1))
    sources = [np.array([x, -100.0, 0.3]) for x in b]
    L = [
        mesh_intervals([sphere], s, d[None])[0].lengths(1)[0]
        for s, d in zip(sources, dirs, strict=True)
    ]
    analytic = 2.0 * np.sqrt(100.0 - b**2 - 0.09)
    np.testing.assert_allclose(L, analytic, atol=0.05)  # mm: the facets' sag at r = 10 mm


def test_pairing_counts_a_shared_edges_double_hit_once_and_flags_a_graze():
    # Ray 0: entry, a hit repeated on an edge, then exit: three crossings, which cannot pair
    # (flagged, not guessed). Ray 1: one lone hit (a graze).
    ray = np.array([0, 0, 0, 0, 1])
    geom = np.zeros(5, np.int64)
    t = np.array([1.0, 2.0, 2.0 + 1e-6, 3.0, 5.0])
    (iv,) = _pair_hits(ray, geom, t, 1)
    assert list(iv.odd) == [0, 1]
    ray2, t2 = np.array([0, 0, 0]), np.array([1.0, 1.0 + 1e-6, 4.0])
    (iv2,) = _pair_hits(ray2, np.zeros(3, np.int64), t2, 1)  # the entry on an edge: counted once
    assert not len(iv2.odd) and iv2.lengths(1)[0] == pytest.approx(3.0)
    ray3, t3 = np.array([0, 0, 0, 0]), np.array([4.0, 1.0, 3.0, 2.0])  # unsorted input
    (iv3,) = _pair_hits(ray3, np.zeros(4, np.int64), t3, 1)
    assert iv3.lengths(1)[0] == pytest.approx(2.0)  # (2 - 1) + (4 - 3)


def test_materials_add_up_to_the_body_and_a_screw_displaces_the_bone():
    screw = elliptic_cylinder(3.0, 3.0, 16.0, np.zeros(3), 64)  # along z, inside the inner box
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(400, 3)) * 0.02 + [0.0, 1.0, 0.0]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    source = np.array([0.0, -500.0, 0.0])
    for world in (_slab_world(), _slab_world(screw)):
        L, _ = material_paths(world, source, dirs)
        total = mesh_intervals([world.shells[0]], source, dirs)[0].lengths(len(dirs))
        np.testing.assert_allclose(sum(L[m] for m in MATERIALS), total, atol=1e-3)
    bare, _ = material_paths(_slab_world(), source, dirs)
    L, _ = material_paths(_slab_world(screw), source, dirs)
    metal = mesh_intervals([screw], source, dirs)[0].lengths(len(dirs))
    assert metal.max() > 5.0
    np.testing.assert_allclose(L["titanium"], metal, atol=1e-6)
    np.testing.assert_allclose(bare["cancellous"] - L["cancellous"], metal, atol=1e-3)
    np.testing.assert_allclose(L["cortical"], bare["cortical"], atol=1e-3)  # all in cancellous


def test_beam_hardening_makes_the_effective_mu_fall_with_thickness():
    spec = Spectrum()
    thick = np.array([1.0, 20.0, 50.0, 100.0, 200.0, 300.0])  # mm of muscle
    paths = {m: (thick if m == "muscle" else np.zeros_like(thick)) for m in MATERIALS}
    mu_eff = -np.log(transmission(paths, spec)) / thick
    assert np.all(np.diff(mu_eff) < 0)
    mean_mu = spec.weights() @ mu_per_mm("muscle", spec.energies())
    assert mu_eff[0] == pytest.approx(mean_mu, rel=0.01)  # thin: the spectrum's mean
    assert mu_eff[-1] < 0.92 * mean_mu  # 300 mm: hardened by over 8 %
    # Titanium hardens the beam far more per mm than tissue.
    ti = {m: (np.array([1.0, 6.0]) if m == "titanium" else np.zeros(2)) for m in MATERIALS}
    mu_ti = -np.log(transmission(ti, spec)) / np.array([1.0, 6.0])
    assert mu_ti[1] < 0.8 * mu_ti[0]


def test_the_tables_give_tissue_its_ct_numbers():
    assert hounsfield("water") == pytest.approx(0.0, abs=1e-9)
    assert 30.0 < hounsfield("muscle") < 70.0  # HU
    assert -130.0 < hounsfield("adipose") < -70.0
    assert 1100.0 < hounsfield("cortical") < 1900.0
    assert 150.0 < hounsfield("cancellous") < 450.0
    assert 40.0 < Spectrum().mean_kev() < 70.0  # keV: a 90 kVp filtered beam


def test_scatter_makes_the_stated_fraction_of_the_signal_and_is_smooth():
    det = Detector(pixels=64, detector_mm=120.0, rays_per_side=1)
    for f in (0.2, 0.4):
        shot = simulate_shot(
            _slab_world(),
            _carm_looking_down_y(),
            np.random.default_rng(2),
            det,
            Exposure(scatter_fraction=f),
        )
        share = shot.scatter.sum() / (shot.primary + shot.scatter).sum()
        assert share == pytest.approx(f, abs=1e-9)
        step = np.abs(np.diff(shot.scatter, axis=1)).max() / shot.scatter.mean()
        assert step < 0.05  # at most 5 % of its level from one pixel to the next
        assert np.isfinite(shot.line_integrals).all()


def test_quantum_noise_falls_with_the_dose():
    det = Detector(pixels=48, detector_mm=60.0, rays_per_side=1, blur_mm=0.0)
    sds = []
    for q in (1e3, 1e5):
        shot = simulate_shot(
            _slab_world(),
            _carm_looking_down_y(),
            np.random.default_rng(3),
            det,
            Exposure(quanta_per_mm2=q),
        )
        clean = -np.log(shot.primary + shot.scatter)
        sds.append(float(np.std(shot.line_integrals - clean)))
    assert sds[0] / sds[1] == pytest.approx(10.0, rel=0.2)  # Poisson: 1 / sqrt(dose)


def test_a_beads_shadow_lies_where_the_products_projection_puts_it():
    from navigation.imaging.carm import CArm, project, projection

    carm = CArm(pixels=128)
    det = Detector(pixels=128, sid_mm=carm.sid_mm, detector_mm=carm.detector_mm, rays_per_side=1)
    T = _carm_looking_down_y() @ make_transform(np.eye(3), [4.0, -3.0, 0.0])
    bead_ct = np.array([17.3, 5.0, -11.2])
    bead = trimesh.creation.icosphere(subdivisions=4, radius=2.0)
    bead.apply_translation(bead_ct)
    source, dirs = detector_rays(T, det)
    chord = mesh_intervals([bead], source, dirs.reshape(-1, 3))[0].lengths(dirs[..., 0].size)
    image = chord.reshape(128, 128)
    rows, cols = np.indices(image.shape)
    centroid = np.array([(image * cols).sum(), (image * rows).sum()]) / image.sum()
    expected = project(projection(carm, T), bead_ct[None])[0]
    np.testing.assert_allclose(centroid, expected, atol=0.05)  # pixels


def test_the_threaded_screws_volume_is_the_analytic_one():
    shape = ScrewShape(head=False, taper_mm=0.0, sections=128, rings_per_pitch=32)
    d, length = 6.5, 44.0
    mesh = threaded_screw(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0 + length, 3.0]), d, shape)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(
        shank_volume(length, d / 2, shape.thread_depth_mm), rel=0.005
    )
    radii = np.hypot(mesh.vertices[:, 0] - 1.0, mesh.vertices[:, 2] - 3.0)
    assert radii.max() == pytest.approx(d / 2, abs=1e-6)
    assert np.percentile(radii[radii > 0.1], 1) < d / 2 - 0.8  # the thread's roots
    full = threaded_screw(np.zeros(3), np.array([0.0, 0.0, length]), d)
    assert full.is_watertight and full.volume > mesh.volume + 1000.0  # the head: ~1.5 cm^3


def test_the_thread_is_a_helix():
    z = np.linspace(0.0, 11.0, 89)  # every 1/22 of a pitch: the roots and crests
    r0 = thread_radius(z, 0.0, 3.25, 0.9, 2.75)
    r1 = thread_radius(z + 2.75 / 4, np.pi / 2, 3.25, 0.9, 2.75)  # a quarter turn on
    np.testing.assert_allclose(r0, r1, atol=1e-12)
    assert r0.min() == pytest.approx(2.35) and r0.max() == pytest.approx(3.25)


def test_the_tracking_error_turns_about_the_marker():
    marker = np.array([0.0, 0.0, 1000.0])
    T = tracked_pose_error(np.random.default_rng(4), 0.0, 0.5, marker)
    np.testing.assert_allclose(T[:3, :3] @ marker + T[:3, 3], marker, atol=1e-9)
    shifts = np.array(
        [
            tracked_pose_error(np.random.default_rng([5, k]), 0.2, 0.0, marker)[:3, 3]
            for k in range(400)
        ]
    )
    assert np.sqrt(np.mean(shifts**2)) == pytest.approx(0.2, rel=0.1)  # mm per axis, RMS


def test_the_patients_ct_holds_its_materials():
    torso = Torso(half_width=60.0, half_depth=40.0, centre_y=0.0, length=200.0)
    vertebra = ("L3", _box([-10, -10, -10], [10, 10, 10]), _box([-7, -7, -7], [7, 7, 7]))
    from phantoms.patient_world import patient_world

    world = patient_world([vertebra], torso)
    ct = patient_ct(
        world,
        torso,
        np.array([-30.0, -50.0, -15.0]),
        np.array([30.0, 50.0, 15.0]),
        np.random.default_rng(6),
    )

    def hu_at(p):
        ijk = np.linalg.solve(ct.affine, np.r_[np.asarray(p) * [-1, -1, 1], 1.0])[:3]
        i, j, k = np.rint(ijk).astype(int)
        return ct.hu[i - 1 : i + 2, j - 1 : j + 2, k - 1 : k + 2].mean()

    assert hu_at([0, 0, 0]) == pytest.approx(hounsfield("cancellous"), abs=30.0)
    assert hu_at([0, 8.5, 0]) > 900.0  # the cortex (a 3 mm shell)
    assert hu_at([20, 0, 0]) == pytest.approx(hounsfield("muscle"), abs=30.0)
    assert hu_at([0, 31, 0]) == pytest.approx(hounsfield("adipose"), abs=30.0)
    assert hu_at([0, 47, 0]) == pytest.approx(-1000.0, abs=30.0)  # air behind the back
    assert ct.labels.max() == 22  # VerSe L3


def test_the_projector_shares_no_code_with_the_products():
    code = "import sys, phantoms.xray_sim; print('navigation.imaging.carm' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
