"""An empty JSON file, and an empty or truncated NIfTI (``.nii`` and ``.nii.gz``), given to
every command option that reads one (the options ``test_hostile`` does not drive): one line
naming the file and what was expected, exit 2, never a traceback, nothing written. And
``review`` of a folder without the phantom's ``truth.json``: one line naming it."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np
import pytest

from workflow.cli import main


@pytest.fixture(scope="module")
def world(scanned_phantom, tmp_path_factory):
    """Valid inputs: the scanned phantom's CT, label map, mesh and fiducials; a demo-like
    folder on it (plan, registration, tool, pointer, robot); a shot of the CT, the C-arm
    phantom and one calibration shot; the broken files."""
    from phantoms.tracker_stream import write_world

    folder = tmp_path_factory.mktemp("hostile-files")
    w = write_world(scanned_phantom, folder / "world", level="L3")
    out = folder / "out"
    out.mkdir()
    ct = scanned_phantom / "ct.nii.gz"
    assert main(["carm", "--ct", str(ct), "--view", "ap", "--pixels", "64",
                 "--out", str(folder / "ap.png")]) == 0  # fmt: skip
    assert main(["carm", "--ct", str(ct), "--view", "lateral", "--pixels", "64",
                 "--out", str(folder / "lateral.png")]) == 0  # fmt: skip
    assert main(["carm-phantom", "--out", str(folder / "beads.json")]) == 0
    assert main(["carm", "--phantom", str(folder / "beads.json"),
                 "--out", str(folder / "cal1.png")]) == 0  # fmt: skip
    broken = folder / "broken"
    broken.mkdir()
    (broken / "empty.json").write_bytes(b"")
    (broken / "empty.nii").write_bytes(b"")
    (broken / "empty.nii.gz").write_bytes(b"")
    raw = gzip.decompress(ct.read_bytes())
    (broken / "cut.nii").write_bytes(raw[: len(raw) // 2])  # header whole, half the voxels
    packed = ct.read_bytes()
    (broken / "cut.nii.gz").write_bytes(packed[: len(packed) // 2])  # the stream cut short
    (broken / "head.nii.gz").write_bytes(packed[:200])  # not even the header
    for shot in ("ap", "lateral", "cal1"):  # a shot whose JSON is empty
        shutil.copyfile(folder / f"{shot}.png", broken / f"{shot}.png")
        (broken / f"{shot}.json").write_bytes(b"")
    return folder, w, scanned_phantom, out


def _argvs(world) -> dict[str, tuple[list[str], str]]:
    """``name: (argv with BROKEN where the broken file goes, kind)``: kind ``json`` or ``nifti``."""
    folder, w, ph, out = world
    ct, seg, mesh = ph / "ct.nii.gz", ph / "labels.nii.gz", ph / "L3_outer.stl"
    shots = [str(folder / "ap.png"), str(folder / "lateral.png")]
    f = {k: str(w / f"{k}.json") for k in ("plan", "registration", "tool", "pointer")}
    fid = str(ph / "fiducials_ct.csv")
    moved = str(folder / "moved.csv")
    pts = np.loadtxt(fid, delimiter=",", skiprows=1, usecols=(1, 2, 3))
    names = [line.split(",")[0] for line in Path(fid).read_text().splitlines()[1:]]
    Path(moved).write_text(
        "name,x_mm,y_mm,z_mm\n"
        + "".join(
            f"{n},{p[0] + 5:.3f},{p[1]:.3f},{p[2]:.3f}\n" for n, p in zip(names, pts, strict=True)
        )
    )
    reg2d = ["register", "--ct", str(ct), "--fluoro", *shots, "--init", f["registration"]]
    reg2d += ["--targets", f["plan"], "--out", str(out / "r.json")]
    postop = ["postop", "--ct", str(ct), "--plan", f["plan"], "--shots", *shots]
    postop += ["--registration", f["registration"], "--out", str(out / "p.json")]
    carm = ["carm", "--ct", str(ct), "--view", "ap", "--pixels", "64", "--out", str(out / "s.png")]
    # In ref (a tracked C-arm): the detector is the calibration's, so no --pixels.
    ref = ["carm", "--ct", str(ct), "--view", "ap", "--frame", "ref"]
    ref += ["--registration", f["registration"], "--out", str(out / "s.png")]
    paired = ["register", "--fixed", fid, "--moving", moved, "--out", str(out / "r.json")]
    plan = ["plan", "--mesh", str(mesh), "--auto", "--out", str(out / "pl.json")]
    live = ["navigate", *(x for k in f for x in (f"--{k}", f[k])), "--out", str(out / "nav")]
    live += ["--replay", str(Path(__file__).parent / "data" / "plus" / "StylusPivot.igs.mha")]

    def at(argv: list[str], option: str) -> list[str]:
        """``argv`` with ``option``'s value broken (added when absent)."""
        argv = list(argv)
        if option in argv:
            argv[argv.index(option) + 1] = "BROKEN"
            return argv
        return [*argv, option, "BROKEN"]

    return {
        "carm --ct": (at(carm, "--ct"), "nifti"),
        "carm --screws": (at(carm, "--screws"), "json"),
        "carm --registration": (at(ref, "--registration"), "json"),
        "carm --calibration": (at(ref, "--calibration"), "json"),
        "carm --phantom": (["carm", "--phantom", "BROKEN", "--out", str(out / "c.png")], "json"),
        "carm-calibrate --phantom": (
            [
                "carm-calibrate",
                "--shots",
                str(folder / "cal1.png"),
                "--phantom",
                "BROKEN",
                "--out",
                str(out / "cal.json"),
            ],
            "json",
        ),
        "plan --seg": (
            ["plan", "--seg", "BROKEN", "--label", "L3", "--auto", "--out", str(out / "pl.json")],
            "nifti",
        ),
        "plan --ct": (at(plan, "--ct"), "nifti"),
        "plan --catalogue": (at(plan, "--catalogue"), "json"),
        "plan --seg labels, --ct": (
            [
                "plan",
                "--seg",
                str(seg),
                "--label",
                "L3",
                "--auto",
                "--ct",
                "BROKEN",
                "--out",
                str(out / "pl.json"),
            ],
            "nifti",
        ),
        "register --ct": (at(reg2d, "--ct"), "nifti"),
        "register --init": (at(reg2d, "--init"), "json"),
        "register --targets (2D/3D)": (at(reg2d, "--targets"), "json"),
        "register --targets": (at(paired, "--targets"), "json"),
        "register --session": (at(paired, "--session"), "json"),
        "postop --ct": (at(postop, "--ct"), "nifti"),
        "postop --plan": (at(postop, "--plan"), "json"),
        "postop --registration": (at(postop, "--registration"), "json"),
        "navigate --robot": (at(live, "--robot"), "json"),
    }


BROKEN_NIFTI = {
    "empty.nii": "an empty file",
    "empty.nii.gz": "an empty file",
    "cut.nii": "truncated",
    "cut.nii.gz": "cut short",
    "head.nii.gz": "no NIfTI header",
}


def _one_line_refusal(capsys, argv: list[str], path: Path, needle: str, out: Path) -> None:
    before = sorted(p.name for p in out.rglob("*"))
    capsys.readouterr()
    code = main([str(path) if a == "BROKEN" else a for a in argv])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, (argv, code, err[-300:])
    assert len(lines) == 1 and "Traceback" not in err, (argv, err[-300:])
    assert str(path) in lines[0] and "expected" in lines[0] and needle in lines[0], lines[0]
    assert sorted(p.name for p in out.rglob("*")) == before, "wrote something"


def test_an_empty_json_file_is_one_line_naming_it(world, capsys):
    empty = world[0] / "broken" / "empty.json"
    cases = {k: v for k, v in _argvs(world).items() if v[1] == "json"}
    assert len(cases) >= 12
    for argv, _ in cases.values():
        _one_line_refusal(capsys, argv, empty, "got an empty file", world[3])


def test_an_empty_or_truncated_nifti_is_one_line_naming_it(world, capsys):
    cases = {k: v for k, v in _argvs(world).items() if v[1] == "nifti"}
    assert len(cases) >= 5
    for argv, _ in cases.values():
        for name, needle in BROKEN_NIFTI.items():
            _one_line_refusal(capsys, argv, world[0] / "broken" / name, needle, world[3])


def test_a_shot_whose_json_is_empty_is_one_line_naming_the_json(world, capsys):
    folder, w, ph, out = world
    b = folder / "broken"
    f = {k: str(w / f"{k}.json") for k in ("plan", "registration")}
    argvs = [
        ["postop", "--ct", str(ph / "ct.nii.gz"), "--plan", f["plan"], "--shots",
         str(b / "ap.png"), str(folder / "lateral.png"), "--registration", f["registration"],
         "--out", str(out / "p.json")],
        ["register", "--ct", str(ph / "ct.nii.gz"), "--fluoro", str(b / "ap.png"),
         str(folder / "lateral.png"), "--init", f["registration"], "--targets", f["plan"],
         "--out", str(out / "r.json")],
        ["carm-calibrate", "--shots", str(b / "cal1.png"), "--phantom",
         str(folder / "beads.json"), "--out", str(out / "cal.json")],
    ]  # fmt: skip
    for argv in argvs:
        shot = next(Path(a) for a in argv if a.startswith(str(b)))
        _one_line_refusal(capsys, argv, shot.with_suffix(".json"), "got an empty file", out)


def test_review_without_the_phantoms_truth_names_it(world, tmp_path, capsys):
    """A demo folder copied without its ``phantom/truth.json`` (the phantom's levels and
    geometry the review draws): refused in one line naming the file the review needs."""
    from workflow.formats import write_review_data

    folder = tmp_path / "demo"
    (folder / "phantom").mkdir(parents=True)
    write_review_data(folder / "review_data.json", ["L3"], [], "phantom", "robot.json")
    out = tmp_path / "r.html"
    capsys.readouterr()
    code = main(["review", "--data", str(folder / "review_data.json"), "--html", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and not out.exists()
    assert "truth.json" in err[0] and str(folder / "phantom") in err[0], err


def test_robot_fk_seed_help_says_what_the_seed_is(capsys):
    assert main(["robot", "fk", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--seed" in text and "starting guess" in text, text
