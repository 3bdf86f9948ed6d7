"""Issue 22: the phantom's CT and label map (``spine-nav phantom --ct``), read by every CT path
of the product as a patient's would be."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from navigation.formats.mesh import load_mesh
from navigation.formats.plan import load_plan
from navigation.planning.margins import screw_margins
from navigation.planning.raycast import raycasting_scene, signed_distance
from workflow.cli import main


@pytest.fixture
def scanned(scanned_phantom):
    return scanned_phantom


def _volume(path):
    img = nib.load(str(path))
    return np.asarray(img.dataobj), img.affine


def _lps_of_voxels(affine, shape, step=1):
    axes = [np.arange(0, n, step) for n in shape]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return (ijk @ affine[:3, :3].T + affine[:3, 3]) * np.array([-1.0, -1.0, 1.0])


def test_the_ct_has_the_materials_hu_where_the_truth_puts_them(scanned):
    hu, affine = _volume(scanned / "ct.nii.gz")
    labels, affine_l = _volume(scanned / "labels.nii.gz")
    assert hu.dtype == np.int16 and labels.dtype == np.int16 and hu.shape == labels.shape
    np.testing.assert_allclose(affine, affine_l)
    voxel = float(abs(affine[0, 0]))
    assert voxel == pytest.approx(0.8) and affine[0, 0] < 0 and affine[1, 1] < 0  # L, P, S axes
    assert set(np.unique(labels)) == {0, 22, 23}  # VerSe: L3 22, L4 23
    # Every other voxel along each axis (an eighth: ~80k signed distances near L3, not 640k).
    lps = _lps_of_voxels(affine, hu.shape, step=2)
    values = hu[::2, ::2, ::2].reshape(-1).astype(float)
    outer, inner = load_mesh(scanned / "L3_outer.stl"), load_mesh(scanned / "L3_inner.stl")
    near = np.all((lps > outer.bounds[0] - 3) & (lps < outer.bounds[1] + 3), axis=1)
    d_out = signed_distance(raycasting_scene(outer), lps[near])
    d_in = signed_distance(raycasting_scene(inner), lps[near])
    v = values[near]
    cancellous = v[d_in < -1.5]
    cortical = v[(d_out < -0.8) & (d_in > 0.8)]
    assert 250 < np.median(cancellous) < 350  # 300 HU
    assert np.median(cortical) > 900  # 1300 HU, thin shell blurred by the PSF
    # The label map: L3's voxels are those whose centre is inside its outer surface (where
    # the phantom's facets touch L4's, a few voxels are L4's).
    lab = labels[::2, ::2, ::2].reshape(-1)[near]
    assert np.all(d_out[lab == 22] < 0.5)
    deep = d_out < -0.5
    assert np.all(np.isin(lab[deep], (22, 23))) and np.mean(lab[deep] == 22) > 0.99
    truth = json.loads((scanned / "truth.json").read_text())
    ras_to_ijk = np.linalg.inv(affine)
    for f in truth["fiducials"]:  # ceramic beads, 2500 HU: the voxel nearest each centre
        ras = np.array(f["center_mm"]) * np.array([-1.0, -1.0, 1.0])
        ijk = np.rint(ras_to_ijk[:3, :3] @ ras + ras_to_ijk[:3, 3]).astype(int)
        assert hu[tuple(ijk)] > 1500
    assert np.median(hu[0]) < -900  # air at the volume's edge


def test_the_ct_noise_is_a_scanners(scanned):
    hu, affine = _volume(scanned / "ct.nii.gz")
    lps = _lps_of_voxels(affine, hu.shape)
    bone = load_mesh(scanned / "L3_outer.stl")
    # Gel beside the vertebra, away from every edge.
    box = (np.abs(lps[:, 0]) < 5) & (lps[:, 1] > bone.bounds[1][1] + 3)
    box &= (lps[:, 1] < bone.bounds[1][1] + 7) & (np.abs(lps[:, 2] - bone.centroid[2]) < 5)
    gel = hu.reshape(-1)[box].astype(float)
    assert len(gel) > 200
    assert abs(np.mean(gel) - 40.0) < 5.0 and 15.0 < np.std(gel) < 25.0


def test_the_ct_is_a_function_of_the_meshes_and_the_seed(scanned):
    """The CT the command wrote is the scanner's on the written meshes with the seed's noise
    stream (the phantom's own seed, apart from its anatomy): the same bytes again."""
    from phantoms.ct import Scanner, phantom_ct

    hu, affine = _volume(scanned / "ct.nii.gz")
    truth = json.loads((scanned / "truth.json").read_text())
    levels = [
        (n, load_mesh(scanned / f"{n}_outer.stl"), load_mesh(scanned / f"{n}_inner.stl"))
        for n in ("L3", "L4")
    ]
    beads = {f["name"]: np.array(f["center_mm"]) for f in truth["fiducials"]}
    plate = truth["base_plate"]["top_y_mm"]
    again = phantom_ct(levels, beads, plate, np.random.default_rng([2, 22]), Scanner())
    # The same CT but where the meshes read back from STL differ from those in memory (a
    # handful of surface voxels, by a few HU).
    differ = again.hu != hu
    assert np.mean(differ) < 1e-4 and np.abs(again.hu.astype(int) - hu)[differ].max() < 50
    assert np.allclose(again.affine, affine)
    other = phantom_ct(levels, beads, plate, np.random.default_rng([3, 22]), Scanner())
    assert not np.array_equal(other.hu, hu)


@pytest.mark.slow
def test_plan_on_the_phantoms_label_map_and_ct_agrees_with_the_truth(scanned, tmp_path, capsys):
    out = tmp_path / "plan.json"
    args = ["plan", "--seg", str(scanned / "labels.nii.gz"), "--ct", str(scanned / "ct.nii.gz")]
    assert main([*args, "--levels", "all", "--auto", "--out", str(out)]) == 0
    plan = load_plan(out)
    assert {t.name for t in plan} == {"L3 left", "L3 right", "L4 left", "L4 right"}
    for t in plan:
        level = t.name.split()[0]
        # The grade on the phantom's true cortex, not on the label map's surface.
        true = raycasting_scene(load_mesh(scanned / f"{level}_outer.stl"))
        m = screw_margins(true, t.entry_ct, t.direction, t.screw.length_mm, t.screw.diameter_mm)
        assert m.grade == "A" and m.margin_mm > 0.5, (t.name, m)
        assert t.info["margins"]["grade"] == "A"
        # The CT's wall HU along the screw: bone (cancellous with cortex nearby), not gel.
        assert 200 < t.info["wall_hu_mean"] < 1300, t.info["wall_hu_mean"]


def test_ct_options_bad_inputs(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["phantom", "--out", str(out), "--ct-voxel-mm", "0.6"]) == 2
    assert "--ct" in capsys.readouterr().err
    assert main(["phantom", "--out", str(out), "--ct", "--ct-voxel-mm", "2"]) == 2
    assert "expected a finite number in [0.5, 1] mm" in capsys.readouterr().err
    assert not out.exists()
