"""Issue 22: the C-arm (projection, views), the DRR (line integrals, screws as metal) and
``spine-nav carm`` with its ``carm-shot/1`` files."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from navigation.formats.carm import read_shot
from navigation.formats.plan import save_plan
from navigation.imaging.carm import (
    MU_TITANIUM_PER_MM,
    CArm,
    attenuation,
    cylinder_chords,
    project,
    ray_directions,
    render_drr,
    shot_at,
)
from navigation.screws import Screw, Trajectory
from phantoms.volumes import voxel_affine
from workflow.cli import main

VOXEL = 1.0


def _volume(hu_inside: float = 1000.0, bead: np.ndarray | None = None):
    """A 100 mm cube of air with a 40 mm cube of ``hu_inside`` at its centre (and a dense
    2 mm bead), ct frame centred on 0, LPS voxel axes."""
    n = 101
    lo = np.full(3, -50.0)
    affine = voxel_affine(lo, lo + VOXEL * (n - 1), VOXEL, "lps")
    axes = [lo[k] + VOXEL * np.arange(n) for k in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    hu = np.full((n, n, n), -1000.0, np.float32)
    hu[(np.abs(x) <= 20) & (np.abs(y) <= 20) & (np.abs(z) <= 20)] = hu_inside
    if bead is not None:
        hu[(x - bead[0]) ** 2 + (y - bead[1]) ** 2 + (z - bead[2]) ** 2 <= 4.0] = 3000.0
    return hu, affine


def test_views_put_the_patients_left_right_and_cranial_up():
    iso = np.zeros(3)
    ap = shot_at(CArm(), "ap", iso)
    c = (CArm().pixels - 1) / 2
    left, cranial = project(ap.P, np.array([[30.0, 0, 0], [0, 0, 30.0]]))
    assert left[0] > c + 50 and abs(left[1] - c) < 1e-6  # the patient's left on the right
    assert cranial[1] < c - 50  # cranial up
    assert ap.T_ct_carm[:3, 2] @ [0, 1, 0] == pytest.approx(1.0)  # beam anterior -> posterior
    lat = shot_at(CArm(), "lateral", iso)
    posterior = project(lat.P, np.array([[0.0, 30.0, 0]]))[0]
    assert posterior[0] > c + 50  # posterior on the right, seen from the patient's left
    np.testing.assert_allclose(shot_at(CArm(), "oblique:90", iso).P, lat.P, atol=1e-9)
    # The isocentre projects to the detector's centre; magnification SID/SOD at it.
    np.testing.assert_allclose(project(ap.P, iso[None])[0], [c, c], atol=1e-9)
    one_mm = project(ap.P, np.array([[1.0, 0, 0]]))[0][0] - c
    assert one_mm * CArm().pixel_mm == pytest.approx(1000.0 / 600.0)


def test_cylinder_chords_match_sampling_along_each_ray():
    rng = np.random.default_rng(3)
    a, b, r = np.array([0.0, -10.0, 0.0]), np.array([3.0, 25.0, 2.0]), 3.0
    source = np.array([5.0, 0.0, -400.0])
    dirs = rng.normal([-0.01, 0.02, 1], [0.01, 0.04, 0.0], (120, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    exact = cylinder_chords(source, dirs, a, b, r)
    t = np.linspace(370.0, 430.0, 30001)
    w = (b - a) / np.linalg.norm(b - a)
    pts = source + t[None, :, None] * dirs[:, None, :]
    along = (pts - a) @ w
    radial = np.linalg.norm(pts - a - along[..., None] * w, axis=-1)
    inside = (along >= 0) & (along <= np.linalg.norm(b - a)) & (radial <= r)
    sampled = inside.sum(axis=1) * (t[1] - t[0])
    assert (exact > 0).sum() > 40 and (exact == 0).sum() > 5
    np.testing.assert_allclose(exact, sampled, atol=0.01)


def test_the_drr_integrates_attenuation_and_shows_a_bead_where_it_projects():
    bead = np.array([8.0, 5.0, -6.0])
    hu, affine = _volume(1000.0, bead)
    shot = shot_at(CArm(pixels=256), "ap", np.zeros(3))
    L = render_drr(attenuation(hu), affine, shot)
    c = (256 - 1) / 2
    # The central ray crosses 40 mm of 1000 HU (mu = 2 x water): 40 x 0.04 = 1.6.
    centre = L[int(c), int(c)]
    assert centre == pytest.approx(40.0 * 0.04, rel=0.03)
    # The bead: the brightest spot, where P puts it.
    uv = project(shot.P, bead[None])[0]
    i, j = np.unravel_index(np.argmax(L), L.shape)
    assert abs(j - uv[0]) <= 1.5 and abs(i - uv[1]) <= 1.5
    # A screw adds its chord of titanium in place of the bone it displaced (40 mm of its 60 in
    # the cube's 1000 HU), nothing elsewhere.
    entry, tip = np.array([-10.0, -30.0, 10.0]), np.array([-10.0, 30.0, 10.0])
    with_screw = render_drr(attenuation(hu), affine, shot, [(entry, tip, 6.0)])
    u, v = project(shot.P, ((entry + tip) / 2)[None])[0]
    added = with_screw - L
    expected = 60.0 * MU_TITANIUM_PER_MM - 40.0 * 0.04
    assert added[round(v), round(u)] == pytest.approx(expected, rel=0.05)
    assert added[int(c), int(c)] == 0.0


@pytest.mark.parametrize(
    ("view", "style", "axes"),
    [("ap", "lps", (0, 1, 2)), ("oblique:35", "ras", (0, 1, 2)), ("lateral", "lps", (2, 0, 1))],
)
def test_the_drr_of_a_ball_is_its_chords(view, style, axes):
    """A geometric check that shares no code with the projector: a ball of known attenuation
    seen from any view, whatever the volume's axis order and handedness, integrates to the
    attenuation times each ray's chord through it (closed form), within the voxelised rim's
    partial volume; rays that miss it read zero."""
    n, r, mu_ball = 81, 22.0, 0.03
    lo = np.full(3, -40.0)
    affine = voxel_affine(lo, lo + VOXEL * (n - 1), VOXEL, style)
    ijk = np.indices((n, n, n)).reshape(3, -1).T.astype(float)
    ras = ijk @ affine[:3, :3].T + affine[:3, 3]
    centre = np.array([3.0, -2.0, 4.0])  # ct (LPS)
    inside = np.linalg.norm(ras * [-1, -1, 1] - centre, axis=1) <= r
    mu = np.where(inside, mu_ball, 0.0).astype(np.float32).reshape(n, n, n)
    # The same volume with its voxel axes reordered (the affine's columns with them).
    mu = np.ascontiguousarray(mu.transpose(axes))
    affine = affine.copy()
    affine[:3, :3] = affine[:3, :3][:, list(axes)]
    shot = shot_at(CArm(pixels=96), view, np.array([-6.0, 5.0, 0.0]))
    L = render_drr(mu, affine, shot)
    dirs = ray_directions(shot, 96)
    to_c = centre - shot.source_ct
    miss = np.linalg.norm(to_c - (dirs @ to_c)[:, None] * dirs, axis=1)  # ray to centre, mm
    chord = 2.0 * np.sqrt(np.clip(r**2 - miss**2, 0.0, None))
    core, outside = miss < r - 4.0, miss > r + 1.5
    assert core.sum() > 200 and outside.sum() > 200
    # The voxelised rim: each end of a chord within ~0.6 mm (a 1 mm voxel's staircase).
    np.testing.assert_allclose(L.reshape(-1)[core], mu_ball * chord[core], atol=1.2 * mu_ball)
    assert abs(np.mean(L.reshape(-1)[core] - mu_ball * chord[core])) < 0.2 * mu_ball  # no bias
    assert np.all(L.reshape(-1)[outside] == 0.0)


def _write_ct(folder, hu, affine):
    path = folder / "ct.nii.gz"
    nib.save(nib.Nifti1Image(np.rint(hu).astype(np.int16), affine), str(path))
    return path


def test_carm_command_writes_a_shot_that_reads_back(tmp_path, capsys):
    hu, affine = _volume(700.0)
    ct = _write_ct(tmp_path, hu, affine)
    screw = Trajectory(
        "L3 left", np.array([5.0, -15.0, 5.0]), np.array([5.0, 15.0, 5.0]), Screw(5.0, 30.0)
    )
    plan = tmp_path / "plan.json"
    save_plan([screw], plan)
    out = tmp_path / "shot.png"
    args = ["carm", "--ct", str(ct), "--screws", str(plan), "--view", "lateral", "--pixels", "128"]
    assert main([*args, "--photons", "0", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    L, geometry = read_shot(out)
    assert L.shape == (128, 128) and geometry["frame"] == "ct" and geometry["view"] == "lateral"
    # The screw, seen from the side, shows as metal along its projection: one screw's
    # titanium chord (about its diameter) above the bone 8 px beside it.
    along = np.linspace(screw.entry_ct, screw.tip_ct, 12)[1:-1]
    uv = np.rint(project(geometry["P"], along)).astype(int)
    on, beside = L[uv[:, 1], uv[:, 0]], L[uv[:, 1] + 8, uv[:, 0]]
    assert np.all(on - beside > 0.5 * 5.0 * MU_TITANIUM_PER_MM)
    # Run again: its own previous shot is replaced.
    assert main([*args, "--photons", "0", "--out", str(out)]) == 0


def test_carm_bad_inputs(tmp_path, capsys):
    hu, affine = _volume(700.0)
    ct = _write_ct(tmp_path, hu, affine)
    labels = tmp_path / "labels.nii.gz"
    nib.save(nib.Nifti1Image((hu > 0).astype(np.int16) * 22, affine), str(labels))
    far = Trajectory("L3 left", np.array([500.0, 0, 0]), np.array([530.0, 0, 0]), Screw(5.0, 30.0))
    save_plan([far], tmp_path / "far.json")
    (tmp_path / "notes.png").write_text("a user's file")
    out = str(tmp_path / "s.png")
    cases = [
        (["--ct", str(labels), "--view", "ap", "--out", out], "a label map?"),
        (["--ct", str(ct), "--view", "sideways", "--out", out], "--view"),
        (["--ct", str(ct), "--view", "oblique:120", "--out", out], "-90..90"),
        (
            ["--ct", str(ct), "--view", "ap", "--screws", str(tmp_path / "far.json"), "--out", out],
            "another CT",
        ),
        (["--ct", str(ct), "--view", "ap", "--out", str(tmp_path / "notes.png")], "something else"),
        (
            ["--ct", str(ct), "--view", "ap", "--isocentre", "0,0,900", "--out", out],
            "inside the CT",
        ),
    ]
    for extra, message in cases:
        assert main(["carm", *extra]) == 2, extra
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert not (tmp_path / "s.png").exists() and not (tmp_path / "s.json").exists()
    assert (tmp_path / "notes.png").read_text() == "a user's file"


def test_a_shot_whose_pose_is_two_poses_is_refused(tmp_path):
    hu, affine = _volume(700.0)
    ct = _write_ct(tmp_path, hu, affine)
    out = tmp_path / "shot.png"
    assert main(["carm", "--ct", str(ct), "--view", "ap", "--pixels", "64", "--out", str(out)]) == 0
    meta = json.loads((tmp_path / "shot.json").read_text())
    meta["source_mm"][2] += 30.0  # a source moved without its projection
    (tmp_path / "shot.json").write_text(json.dumps(meta))
    from common.errors import InputError

    with pytest.raises(InputError, match="one C-arm pose"):
        read_shot(out)


def test_a_png_is_read_only_with_its_own_json(tmp_path, capsys):
    """The PNG a user names is the image read: a JSON beside it that describes another PNG (a
    copied or renamed pair) is refused, naming both, where it measured the other image; the
    pair as written reads, by its PNG or by its JSON."""
    import shutil

    from common.errors import InputError

    hu, affine = _volume(700.0)
    ct = _write_ct(tmp_path, hu, affine)
    out = tmp_path / "ap.png"
    assert main(["carm", "--ct", str(ct), "--view", "ap", "--pixels", "64", "--out", str(out)]) == 0
    line, _ = read_shot(out)
    assert np.array_equal(read_shot(tmp_path / "ap.json")[0], line)
    shutil.copy(tmp_path / "ap.json", tmp_path / "bogus.json")  # says "image": "ap.png"
    (tmp_path / "bogus.png").write_bytes(np.random.default_rng(0).bytes(500))
    with pytest.raises(InputError, match=r"bogus\.json: image: expected the PNG given \(bogus"):
        read_shot(tmp_path / "bogus.png")
    shutil.copy(out, tmp_path / "shot2.png")
    shutil.copy(tmp_path / "ap.json", tmp_path / "shot2.json")
    with pytest.raises(InputError, match=r"'ap\.png': another image's"):
        read_shot(tmp_path / "shot2.png")
