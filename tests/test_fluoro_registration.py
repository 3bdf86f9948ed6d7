"""Issue 22: 2D/3D registration of the phantom's CT to tracked C-arm shots, and
``spine-nav register --ct --fluoro`` writing the same ``registration/1``."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.files import write_json
from fluoro_helpers import start_file, tracked_patient
from navigation.formats import REGISTRATION
from navigation.formats.carm import read_shot, write_shot
from navigation.formats.registration import read_registration_file
from navigation.imaging.carm import CArm, shot_at
from navigation.imaging.fluoro_registration import FluoroShot
from navigation.imaging.fluoro_uncertainty import TrackerBudget
from navigation.tolerances import TOL
from robot.transforms import invert_transform, make_transform, transform_points
from workflow.cli import main

# The ``patient`` fixture's shots have an exact ``P`` (no tracked C-arm's error): a user of such
# shots states a small budget (0.1 mm / 0.025 deg predicts ~0.64 mm for an AP and a lateral, the
# images' own error included).
EXACT_P_BUDGET = "0.1,0.025"
_EXACT = TrackerBudget(0.1, 0.025)


def test_the_carm_pose_is_recovered_from_its_projection():
    carm = CArm(pixels=256)
    shot = shot_at(carm, "oblique:25", np.array([3.0, -4.0, 10.0]))
    T_ct_ref = make_transform(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), [5, 6, 7])
    P_ref = shot.P @ T_ct_ref
    T_ref_carm = FluoroShot(np.zeros((256, 256)), P_ref, carm).T_ref_carm()
    np.testing.assert_allclose(T_ct_ref @ T_ref_carm, shot.T_ct_carm, atol=1e-9)


def test_the_acceptance_refuses_a_poor_mean_a_poor_shot_and_a_far_optimum():
    """The acceptance alone (no rendering): a joint optimum under the floor, one shot under it
    where the mean passes, an optimum beyond the far bound, shots whose own optima explain them
    poorly (the neighbouring vertebra on independent shots: joint 0.923, alone 0.918 / 0.938),
    a shot whose own optimum lies far from the joint one, nothing measured alone; each refusal
    carries what it refused. A right pose whose joint optimum carries the tracker's error (0.89
    jointly, 0.975 alone: refused by the former absolute bound 0.93) is accepted."""
    from navigation.imaging.fluoro_registration import (
        FluoroRegistrationError,
        FluoroResult,
        check_fluoro_result,
    )

    b, v = TOL.min_fluoro_similarity, TOL.min_fluoro_view_similarity
    near = TOL.max_fluoro_view_disagreement_mm / 4

    def result(shots, alone=(0.98, 0.98), apart=(near, near)) -> FluoroResult:
        return FluoroResult(np.eye(4), float(np.mean(shots)), 10, shots, None, alone, apart)

    check_fluoro_result(result((0.98, b + 0.01), (0.98, 2 * v - 0.98 + 0.001)), 3.0)
    check_fluoro_result(result((0.893, 0.887), (0.975, 0.975), (0.63, 0.86)), 14.1)
    cases = [
        (result((b - 0.05, b - 0.05)), 3.0, "similarity"),
        (result((0.98, b - 0.01)), 3.0, "shot 2 of 2 matches"),
        (result((0.98, 0.98)), TOL.max_fluoro_change_mm + 0.5, "moves the targets"),
        (result((0.914, 0.933), (0.918, 0.938), (0.18, 0.16)), 1.1, "each registered alone"),
        (result((0.98, 0.98), (0.98, 2 * v - 0.98 - 0.002)), 3.0, "each registered alone"),
        (
            result((0.98, 0.98), apart=(near, TOL.max_fluoro_view_disagreement_mm + 0.1)),
            3.0,
            "shot 2 registered alone lies",
        ),
        (FluoroResult(np.eye(4), 0.98, 10, (0.98, 0.98)), 3.0, "not each registered alone"),
    ]
    for found, moved, message in cases:
        with pytest.raises(FluoroRegistrationError, match=message) as refused:
            check_fluoro_result(found, moved)
        assert refused.value.result is found
        assert "acceptance bound" in str(refused.value) or message != "each registered alone"


def test_a_merged_volume_keeps_its_place_and_its_attenuation():
    """The coarse levels' volume (voxels merged f^3): each merged voxel sits at its block's
    centre and holds its mean (a linear field: its value there), the integral kept."""
    from navigation.imaging.fluoro_similarity import merged_volume as _merged

    affine = np.array([[-0.8, 0, 0, 40.0], [0, -0.7, 0, 12.0], [0, 0, 0.9, -30.0], [0, 0, 0, 1]])
    ijk = np.indices((9, 8, 10)).astype(float)  # 9 and 10 are not multiples of 2
    mu = (0.01 + 0.002 * ijk[0] - 0.001 * ijk[1] + 0.003 * ijk[2]).astype(np.float32)
    out, A = _merged(mu, affine, 2)
    assert out.shape == (4, 4, 5) and out.dtype == np.float32
    np.testing.assert_allclose(out.sum() * 8, mu[:8, :8, :10].sum(), rtol=1e-5)
    k = np.indices(out.shape).reshape(3, -1).T.astype(float)
    centre = 2 * k + 0.5  # the block's centre in the original voxels
    np.testing.assert_allclose(
        k @ A[:3, :3].T + A[:3, 3], centre @ affine[:3, :3].T + affine[:3, 3]
    )
    field = 0.01 + centre @ [0.002, -0.001, 0.003]
    np.testing.assert_allclose(out.reshape(-1), field, rtol=1e-5)
    assert _merged(mu, affine, 1)[0] is mu


@pytest.fixture(scope="module")
def patient(tmp_path_factory, scanned_phantom):
    """The phantom's CT and plan, and tracked AP and lateral shots of it in ref."""
    return tracked_patient(tmp_path_factory.mktemp("fluoro"), scanned_phantom, ("ap", "lateral"), 5)


@pytest.mark.slow
def test_register_fluoro_from_10_mm_and_5_deg_off(patient, tmp_path, capsys, monkeypatch):
    import navigation.imaging.fluoro_registration as fr

    # The levels without the final restart (the benchmark runs the full schedule).
    monkeypatch.setattr(fr, "LEVELS", fr.LEVELS[:3])
    ph, plan, T_ref_ct, targets, shots = patient
    init = start_file(tmp_path, T_ref_ct, 10.0, 5.0, 1)
    out = tmp_path / "reg.json"
    args = ["register", "--ct", str(ph / "ct.nii.gz"), "--fluoro", str(shots["ap"])]
    args += [str(shots["lateral"]), "--init", str(init), "--targets", str(plan), "--out", str(out)]
    args += ["--carm-tracking-error", EXACT_P_BUDGET]  # these shots' P is exact
    assert main(args) == 0, capsys.readouterr().err
    T, _, checks = read_registration_file(out)
    tre = np.linalg.norm(transform_points(T, targets) - transform_points(T_ref_ct, targets), axis=1)
    assert tre.max() < 1.0, tre
    data = json.loads(out.read_text())
    assert data["method"] == "2d3d" and data["similarity"] >= data["similarity_bound"]
    # The decisive figures are in the file and printed: each shot registered alone.
    assert len(data["view_similarity"]) == 2
    assert np.mean(data["view_similarity"]) >= data["view_similarity_bound"]
    assert max(data["view_disagreement_mm"]) <= data["view_disagreement_bound_mm"]
    assert "each shot registered alone: gradient correlation" in capsys.readouterr().out
    assert checks and all(c.passed for c in checks)


@pytest.mark.slow
def test_a_start_off_across_the_patient_is_found_with_the_cut_edge_kept_out(patient, monkeypatch):
    """13 mm off along the patient's left-right axis (where the pedicles repeat): found when the
    rendered volume is cut wider than the region compared and accepted; with the cut's edge
    inside the region (no guard) the optimum is not accepted: refused (under the acceptance
    bound), wherever it ended (off the truth, or near it with the cut's edge in its images)."""
    import navigation.imaging.fluoro_registration as fr

    monkeypatch.setattr(fr, "LEVELS", fr.LEVELS[:2])  # the benchmark runs the full schedule
    ph, _, T_ref_ct, targets, shots = patient
    img = nib.load(str(ph / "ct.nii.gz"))
    hu = np.asarray(img.dataobj)
    fluoro = []
    for view in ("ap", "lateral"):
        L, g = read_shot(shots[view])
        fluoro.append(FluoroShot(L, g["P"], CArm(pixels=256)))
    start = T_ref_ct @ make_transform(np.eye(3), [13.0, 0.0, 0.0])
    res = fr.register_fluoro(hu, img.affine, fluoro, start, targets, budget=_EXACT)
    assert res.similarity >= TOL.min_fluoro_similarity
    tre = np.linalg.norm(
        transform_points(res.T_ref_ct, targets) - transform_points(T_ref_ct, targets), axis=1
    )
    assert tre.mean() < 1.0, tre
    monkeypatch.setattr(fr, "GUARD_MM", dict.fromkeys(fr.GUARD_MM, 0.0))
    monkeypatch.setattr(fr, "RESTARTS", 0)  # the levels from the given start alone
    with pytest.raises(fr.FluoroRegistrationError, match="acceptance bound"):
        fr.register_fluoro(hu, img.affine, fluoro, start, targets, budget=_EXACT)


def test_a_registration_that_fails_is_refused_and_writes_nothing(
    patient, tmp_path, capsys, monkeypatch
):
    import navigation.imaging.fluoro_registration as fr

    monkeypatch.setattr(fr, "LEVELS", fr.LEVELS[:1])  # the coarse level alone: a refusal is quick
    ph, plan, T_ref_ct, _, shots = patient
    init = start_file(tmp_path, T_ref_ct, 35.0, 12.0, 2)  # far outside the capture range
    out = tmp_path / "reg.json"
    args = ["register", "--ct", str(ph / "ct.nii.gz"), "--fluoro", str(shots["ap"])]
    args += [str(shots["lateral"]), "--init", str(init), "--targets", str(plan), "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "2D/3D registration" in err and err.count("\n") == 1
    assert "acceptance bound" in err or "more than a start can be off" in err
    assert not out.exists()


def _moved_lateral(shots: dict, folder, mm: float):
    """The lateral, its P and source moved ``mm`` along the detector's v axis (cranio-caudal):
    what the shot's file says when the reference moved between the AP and it."""
    L, g = read_shot(shots["lateral"])
    along = FluoroShot(L, g["P"], CArm(pixels=256)).T_ref_carm()[:3, 1] * mm
    path = folder / f"lateral_moved_{mm:g}.png"
    P = g["P"] @ make_transform(np.eye(3), along)
    window = tuple(g["window"])
    write_shot(path, L, P, g["source_mm"] - along, "lateral", 1000.0, 300.0 / 256, window, "ref")
    return str(path)


@pytest.mark.slow
def test_shots_that_disagree_and_cts_turned_are_refused(patient, tmp_path, capsys, monkeypatch):
    """Refused, nothing written: a lateral whose pose disagrees with the AP by 8 mm along the
    spine (the reference moved between the shots: one shot matches, the other not), the CT
    front to back and upside down (its voxels flipped under the same affine)."""
    import navigation.imaging.fluoro_registration as fr

    monkeypatch.setattr(fr, "LEVELS", fr.LEVELS[:2])  # refusals need no finest level
    ph, plan, T_ref_ct, _, shots = patient
    init = start_file(tmp_path, T_ref_ct, 5.0, 2.0, 3)
    img = nib.load(str(ph / "ct.nii.gz"))
    hu = np.asarray(img.dataobj)
    turned = {}
    for name, flipped in (("front_back", hu[:, ::-1, :]), ("upside_down", hu[:, :, ::-1])):
        turned[name] = tmp_path / f"ct_{name}.nii.gz"
        nib.save(nib.Nifti1Image(np.ascontiguousarray(flipped), img.affine), turned[name])
    out = tmp_path / "reg.json"
    ct, ap, lat = str(ph / "ct.nii.gz"), str(shots["ap"]), str(shots["lateral"])
    cases = [
        (ct, _moved_lateral(shots, tmp_path, 8.0)),
        (str(turned["front_back"]), lat),
        (str(turned["upside_down"]), lat),
    ]
    base = ["register", "--init", str(init), "--targets", str(plan), "--out", str(out)]
    for volume, lateral in cases:
        assert main([*base, "--ct", volume, "--fluoro", ap, lateral]) == 2, (volume, lateral)
        err = capsys.readouterr().err
        assert "acceptance bound" in err and err.count("\n") == 1, err
        assert not out.exists()


def test_register_fluoro_bad_inputs(patient, tmp_path, capsys):
    ph, plan, T_ref_ct, _, shots = patient
    init = start_file(tmp_path, T_ref_ct, 5.0, 2.0, 3)
    ct, out = str(ph / "ct.nii.gz"), str(tmp_path / "reg.json")
    ap, lat = str(shots["ap"]), str(shots["lateral"])
    ct_frame = tmp_path / "ctframe.png"
    L = np.zeros((64, 64))
    s = shot_at(CArm(pixels=64), "ap", np.zeros(3))
    write_shot(ct_frame, L, s.P, s.source_ct, "ap", 1000.0, 300.0 / 64, (0.0, 1.0))
    empty = tmp_path / "empty.png"  # a shot of nothing (the beam missed the patient)
    write_shot(empty, L, s.P, s.source_ct, "ap", 1000.0, 300.0 / 64, (0.0, 1.0), frame="ref")
    # A lateral of another level: the C-arm 150 mm along the spine from the planned screws (its
    # image, P and source moved together: a consistent shot, of the wrong place).
    other = _moved_lateral(shots, tmp_path, 150.0)
    base = ["register", "--init", str(init), "--targets", str(plan), "--out", out]
    cases = [
        (["--ct", ct, "--fluoro", ap, other], "outside it (another level?)"),
        (["--ct", ct, "--fluoro", ap, str(empty)], "empty or over-exposed"),
        (["--ct", ct, "--fluoro", ap], "two or more shots"),
        (["--ct", ct, "--fluoro", ap, ap], "30 deg apart"),
        (["--ct", ct, "--fluoro", ap, str(ct_frame)], "tracked C-arm"),
        (["--ct", str(ph / "labels.nii.gz"), "--fluoro", ap, lat], "a label map?"),
        (["--ct", ct, "--fluoro", ap, lat, "--fixed", "x.csv"], "not both"),
    ]
    for extra, message in cases:
        assert main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert main(["register", "--ct", ct, "--fluoro", ap, lat, "--out", out]) == 2
    assert "--targets" in capsys.readouterr().err
    assert not (tmp_path / "reg.json").exists()


def test_the_views_imply_the_start_and_optima_alike_are_refused():
    """Without --init: the pose the views imply (the CT turned as the shot named AP says, the
    targets' centre where the central rays meet) is the truth for a C-arm aimed at the
    targets; a search whose two best distinct optima score within the margin is refused, one
    with a clear best is not."""
    from navigation.imaging.fluoro_start import check_unique_optimum, view_implied_start

    T_ref_ct = make_transform(Rotation.from_rotvec([0.1, -0.05, 0.2]).as_matrix(), [4, -7, 30])
    targets = np.array([[10.0, 20.0, 5.0], [-12.0, 25.0, 8.0], [3.0, -10.0, -4.0]])
    aim = targets.mean(axis=0)
    shots = []
    for view in ("ap", "lateral"):
        s = shot_at(CArm(pixels=64), view, aim)
        shots.append(FluoroShot(np.zeros((64, 64)), s.P @ invert_transform(T_ref_ct), s.carm))
    T = view_implied_start(shots, ["ap", "lateral"], targets)
    np.testing.assert_allclose(T, T_ref_ct, atol=1e-6)
    T_lat = view_implied_start(shots, ["", "lateral"], targets)  # the lateral names the pose
    np.testing.assert_allclose(T_lat, T_ref_ct, atol=1e-6)
    with pytest.raises(ValueError, match="no shot is named"):
        view_implied_start(shots, ["", "custom"], targets)
    x0, x1 = np.zeros(6), np.r_[0.0, 0.0, 32.0, 0.0, 0.0, 0.0]  # a level along the spine
    margin = TOL.fluoro_ambiguity_margin
    with pytest.raises(ValueError, match="a neighbouring level"):
        check_unique_optimum([(0.90, x0), (0.90 - margin / 2, x1)])
    check_unique_optimum([(0.90, x0), (0.90 - 2 * margin, x1)])
    check_unique_optimum([(0.90, x0)])


@pytest.mark.slow
def test_register_fluoro_without_init_starts_itself(patient, tmp_path, capsys):
    """No --init: the global search about the views' pose finds the start, the registration
    lands within 1 mm at the screws, and the output names the start and the change from it."""
    ph, plan, T_ref_ct, targets, shots = patient
    out = tmp_path / "reg.json"
    args = ["register", "--ct", str(ph / "ct.nii.gz"), "--fluoro", str(shots["ap"])]
    args += [str(shots["lateral"]), "--targets", str(plan), "--out", str(out)]
    args += ["--carm-tracking-error", EXACT_P_BUDGET]  # these shots' P is exact
    assert main(args) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "start: searched (no --init)" in printed and "change from it" in printed
    T, _, _ = read_registration_file(out)
    tre = np.linalg.norm(transform_points(T, targets) - transform_points(T_ref_ct, targets), axis=1)
    assert tre.max() < 1.0, tre
    data = json.loads(out.read_text())
    assert data["start"]["from"] == "searched" and len(data["start"]["T_moving_fixed"]) == 4


def test_the_shots_are_downsampled_once_per_level(patient, monkeypatch):
    """Every evaluation compares the DRR with the same downsampled shots: they are made once a
    level, not once an evaluation (the start's search evaluates thousands of poses)."""
    import navigation.imaging.fluoro_registration as fr

    ph, _, T_ref_ct, targets, shots = patient
    img = nib.load(str(ph / "ct.nii.gz"))
    fluoro = []
    for view in ("ap", "lateral"):
        L, g = read_shot(shots[view])
        fluoro.append(FluoroShot(L, g["P"], CArm(pixels=256)))
    calls = []
    original = fr._downsampled
    monkeypatch.setattr(fr, "_downsampled", lambda im, n: calls.append(n) or original(im, n))
    monkeypatch.setattr(fr, "LEVELS", ((32, 0.5, 1e-2),))
    hu = np.asarray(img.dataobj)
    res = fr.register_fluoro(hu, img.affine, fluoro, T_ref_ct, targets, budget=_EXACT)
    assert res.evaluations > 20
    assert calls == [32, 32]  # two shots, one level


@pytest.mark.slow
def test_a_start_at_the_neighbouring_vertebra_is_refused(patient, tmp_path, capsys):
    """The start puts the CT's L3 (the planned level) on the patient's L4, which looks alike
    (the full schedule, as a user runs it): refused, one line, exit 2, nothing written — whether
    the optimum stays at L4 (under the acceptance bound: on independent shots a start at the
    neighbour scored 0.874 with both views' own optima agreeing with it to 0.2 mm,
    docs/results.md) or comes back to L3 (a move no start can be off)."""
    ph, plan, T_ref_ct, _, shots = patient
    truth = json.loads((ph / "truth.json").read_text())
    centre = {lvl["level"]: np.array(lvl["T_ct_level"])[:3, 3] for lvl in truth["levels"]}
    T = T_ref_ct @ make_transform(np.eye(3), centre["L4"] - centre["L3"])
    init = tmp_path / "init_neighbour.json"
    write_json(init, {"format": REGISTRATION, "T_moving_fixed": T.tolist()})
    out = tmp_path / "reg.json"
    args = ["register", "--ct", str(ph / "ct.nii.gz"), "--fluoro", str(shots["ap"])]
    args += [str(shots["lateral"]), "--init", str(init), "--targets", str(plan), "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "2D/3D registration" in err and err.count("\n") == 1, err
    assert "acceptance bound" in err or "more than a start can be off" in err, err
    assert not out.exists()


@pytest.mark.slow
def test_a_neighbouring_vertebra_on_independent_shots_is_refused_by_the_shots_alone():
    """On shots another projector made from the phantom's meshes (``phantoms.xray_sim``: L1-L5
    and the torso in view, the tracked C-arm's pose error), a start putting the CT's L3 on the
    patient's L2 stays there: joint similarity 0.923, over the floor, and each shot's own
    optimum agrees with the joint one to 0.2 mm. Refused because the shots alone match under
    ``TOL.min_fluoro_view_similarity`` (0.928: a neighbour's shape is no pose error)."""
    from benchmarks.bench_fluoro_independent import _shots
    from benchmarks.independent_scene import build_scene
    from navigation.imaging.fluoro_registration import FluoroRegistrationError, register_fluoro

    scene = build_scene()
    level = {r.name: np.asarray(r.truth["T_ct_level"])[:3, 3] for r in scene.phantom.levels}
    rng = np.random.default_rng([35, 0, 0])  # the tuning seeds' first trial
    shots = _shots(scene, rng, [np.random.default_rng([35, 0, 0, k]) for k in (1, 2)])
    start = scene.T_ref_ct @ make_transform(np.eye(3), level["L2"] - level["L3"])
    with pytest.raises(FluoroRegistrationError, match="each registered alone") as refused:
        register_fluoro(scene.ct.hu, scene.ct.affine, shots["independent"], start, scene.targets_ct)
    found = refused.value.result
    assert found.similarity >= TOL.min_fluoro_similarity  # the floor alone would accept it
    assert max(found.view_disagreement_mm) <= TOL.max_fluoro_view_disagreement_mm
    off = transform_points(found.T_ref_ct, scene.pedicles_ct) - transform_points(
        scene.T_ref_ct, scene.pedicles_ct
    )
    assert np.linalg.norm(off, axis=1).min() > 20.0  # at the neighbour, not L3


def _registered_at(T_ref_ct):
    """``_registered`` replaced: the images' optimum at ``T_ref_ct`` (the budget's check is
    what these tests exercise, not the image search)."""
    from navigation.imaging.fluoro_registration import FluoroResult

    def registered(problem, given, views, targets_ct):
        return FluoroResult(T_ref_ct, 0.97, 100, (0.97, 0.97), given, (0.98, 0.98), (0.3, 0.3))

    return registered


def _fluoro_args(ph, plan, shots, init, out):
    args = ["register", "--ct", str(ph / "ct.nii.gz"), "--fluoro", str(shots["ap"])]
    return [
        *args,
        str(shots["lateral"]),
        "--init",
        str(init),
        "--targets",
        str(plan),
        "--out",
        str(out),
    ]


def test_a_registration_whose_tracking_error_predicts_over_its_limit_is_refused(
    patient, tmp_path, capsys, monkeypatch
):
    """An AP and a lateral under the default budget (0.2 mm / 0.05 deg at the C-arm's marker)
    and the images' own error predict ~1.1 mm at the targets (95 % value): within the default
    limit (``TOL.max_tre_mm``, 2 mm, as paired points) it is accepted and the prediction
    written and printed; under ``--max-tre-mm 1``: exit 2, one line naming the figure, the
    budget and the limit, nothing written; a better tracker stated (--carm-tracking-error) is
    accepted under that limit."""
    import navigation.imaging.fluoro_registration as fr

    ph, plan, T_ref_ct, _, shots = patient
    monkeypatch.setattr(fr, "_registered", _registered_at(T_ref_ct))
    init, out = start_file(tmp_path, T_ref_ct, 5.0, 2.0, 3), tmp_path / "reg.json"
    assert main(_fluoro_args(ph, plan, shots, init, out)) == 0, capsys.readouterr().err
    data = json.loads(out.read_text())
    # 1.05 mm from the tracker alone, 1.11 with the images' own error (the benchmark's scene)
    assert 1.0 < data["predicted_tre_mm"] < 1.25 and data["predicted_tre_bound_mm"] == 2.0
    assert "limit 2 mm" in capsys.readouterr().out
    out = tmp_path / "reg1.json"
    assert main(_fluoro_args(ph, plan, shots, init, out) + ["--max-tre-mm", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "predicts 1." in err and "0.2 mm / 0.05 deg" in err, err
    assert f"images' own match error ({TOL.fluoro_image_sigma_mm:g} mm a shot)" in err, err
    assert "over the limit 1 mm (--max-tre-mm)" in err
    assert not out.exists()
    args = _fluoro_args(ph, plan, shots, init, out)
    args += ["--max-tre-mm", "1", "--carm-tracking-error", "0.1,0.025"]
    assert main(args) == 0, capsys.readouterr().err
    data = json.loads(out.read_text())
    # Half the tracker's error: 0.52 mm from it, 0.64 with the images' own 0.14 mm a shot.
    assert 0.4 < data["predicted_tre_mm"] < 0.75 and data["predicted_tre_bound_mm"] == 1.0
    assert data["carm_tracking_error"] == {"sigma_mm": 0.1, "sigma_deg": 0.025}
    assert "predicted TRE at the targets" in capsys.readouterr().out


@pytest.mark.parametrize("text", ["-0.1,0.05", "0.2", "a,b", "0.2,9"])
def test_a_bad_tracking_error_is_refused_before_the_ct_is_read(patient, tmp_path, capsys, text):
    ph, plan, T_ref_ct, _, shots = patient
    init, out = start_file(tmp_path, T_ref_ct, 5.0, 2.0, 3), tmp_path / "reg.json"
    args = _fluoro_args(ph, plan, shots, init, out) + [f"--carm-tracking-error={text}"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "--carm-tracking-error" in err and "\n" not in err and not out.exists()
