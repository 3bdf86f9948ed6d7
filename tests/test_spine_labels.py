"""A whole spine from one label map: the levels' review (navigation.planning.spine_labels) and
``plan --seg MAP --levels ...`` (workflow.plan_spine)."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from anatomy_helpers import human, write_label_map
from common.errors import InputError
from navigation.planning.labelmap import LABEL_SCHEMES
from navigation.planning.spine_labels import LevelLabel, review_levels
from workflow.cli import main

TS = LABEL_SCHEMES["totalsegmentator"]
SPACING_MM = 32.0  # a human lumbar level's height


def _level(name: str, k: float, volume: float = 60000.0, height: float = 28.0, second=None):
    """A level's label as measure_levels reports it: its centroid ``k`` spacings below the
    first, its height along the spine (a column of points), its pieces."""
    c = np.array([0.0, 10.0, -SPACING_MM * k])
    points = c + np.column_stack([np.zeros(50), np.zeros(50), np.linspace(-0.5, 0.5, 50)]) * (
        height / 0.9
    )
    voxels = int(volume / 0.512)
    pieces = ((voxels, c),) if second is None else ((voxels // 2, c), (voxels // 2, c + second))
    return LevelLabel(name, TS.get(name, 0), voxels, volume, c, points, pieces)


def test_a_plausible_spine_is_planned_whole():
    levels = [_level(n, k) for k, n in enumerate(["T12", "L1", "L2", "L3", "L4"])]
    review = review_levels(levels, "seg.nii.gz")
    assert review.planned == ["T12", "L1", "L2", "L3", "L4"]
    assert not review.refused and not review.notes


def test_levels_out_of_order_or_doubled_refuse_the_map():
    swapped = [_level("L1", 0), _level("L2", 2), _level("L3", 1), _level("L4", 3)]
    with pytest.raises(InputError, match="L3 lies above L2"):
        review_levels(swapped, "seg.nii.gz")
    doubled = [
        _level("L1", 0),
        _level("L2", 1, second=np.array([0.0, 0.0, -2 * SPACING_MM])),
        _level("L3", 2),
    ]
    with pytest.raises(InputError, match=r"L2 .* is on two vertebrae"):
        review_levels(doubled, "seg.nii.gz")
    # A small second piece (segmentation noise) is not a second vertebra.
    noisy = [_level("L1", 0), _level("L2", 1), _level("L3", 2)]
    x = noisy[1]
    noisy[1] = LevelLabel(
        x.name, x.label, x.voxels, x.volume_mm3, x.centroid_lps, x.points_lps,
        ((x.voxels, x.centroid_lps), (x.voxels // 20, x.centroid_lps + [0, 0, -60.0])),
    )  # fmt: skip
    assert review_levels(noisy, "seg.nii.gz").planned == ["L1", "L2", "L3"]


def test_small_merged_and_missing_levels_are_refused_or_noted():
    small = [_level("L1", 0), _level("L2", 1, volume=9000.0), _level("L3", 2)]
    review = review_levels(small, "seg.nii.gz")
    assert review.planned == ["L1", "L3"]
    assert "much smaller than its neighbours (volume x0.15)" in review.refused["L2"]
    assert any(n.startswith("L2 refused") for n in review.notes)
    merged = [_level("L1", 0), _level("L2", 1.5, volume=118000.0, height=60.0), _level("L4", 3)]
    review = review_levels(merged, "seg.nii.gz")
    assert "two vertebrae in one label" in review.refused["L2"]
    # L3 absent and two spacings between L2 and L4: the scan has them, L3 is unlabelled.
    gap = [_level("L1", 0), _level("L2", 1), _level("L4", 3), _level("L5", 4)]
    review = review_levels(gap, "seg.nii.gz")
    assert review.planned == ["L1", "L2", "L4", "L5"]
    assert review.notes == [
        "L3 not in the label map (between L2 and L4, 2.0 level spacings apart): not planned"
    ]
    # L3 absent but L2 and L4 are neighbours: the numbering skips a level; neither is trusted.
    skip = [_level("L1", 0), _level("L2", 1), _level("L4", 2), _level("L5", 3)]
    review = review_levels(skip, "seg.nii.gz")
    assert review.planned == ["L1", "L5"]
    assert "the numbering skips L3" in review.refused["L2"] == review.refused["L4"]


@pytest.fixture(scope="module")
def spine_map(tmp_path_factory):
    """The four shared human vertebrae as one label map in TotalSegmentator's numbering (as
    they lie in the mean spine), with a matching CT."""
    folder = tmp_path_factory.mktemp("spine")
    meshes = [(human(lvl), TS[lvl]) for lvl in ("L2", "L3", "L4", "L5")]
    seg, ct = folder / "seg.nii.gz", folder / "ct.nii.gz"
    write_label_map(meshes, seg, voxel=0.8, ct_path=ct)
    return seg, ct


@pytest.mark.slow  # four levels planned end to end with --ct and --figures (~17 CPU-s)
def test_plan_a_whole_spine_from_one_label_map(spine_map, tmp_path, capsys):
    seg, ct = spine_map
    out, figs = tmp_path / "plan.json", tmp_path / "figs"
    args = ["plan", "--seg", str(seg), "--label-scheme", "totalsegmentator", "--levels", "all"]
    args += ["--auto", "--ct", str(ct), "--out", str(out), "--figures", str(figs)]
    assert main(args) == 0, capsys.readouterr().err
    plan = json.loads(out.read_text())
    names = [t["name"] for t in plan["trajectories"]]
    assert names == [
        f"{lvl} {side}" for lvl in ("L2", "L3", "L4", "L5") for side in ("left", "right")
    ]
    for t in plan["trajectories"]:
        assert t["info"]["margins"]["grade"] == "A" and t["info"]["margins"]["margin_mm"] >= 1.0
        assert t["info"]["wall_hu_mean"] > 300.0  # in bone (700 HU)
        assert t["info"]["sizing"]["region"] == "lumbar"
        assert 6.0 <= t["screw"]["diameter_mm"] <= 8.5
    assert plan["notes"] == [] and plan["refused"] == {}
    assert (figs / "spine_overview.png").stat().st_size > 10000
    assert (figs / "L5_right_axial.png").exists()
    assert "planned 8 screws on 4 levels (L2, L3, L4, L5)" in capsys.readouterr().out


def test_a_cut_level_is_refused_and_the_rest_planned(spine_map, tmp_path, capsys):
    seg, _ = spine_map
    img = nib.load(str(seg))
    data = np.asarray(img.dataobj).copy()
    k = np.argwhere(data == TS["L2"])
    data[tuple(k[k[:, 2] < np.percentile(k[:, 2], 80)].T)] = 0  # L2 cut by the scan's edge
    cut = tmp_path / "cut.nii.gz"
    nib.save(nib.Nifti1Image(data, img.affine, img.header), str(cut))
    out = tmp_path / "plan.json"
    args = ["plan", "--seg", str(cut), "--label-scheme", "totalsegmentator", "--levels", "L2-L3"]
    assert main([*args, "--auto", "--out", str(out)]) == 0, capsys.readouterr().err
    plan = json.loads(out.read_text())
    assert [t["name"] for t in plan["trajectories"]] == ["L3 left", "L3 right"]
    assert "much smaller than its neighbours" in plan["refused"]["L2"]
    assert "note: L2 refused" in capsys.readouterr().out


def test_label_map_level_bad_inputs(spine_map, tmp_path, capsys):
    seg, _ = spine_map
    img = nib.load(str(seg))
    data = np.asarray(img.dataobj)
    swapped = np.where(data == TS["L3"], TS["L4"], np.where(data == TS["L4"], TS["L3"], data))
    bad = tmp_path / "swapped.nii.gz"
    nib.save(nib.Nifti1Image(swapped.astype(np.int16), img.affine, img.header), str(bad))
    out = tmp_path / "plan.json"
    base = ["plan", "--auto", "--out", str(out), "--label-scheme", "totalsegmentator"]
    cases = [
        (["--seg", str(bad), "--levels", "all"], "L4 lies above L3"),
        (["--seg", str(seg), "--levels", "L6"], "L6 is not one"),
        (["--seg", str(seg), "--levels", "T10-L5"], "T10 not present"),
        (["--seg", str(seg), "--levels", "L5-L2"], "cranial-to-caudal"),
        (["--seg", str(seg), "--levels", "all", "--label", "L3"], "--label"),
        (["--mesh", "x.stl", "--levels", "all"], "--levels"),
    ]
    for extra, words in cases:
        assert main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (extra, err)
        assert not out.exists()
    no_auto = ["plan", "--seg", str(seg), "--levels", "all", "--out", str(out)]
    assert main(no_auto) == 2 and "--auto" in capsys.readouterr().err
