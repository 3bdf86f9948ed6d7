"""Issue 22: the post-operative check. Screws placed off their plan by known amounts, AP and
lateral shots of them written as a C-arm writes them, ``spine-nav postop`` measuring each screw
against the truth; and the shots it must refuse."""

from __future__ import annotations

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.files import write_json
from navigation.formats import REGISTRATION
from navigation.formats.carm import write_shot
from navigation.formats.plan import load_plan
from navigation.imaging.carm import CArm, shot_at
from phantoms.ct import PhantomCT
from phantoms.fluoroscopy import take_shots
from robot.transforms import invert_transform, make_transform
from workflow.cli import main

# The truth: how each screw was placed, relative to its plan (entry offset mm, axis turn deg
# about a seeded direction). L4 right far off (an OFF PLAN screw); L4 left never placed.
PLACED = {"L3 left": (0.8, 1.5), "L3 right": (1.2, 2.5), "L4 right": (3.5, 6.0)}
NOT_PLACED = "L4 left"


def _placed(plan, rng):
    out = {}
    for t in plan:
        if t.name == NOT_PLACED:
            continue
        mm, deg = PLACED[t.name]
        d, r = rng.normal(size=3), rng.normal(size=3)
        axis = (t.tip_ct - t.entry_ct) / np.linalg.norm(t.tip_ct - t.entry_ct)
        turn = Rotation.from_rotvec(np.radians(deg) * r / np.linalg.norm(r))
        head = t.entry_ct + mm * d / np.linalg.norm(d)
        out[t.name] = (head, head + turn.apply(axis) * t.screw.length_mm, t.screw.diameter_mm)
    return out


def _ct(ph: Path) -> PhantomCT:
    img = nib.load(str(ph / "ct.nii.gz"))
    return PhantomCT(np.asarray(img.dataobj), np.zeros(img.shape, np.int16), img.affine)


@pytest.fixture(scope="module")
def operated(tmp_path_factory, scanned_phantom):
    """The phantom's CT and plan (L3-L4), the screws as placed, and AP and lateral shots of
    them in ct (an untracked C-arm registered to the CT)."""
    folder = tmp_path_factory.mktemp("postop")
    ph = scanned_phantom
    plan = folder / "plan.json"
    args = ["plan", "--seg", str(ph / "labels.nii.gz"), "--levels", "L3-L4", "--auto"]
    assert main([*args, "--out", str(plan)]) == 0
    trajectories = load_plan(plan)
    truth = _placed(trajectories, np.random.default_rng(11))
    ap, lateral = take_shots(_ct(ph), list(truth.values()), np.random.default_rng(12), folder)
    return ph, plan, trajectories, truth, {"ap": ap, "lateral": lateral}


@pytest.fixture(scope="module")
def tracked(operated, tmp_path_factory):
    """The same placement's AP and lateral in ref (a tracked C-arm), and the registration
    (T_ref_ct) that brings them into the CT. A fixture of its own: only its test needs these
    two DRRs (the fast tests of this file do not)."""
    ph, _, _, truth, _ = operated
    folder = tmp_path_factory.mktemp("postop-tracked")
    T_ct_ref = np.array(json.loads((ph / "truth.json").read_text())["ref"]["T_ct_ref"])
    T_ref_ct = invert_transform(T_ct_ref)
    shots = take_shots(
        _ct(ph),
        list(truth.values()),
        np.random.default_rng(12),
        folder,
        T_ref_ct=T_ref_ct,
        stem="t_",
    )
    reg = folder / "reg.json"
    write_json(reg, {"format": REGISTRATION, "T_moving_fixed": T_ref_ct.tolist()})
    return dict(zip(("ap", "lateral"), shots, strict=True)), reg


def _run(ph, plan, shots, out, *extra):
    return main(
        [
            "postop",
            "--ct",
            str(ph / "ct.nii.gz"),
            "--plan",
            str(plan),
            "--shots",
            *map(str, shots),
            "--out",
            str(out),
            *extra,
        ]
    )


@pytest.mark.slow  # end to end: two shots' DRRs, the alignment and the fits
def test_postop_measures_each_placed_screw_against_the_truth(operated, tmp_path, capsys):
    ph, plan, trajectories, truth, shots = operated
    out, figures = tmp_path / "postop.json", tmp_path / "figures"
    assert _run(ph, plan, [shots["ap"], shots["lateral"]], out, "--figures", str(figures)) == 0
    text = capsys.readouterr().out
    data = json.loads(out.read_text())
    # Untracked shots in the CT's frame: no registration, said; no registration's error claimed.
    assert "no registration: the shots are in the CT's frame" in text
    assert "the registration's error" not in text and "(the shot's pose error, taken out)" in text
    _assert_figures(figures, [t.name for t in trajectories], truth)
    rows = {r["name"]: r for r in data["screws"]}
    planned = {t.name: t for t in trajectories}
    assert set(rows) == set(planned)
    assert rows[NOT_PLACED]["status"] == "absent" and f"{NOT_PLACED:<10} absent" in text
    for name, (head, tip, _) in truth.items():
        r, t = rows[name], planned[name]
        assert r["status"] == "measured"
        # Against the truth: within 0.5 mm at each end and 1 deg on the axis (the shots' pixel
        # is 0.35 mm at the patient; measured 0.01-0.16 mm).
        assert np.linalg.norm(np.array(r["head_mm"]) - head) < 0.5, name
        assert np.linalg.norm(np.array(r["tip_mm"]) - tip) < 0.5, name
        w_true = (tip - head) / np.linalg.norm(tip - head)
        w = np.subtract(r["tip_mm"], r["head_mm"])
        assert np.degrees(np.arccos(w @ w_true / np.linalg.norm(w))) < 1.0, name
        # The deviations it reports are the placement's, to the same 0.5 mm / 1 deg.
        assert abs(r["entry_deviation_mm"] - np.linalg.norm(head - t.entry_ct)) < 0.5
        axis = (t.tip_ct - t.entry_ct) / np.linalg.norm(t.tip_ct - t.entry_ct)
        true_angle = np.degrees(np.arccos(np.clip(axis @ w_true, -1, 1)))
        assert abs(r["angle_deg"] - true_angle) < 1.0
        assert abs(r["length_mm"] - t.screw.length_mm) < 1.0  # the catalogue's: it fits
    assert rows["L3 left"]["on_plan"] and rows["L3 right"]["on_plan"]
    assert not rows["L4 right"]["on_plan"] and "L4 right   OFF PLAN" in text
    # The lateral shows the left and right of L3 over each other: said, and told apart.
    assert rows["L3 left"]["shared"] == {"lateral": ["L3 right"]}
    assert main(["check", str(out)]) == 0


@pytest.mark.slow  # end to end: two shots' DRRs, the alignment and the fits
def test_shots_of_a_tracked_carm_are_brought_in_by_the_registration(
    operated, tracked, tmp_path, capsys
):
    ph, plan, _, truth, _ = operated
    tracked, reg = tracked
    out = tmp_path / "postop.json"
    shots = [tracked["ap"], tracked["lateral"]]
    # The plan has a level beyond the shots' field too: not measured, and said so.
    data = json.loads(plan.read_text())
    far = json.loads(json.dumps(data["trajectories"][0]))
    far["name"] = "L1 left"
    for key in ("entry_mm", "target_mm"):
        far[key][2] += 150.0
    data["trajectories"].append(far)
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(data))
    assert _run(ph, plan, shots, out) == 2
    assert "--registration" in capsys.readouterr().err and not out.exists()
    assert _run(ph, plan, shots, out, "--registration", str(reg)) == 0
    rows = {r["name"]: r for r in json.loads(out.read_text())["screws"]}
    assert rows["L1 left"]["status"] == "outside"
    text = capsys.readouterr().out
    assert "L1 left    not measured: outside a shot's field" in text
    assert "(the registration's error at the screws, taken out)" in text
    assert "no registration" not in text
    for name, (head, tip, _) in truth.items():
        assert np.linalg.norm(np.array(rows[name]["head_mm"]) - head) < 0.5, name
        assert np.linalg.norm(np.array(rows[name]["tip_mm"]) - tip) < 0.5, name


def _assert_figures(folder: Path, names: list[str], truth: dict) -> None:
    """A picture per shot and per screw; each placed screw's shows its plan (blue) and its
    measured axis (green); the one never placed shows the plan alone and says so."""
    import cv2

    from navigation.imaging.postop_figures import MEASURED_BGR, PLAN_BGR, file_stem

    assert {p.name for p in folder.iterdir()} >= {"ap_check.png", "lateral_check.png"}

    def has(image, bgr):  # anti-aliased lines: the colour within 40 per channel somewhere
        return bool(np.any(np.all(np.abs(image.astype(int) - bgr) < 40, axis=2)))

    for name in names:
        image = cv2.imread(str(folder / f"{file_stem(name)}.png"))
        assert image is not None and image.shape == (28 + 256, 2 * 256, 3), name
        assert has(image, PLAN_BGR), name
        assert has(image, MEASURED_BGR) == (name in truth), name
    assert main(["check", str(folder)]) == 0


def _moved(shot: Path, to: Path, offset_mm: list[float]) -> Path:
    """A copy of a shot whose recorded pose is the C-arm moved by ``offset_mm`` (ct)."""
    meta = json.loads(shot.with_suffix(".json").read_text())
    to.write_bytes(shot.read_bytes())
    P = np.array(meta["P"]) @ make_transform(np.eye(3), offset_mm)
    meta |= {"P": P.tolist(), "image": to.name}
    meta["source_mm"] = (np.array(meta["source_mm"]) - offset_mm).tolist()
    to.with_suffix(".json").write_text(json.dumps(meta))
    return to


@pytest.mark.slow  # end to end: two shots' DRRs, the alignment and the fits
def test_a_shot_a_little_off_its_recorded_pose_is_aligned_to_its_ct(operated, tmp_path, capsys):
    # The registration's error, or a C-arm's tracking error, puts the lateral's anatomy 2 mm
    # beside where its recorded pose does: aligned to the CT, the screws are measured as well.
    ph, plan, _, truth, shots = operated
    moved = _moved(shots["lateral"], tmp_path / "lateral.png", [0.0, 1.2, 1.6])
    out = tmp_path / "postop.json"
    assert _run(ph, plan, [shots["ap"], moved], out) == 0
    text = capsys.readouterr().out
    pixels = float(text.split("lateral shot aligned to the CT by ")[1].split(" px")[0])
    assert 4.0 < pixels < 8.0  # 2 mm at ~2.8 px per mm
    rows = {r["name"]: r for r in json.loads(out.read_text())["screws"]}
    for name, (head, tip, _) in truth.items():
        assert np.linalg.norm(np.array(rows[name]["head_mm"]) - head) < 0.5, name
        assert np.linalg.norm(np.array(rows[name]["tip_mm"]) - tip) < 0.5, name


def _bad_shot(folder, name, L, source_shot, frame="ct"):
    s = source_shot
    png, _ = write_shot(
        folder / f"{name}.png", L, s.P, s.source_ct, s.view, 1000.0, 300 / 512, (0.0, 1.0), frame
    )
    return png


def _refused(ph, plan, shots, out, message, capsys, ct=None):
    """``postop`` refuses (exit 2) with ``message`` on one line."""
    if ct is None:
        code = _run(ph, plan, shots, out)
    else:
        args = ["postop", "--ct", str(ct), "--plan", str(plan), "--shots", *map(str, shots)]
        code = main([*args, "--out", str(out)])
    assert code == 2, message
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_postop_bad_inputs(operated, tmp_path, capsys):
    """The refusals made before any shot is aligned to its CT (no image registration: fast)."""
    ph, plan, _, _, shots = operated
    ap, lat = shots["ap"], shots["lateral"]
    # Empty and burnt-out shots.
    s_lat = shot_at(CArm(), "lateral", np.zeros(3))
    empty = _bad_shot(tmp_path, "empty", np.zeros((512, 512)), s_lat)
    burnt = _bad_shot(tmp_path, "burnt", np.full((512, 512), 5.0), s_lat)
    (tmp_path / "notes.json").write_text("a user's file")
    out = tmp_path / "out.json"
    _refused(ph, plan, [ap], out, "two or more shots", capsys)
    _refused(ph, plan, [ap, ap], out, "30 deg apart", capsys)
    _refused(ph, plan, [ap, empty], out, "empty or over-exposed", capsys)
    _refused(ph, plan, [ap, burnt], out, "saturated", capsys)
    _refused(ph, plan, [ap, lat], out, "a label map?", capsys, ct=ph / "labels.nii.gz")
    assert not out.exists()
    assert _run(ph, plan, [ap, lat], tmp_path / "notes.json") == 2
    assert "something else" in capsys.readouterr().err
    assert (tmp_path / "notes.json").read_text() == "a user's file"


@pytest.mark.slow  # each refusal is made on a shot aligned to its CT's DRR (seconds of CPU)
def test_postop_refuses_shots_its_ct_and_plan_do_not_explain(operated, tmp_path, capsys):
    ph, plan, _, _, shots = operated
    ap, lat = shots["ap"], shots["lateral"]
    out = tmp_path / "out.json"
    # A lateral whose recorded pose is 8 mm (across its beam) from where it was taken. Listed
    # first: refused on its own alignment (the AP's is not needed for that).
    moved = _moved(lat, tmp_path / "moved.png", [0.0, 4.8, 6.4])
    _refused(ph, plan, [moved, ap], out, "another pose", capsys)
    # A plan of screws that are not in the shots (another level).
    elsewhere = tmp_path / "elsewhere.json"
    plan_data = json.loads(plan.read_text())
    for t in plan_data["trajectories"]:
        for key in ("entry_mm", "target_mm"):
            t[key][2] += 12.0  # the plan's screws 12 mm cranial: bone, no metal
    elsewhere.write_text(json.dumps(plan_data))
    _refused(ph, elsewhere, [ap, lat], out, "another level", capsys)
    # The CT upside down (its slices reversed under the same affine).
    img = nib.load(str(ph / "ct.nii.gz"))
    upside = tmp_path / "upside.nii.gz"
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj)[:, :, ::-1].copy(), img.affine), upside)
    _refused(ph, plan, [ap, lat], out, "another orientation", capsys, ct=upside)
    assert not out.exists()


@pytest.mark.slow  # two shots' DRRs, the alignment and the fits, twice
def test_the_chords_memo_changes_no_fit(operated):
    """The fits keep each screw's chords for the ends they were computed at (a Jacobian's
    columns move one screw at a time): the same floats as computing them every time."""
    import navigation.imaging.postop as postop
    from navigation.imaging.carm import cylinder_chords
    from navigation.imaging.postop import check_screws
    from workflow.cli.postop import postop_check

    ph, _, trajectories, _, shots = operated
    img = nib.load(str(ph / "ct.nii.gz"))
    hu = np.asarray(img.dataobj)
    paths = [shots["ap"], shots["lateral"]]
    measured, rows, aligned = postop_check(hu, img.affine, "ct", trajectories, paths, None)
    assert sum(m.status == "measured" for m in measured) == len(PLACED)

    def unmemoised(data, diameters):
        return lambda j, k, head, tip: cylinder_chords(
            data[j][0], data[j][1], head, tip, diameters[k] / 2
        )

    memo = postop._chords_memo
    try:
        postop._chords_memo = unmemoised
        plain = check_screws(aligned, rows)
    finally:
        postop._chords_memo = memo
    assert [m.status for m in measured] == [m.status for m in plain]
    for a, b in zip(measured, plain, strict=True):
        if a.status == "measured":
            assert np.array_equal(a.head_ct, b.head_ct) and np.array_equal(a.tip_ct, b.tip_ct)
            assert a.misfit == b.misfit, a.name


def test_the_chords_memo_answers_only_for_the_ends_it_was_computed_at():
    """Each screw's chords are kept for the head and tip they were computed at: moved ends
    (either of them), another screw or another shot are computed afresh."""
    from navigation.imaging.carm import cylinder_chords
    from navigation.imaging.postop import _chords_memo

    rng = np.random.default_rng(5)
    source = np.array([0.0, 0.0, -600.0])
    rays = [rng.normal([0, 0, 1.0], 0.02, (50, 3)) for _ in range(2)]
    rays = [r / np.linalg.norm(r, axis=1, keepdims=True) for r in rays]
    data = [(source, r, np.zeros(len(r))) for r in rays]
    chords = _chords_memo(data, [6.0, 5.0])
    head, tip = np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 40.0])
    for j, k, h, t in [
        (0, 0, head, tip),
        (0, 0, head + [0.3, 0, 0], tip),
        (0, 0, head, tip + [0, 0.4, 0]),
        (0, 1, head, tip),
        (1, 0, head, tip),
        (0, 0, head, tip),
    ]:
        expected = cylinder_chords(source, rays[j], h, t, [6.0, 5.0][k] / 2)
        assert np.array_equal(chords(j, k, h.copy(), t.copy()), expected), (j, k)
