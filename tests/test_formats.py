"""Every file format in one table per room (``<room>/formats.py``, or the package
``<room>/formats/``): each names a reader and a writer that exist and live there, its name is
typed nowhere else, and the README's table is this table."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from common.formats import ROOMS, all_formats, markdown_table

ROOT = Path(__file__).resolve().parents[1]
VERSIONED = re.compile(r"^[a-z][a-z-]+/\d+$")


@pytest.mark.parametrize("fmt", all_formats(), ids=lambda f: f.name.split(":")[0])
def test_reader_and_writer_exist(fmt):
    assert fmt.kind in ("json", "csv", "mesh", "nifti", "jsonl", "plus")
    assert (fmt.kind in ("mesh", "nifti", "jsonl", "plus")) == bool(fmt.suffixes)
    assert fmt.kind != "csv" or fmt.columns  # every CSV is recognised by its header
    assert fmt.reader or fmt.writer
    for which in ("reader", "writer"):
        if getattr(fmt, which):
            assert callable(fmt.resolve(which)), which


@pytest.mark.parametrize("room", ROOMS)
def test_readers_and_writers_live_in_their_rooms_formats(room):
    import importlib

    for fmt in importlib.import_module(f"{room}.formats").FORMATS:
        for path in (fmt.reader, fmt.writer):
            module = path.partition(":")[0]
            assert not path or module == f"{room}.formats" or module.startswith(f"{room}.formats.")


def test_format_names_are_unique_and_typed_only_in_the_tables():
    names = [f.name for f in all_formats()]
    assert len(set(names)) == len(names)
    versioned = {n for n in names if VERSIONED.match(n)}
    stray = []
    for room in ("common", *ROOMS):
        for path in (ROOT / room).rglob("*.py"):
            if path.name == "formats.py" or path.parent.name == "formats":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Constant) and node.value in versioned:
                    stray.append(f"{path.relative_to(ROOT)}: {node.value}")
    assert stray == []


def test_the_readme_lists_every_format():
    readme = (ROOT / "README.md").read_text().splitlines()
    table = markdown_table()
    start = readme.index(table[0])
    assert readme[start : start + len(table)] == table, "README: paste `python -m common.formats`"


JSON_READERS = [
    f for f in all_formats() if f.kind == "json" and f.reader and VERSIONED.match(f.name)
]
CSV_READERS = [f for f in all_formats() if f.kind == "csv" and f.reader]


@pytest.mark.parametrize("fmt", JSON_READERS, ids=lambda f: f.name)
def test_every_json_reader_refuses_another_format_and_an_empty_body(tmp_path, fmt):
    from common.errors import InputError

    read = fmt.resolve("reader")
    other = tmp_path / "other.json"
    other.write_text('{"format": "something-else/1"}')
    with pytest.raises(InputError) as err:
        read(other)
    assert str(other) in str(err.value) and "format" in str(err.value)
    empty = tmp_path / "empty.json"
    empty.write_text(f'{{"format": "{fmt.name}"}}')
    with pytest.raises(InputError) as err:  # a one-line error naming the file, no traceback
        read(empty)
    assert str(empty) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("fmt", CSV_READERS, ids=lambda f: f.name.split(":")[0])
def test_every_csv_reader_refuses_another_header_and_an_empty_file(tmp_path, fmt):
    from common.errors import InputError

    read = fmt.resolve("reader")
    for text in ("", "a,b,c\n1,2,3\n"):
        path = tmp_path / "bad.csv"
        path.write_text(text)
        with pytest.raises(InputError) as err:
            read(path)
        assert str(path) in str(err.value) and "header" in str(err.value)


def test_the_screw_rows_fields_are_the_csv_contracts_columns():
    from dataclasses import fields

    from workflow.formats import CSV_COLUMNS
    from workflow.study.results import ScrewResult

    assert tuple(f.name for f in fields(ScrewResult)) == CSV_COLUMNS


def _sample_files(folder: Path, phantom: Path) -> dict[str, Path]:
    """Files of several formats, written by the product's writers (and one by hand, as a
    person or another program lays it out: columns reordered, an extra one, CRLF)."""
    import numpy as np

    from calibration.formats import write_measurements, write_poses
    from navigation.formats.ndi import write_ndi_poses
    from robot.default import default_robot
    from robot.formats import save_robot
    from robot.transforms import pose_to_matrix

    poses = np.array([[0, 0, 0, 0, 0, 0], [1.0, 2.0, 3.0, 0.01, 0.02, 0.03]])
    T = pose_to_matrix(np.array([[0, 0, 1000, 0.1, 0.2, 0.3], [5, 0, 1000, 0.1, 0.2, 0.4]]))
    rows = np.array([[p, b, 10.0 * b, 20.0 * b + p, 30.0] for p in (0, 1) for b in (1, 2, 3)])
    files = {
        "stewart-robot/1": save_robot(default_robot(), folder / "robot.json"),
        "poses.csv": write_poses(folder / "poses.csv", np.array([0, 1]), poses),
        "measurements.csv": write_measurements(folder / "measurements.csv", rows),
        "NDI tracked poses CSV": write_ndi_poses(folder / "pivot.csv", T, ["pointer"] * 2),
        "phantom-truth/1": phantom / "truth.json",
        "marker-geometry/1": phantom / "ref_geometry.json",
        "points CSV": phantom / "fiducials_ct.csv",
        "vertebra mesh (STL, PLY, OBJ; mm)": phantom / "L3_outer.ply",
    }
    by_hand = folder / "fiducials_by_hand.csv"
    by_hand.write_bytes(b"z_mm,name,y_mm,x_mm,comment\r\n1,F1,2,3,top\r\n4,F2,5,6,\r\n")
    files["points CSV (by hand)"] = by_hand
    return files


def test_check_recognises_and_reads_every_file(phantom_dir, tmp_path, capsys):
    from common.formats import identify
    from workflow.cli import main

    files = _sample_files(tmp_path, phantom_dir[0])
    for label, path in files.items():
        assert identify(path).label == label.replace(" (by hand)", "")
    assert main(["check", *map(str, files.values())]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(files) and all(line.endswith(": ok") for line in out)


def test_check_refuses_each_bad_file_with_one_line_and_keeps_checking(
    phantom_dir, tmp_path, capsys
):
    import json

    from workflow.cli import main

    good = _sample_files(tmp_path, phantom_dir[0])
    robot = json.loads(good["stewart-robot/1"].read_text())
    robot["stroke_mm"] = [10, 20]  # a stroke that does not straddle zero
    bad = {
        "stroke_mm": tmp_path / "bad_robot.json",
        "y_mm": tmp_path / "bad_points.csv",
        "format": tmp_path / "future.json",
        "known format": tmp_path / "unknown.csv",
        "text file": tmp_path / "image.png",
    }
    bad["stroke_mm"].write_text(json.dumps(robot))
    bad["y_mm"].write_text("name,x_mm,y_mm,z_mm\nF1,1,two,3\n")
    bad["format"].write_text('{"format": "stewart-robot/2"}')
    bad["known format"].write_text("when,what\n1,2\n")
    bad["text file"].write_bytes(bytes(range(256)))
    paths = [good["poses.csv"], *bad.values(), good["points CSV"]]
    assert main(["check", *map(str, paths)]) == 2
    captured = capsys.readouterr()
    assert len(captured.out.splitlines()) == 2  # the two good files, before and after
    errors = captured.err.splitlines()
    assert len(errors) == len(bad) + 1 and errors[-1].endswith("5 of 7 files refused")
    for (field, path), line in zip(bad.items(), errors, strict=False):
        assert line.startswith(str(path)) and field in line


def test_check_lists_every_format(capsys):
    from workflow.cli import main

    assert main(["check", "--list"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == len(all_formats())
    assert main(["check"]) == 2


def test_check_names_what_is_wrong_with_a_header_that_nearly_fits(tmp_path, capsys):
    """A tracker's own export (capitalised names, no units) or metres: recognised as the format
    it nearly is, and that reader's error names the column and how it differs."""
    from workflow.cli import main

    ndi = tmp_path / "ndi_track.csv"
    ndi.write_text("Frame,Q0,Qx,Qy,Qz,Tx,Ty,Tz\n1,1,0,0,0,1,2,3\n")
    metres = tmp_path / "shots.csv"
    metres.write_text("pose_id,ball,x_m,y_m,z_m\n0,1,1.0,2.0,3.0\n")
    assert main(["check", str(ndi), str(metres)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert "no column 'frame'" in err[0] and "there is 'Frame' (names are lower case)" in err[0]
    assert "no column 'x_mm'" in err[1] and "there is 'x_m' (another unit?" in err[1]


def test_check_a_folder_skips_what_is_not_ours_and_refuses_what_is_wrong(
    phantom_dir, tmp_path, capsys
):
    from workflow.cli import main

    folder = tmp_path / "session"
    (folder / "sub").mkdir(parents=True)
    files = _sample_files(folder / "sub", phantom_dir[0])
    (folder / "report.md").write_text("# report\n")
    (folder / "plot.png").write_bytes(bytes(range(256)))
    (folder / "review.html").write_text("<html>" + "x" * 200_000 + "</html>\n")  # one long line
    assert main(["check", str(folder)]) == 0
    out = capsys.readouterr().out.splitlines()
    in_folder = [f for f in files.values() if folder in f.parents]
    assert sum(line.endswith(": ok") for line in out) == len(in_folder)
    assert out[-1].startswith("(3 files in the folders are of no format")
    (folder / "sub" / "robot.json").write_text('{"format": "stewart-robot/1"}')
    assert main(["check", str(folder)]) == 2
    assert "robot.json: fixture: expected a value" in capsys.readouterr().err
    assert main(["check", str(folder / "report.md")]) == 2  # named, not in a folder: refused
    assert "report.md: file: expected a file of a known format" in capsys.readouterr().err


MUTANTS = (None, True, 0, -1.0, 1e308, "x", "", [], [1, 2], [[1, 2, 3]] * 3, {}, {"a": 1})


def _json_samples(folder: Path, phantom: Path) -> dict[str, Path]:
    """One file of each JSON format the product reads, written by its writer (or, for the
    robot command, laid out as guide writes it)."""
    import json

    import numpy as np

    from navigation.formats.plan import save_plan
    from navigation.formats.points import read_points
    from navigation.formats.registration import save_registration
    from navigation.formats.slicer import save_markups
    from navigation.formats.stereo import save_rig
    from navigation.formats.tool import write_pointer, write_tool
    from navigation.formats.tracked import write_tracked
    from navigation.registration.paired_points import register
    from navigation.registration.stereo import default_rig
    from navigation.screws import Screw, Trajectory
    from robot.default import default_robot
    from robot.formats import save_robot
    from workflow.formats import write_output_marker, write_review_data, write_unplannable

    T = np.eye(4)
    T[:3, 3] = [10.0, -20.0, 1400.0]
    info = {"margins": {"grade": "A", "margin_mm": 1.2}, "margin_required_mm": 1.0}
    plan = [Trajectory("L3 left", [20, 39, 10], [11, -5, 7], Screw(6.5, 45.0), info)]
    fiducials = read_points(phantom / "fiducials_ct.csv")
    catalogue = folder / "catalogue.json"
    catalogue.write_text(
        '{"format": "screw-catalogue/1", "diameters_mm": [5.0, 6.5], "lengths_mm": [40, 45]}'
    )
    screw = {
        "name": "L3 left",
        "planned_entry_mm": [20.0, 39.0, 10.0],
        "planned_tip_mm": [13.0, -5.0, 7.0],
        "entry_mm": [20.1, 39.0, 10.0],
        "axis": [0.0, -1.0, 0.0],
        "length_mm": 45.0,
        "diameter_mm": 6.5,
        "grade": "A",
        "margin_mm": 1.1,
        "breach_mm": 0.0,
        "tip_error_mm": 0.3,
        "legs_mm": [0.0] * 6,
        "T_ct_base": np.eye(4).tolist(),
    }
    command = folder / "command.json"
    command.write_text(
        json.dumps(
            {
                "format": "robot-command/1",
                "trajectory": "L3 left",
                "legs_mm": [1.0, 2.0, 3.0, -1.0, -2.0, -3.0],
                "pose": dict.fromkeys(("x_mm", "y_mm", "z_mm"), 1.0)
                | dict.fromkeys(("alpha_deg", "beta_deg", "gamma_deg"), 0.5),
                "correction_legs_mm": [0.1] * 6,
            }
        )
    )
    save_robot(default_robot(), folder / "robot.json")
    return {
        "stewart-robot/1": folder / "robot.json",
        "screw-plan/1": save_plan(plan, folder / "plan.json"),
        "screw-catalogue/1": catalogue,
        "registration/1": save_registration(
            register(fiducials, {k: v + 10.0 for k, v in fiducials.items()}, 0.25),
            folder / "reg.json",
        ),
        "tracked-poses/1": write_tracked(folder / "tracked.json", T, T),
        "tool-calibration/1": write_tool(folder / "tool.json", np.eye(4)),
        "tool-calibration/1 [pointer]": write_pointer(
            folder / "pointer.json", {"tip_mm": [0.0, -160.0, 0.0], "rms_mm": 0.2}
        ),
        "stereo-camera/1": save_rig(default_rig(), folder / "rig.json"),
        "3D Slicer Markups (.mrk.json, .fcsv)": save_markups(plan, folder / "plan.mrk.json"),
        "phantom-truth/1": phantom / "truth.json",
        "marker-geometry/1": phantom / "ref_geometry.json",
        "review-data/1": write_review_data(
            folder / "review.json", ["L3"], [screw], str(phantom), "robot.json"
        ),
        "robot-command/1": command,
        "unplannable/1": write_unplannable(folder / "unplannable.json", {"L1 left": "narrow"}),
        "spine-nav-output/1": write_output_marker(folder / "marker.json", "demo", ["a"], True),
        "carm-shot/1": _shot(folder),
        "carm-phantom/1": _beads(folder),
        "carm-calibration/1": _carm_calibration(folder),
        "postop-check/1": _postop(folder),
    }


def _postop(folder: Path) -> Path:
    import numpy as np

    from navigation.formats.postop import postop_to_dict, save_postop
    from navigation.imaging.postop import MeasuredScrew, Shadow

    head, tip = np.array([20.0, 39.0, 10.0]), np.array([11.0, -5.0, 7.0])
    shadow = Shadow(np.zeros(2), np.array([1.0, 0.0]), (-5.0, 5.0), 3.0, 200, ("L3 right",))
    measured = [
        MeasuredScrew("L3 left", "measured", head, tip, 0.2, 0.3, 0.01, 45.0, 0.1, {"lat": shadow}),
        MeasuredScrew("L3 right", "absent"),
    ]
    planned = [("L3 left", head, tip, 6.5, 45.0), ("L3 right", head, tip, 6.5, 45.0)]
    sources = {"shots": ["ap.png", "lat.png"], "ct": "ct.nii.gz", "plan": "plan.json"}
    return save_postop(folder / "postop.json", postop_to_dict(measured, planned, sources))


def _beads(folder: Path) -> Path:
    from navigation.formats.carm import write_phantom
    from phantoms.carm_phantom import bead_phantom

    return write_phantom(folder / "beads.json", bead_phantom())


def _carm_calibration(folder: Path) -> Path:
    import numpy as np

    from navigation.formats.carm import write_calibration
    from navigation.imaging.carm_calibration import CArmCalibration
    from phantoms.carm_phantom import NOMINAL_T_CARM_MARKER

    cal = CArmCalibration(
        1706.7, np.array([255.5, 255.5]), 0.5859375, 512, NOMINAL_T_CARM_MARKER, 0.1, 0.3, 145, 2
    )
    return write_calibration(folder / "carm_calibration.json", cal, {"phantom": "beads.json"})


def _shot(folder: Path) -> Path:
    import numpy as np

    from navigation.formats.carm import write_shot
    from navigation.imaging.carm import CArm, shot_at

    shot = shot_at(CArm(pixels=64), "ap", np.zeros(3))
    L = np.linspace(0.0, 2.0, 64 * 64).reshape(64, 64)
    write_shot(folder / "shot.png", L, shot.P, shot.source_ct, "ap", 1000.0, 4.69, (0.0, 2.0))
    return folder / "shot.json"


def _csv_samples(folder: Path, phantom: Path) -> dict[str, Path]:
    """One file of each CSV format the product reads, written by its writer."""
    samples = _sample_files(folder, phantom)
    return {k: v for k, v in samples.items() if v.suffix == ".csv" and "by hand" not in k}


def _leaves(obj, path=()):
    if path:
        yield path
    if isinstance(obj, dict):
        items = list(obj.items())
    elif isinstance(obj, list):
        items = list(enumerate(obj[:3]))
    else:
        items = []
    for key, value in items:
        yield from _leaves(value, (*path, key))


def _reader(label: str):
    name = label.split(" [")[0]
    fmt = next(f for f in all_formats() if f.label == name or f.name == name)
    return fmt.resolve("reader")


def _read_or_refuse(read, path: Path, what) -> None:
    """The reader reads the file or raises one InputError line naming it; anything else (or
    a warning: the tests turn them into errors) fails."""
    from common.errors import InputError

    try:
        read(path)
    except InputError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc), what


@pytest.mark.filterwarnings("error")
def test_readers_answer_every_corrupted_field_with_an_input_error(phantom_dir, tmp_path):
    """Each field of each JSON format replaced by a wrong type or value, or deleted (seeded):
    the reader reads it or refuses it in one line, never another exception or a warning."""
    import copy
    import json
    import random

    rng = random.Random(13)
    samples = _json_samples(tmp_path, phantom_dir[0])
    assert {k.split(" [")[0] for k in samples} == {
        f.name for f in all_formats() if f.kind == "json" and f.reader
    }
    for name, source in samples.items():
        data = json.loads(source.read_text())
        paths = [p for p in _leaves(data) if p != ("format",)]
        for _ in range(60):
            bad = copy.deepcopy(data)
            path = rng.choice(paths)
            parent = bad
            for key in path[:-1]:
                parent = parent[key]
            if isinstance(parent, dict) and rng.random() < 0.3:
                del parent[path[-1]]
            else:
                parent[path[-1]] = rng.choice(MUTANTS)
            corrupt = tmp_path / ("corrupt" + "".join(source.suffixes))
            corrupt.write_text(json.dumps(bad))
            _read_or_refuse(_reader(name), corrupt, (name, path))


CELL_MUTANTS = ("", "nan", "inf", "-inf", "1e999", "abc", "1,5", "0x10", "1" * 5000, "\x00", "-")


@pytest.mark.filterwarnings("error")
def test_csv_readers_answer_every_corrupted_cell_and_row_with_an_input_error(phantom_dir, tmp_path):
    """Each CSV format: a cell replaced (NaN, inf, text, a decimal comma, 5000 digits), a
    cell or a header column deleted, a row cut short or lengthened, a row doubled, a line of
    garbage: read or refused in one line, never another exception or a warning."""
    import random

    rng = random.Random(29)
    samples = _csv_samples(tmp_path, phantom_dir[0])
    assert set(samples) == {f.label for f in all_formats() if f.kind == "csv" and f.reader}
    for name, source in samples.items():
        read = _reader(name)
        lines = source.read_text().splitlines()
        for trial in range(80):
            rows = [line.split(",") for line in lines]
            k = rng.randrange(len(rows))
            j = rng.randrange(len(rows[k]))
            kind = trial % 6
            if kind == 0:
                rows[k][j] = rng.choice(CELL_MUTANTS)
            elif kind == 1:
                del rows[k][j]
            elif kind == 2:
                rows[k].append(rng.choice(CELL_MUTANTS))
            elif kind == 3:
                rows.insert(k, list(rows[k]))
            elif kind == 4:
                rows.insert(k, [rng.choice(CELL_MUTANTS)] * rng.randint(1, 8))
            else:
                rows[0][j] = rows[0][j].upper() if rng.random() < 0.5 else rows[0][j] + "_m"
            corrupt = tmp_path / ("corrupt_" + source.name)
            corrupt.write_text("\n".join(",".join(r) for r in rows) + "\n")
            _read_or_refuse(read, corrupt, (name, trial))


@pytest.mark.filterwarnings("error")
def test_every_reader_answers_hostile_bytes_with_an_input_error(phantom_dir, tmp_path):
    """Every format (JSON, CSV, mesh, NIfTI): truncated at random bytes, bytes flipped,
    non-UTF-8 bytes, deep nesting, a 5000-digit number, 1e999, empty, a folder, a FIFO: read
    or refused in one line, never another exception, a hang or a warning."""
    import os
    import random

    import nibabel as nib
    import numpy as np

    rng = random.Random(31)
    samples = {**_json_samples(tmp_path, phantom_dir[0]), **_csv_samples(tmp_path, phantom_dir[0])}
    samples["vertebra mesh (STL, PLY, OBJ; mm)"] = phantom_dir[0] / "L3_outer.stl"
    volume = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((8, 8, 8), np.float32), np.eye(4)), str(volume))
    samples["NIfTI volume (.nii, .nii.gz)"] = volume
    plus = Path(__file__).resolve().parent / "data" / "plus" / "StylusPivot.igs.mha"
    samples["PLUS tracked sequence (.igs.mha)"] = plus
    log = tmp_path / "status.jsonl"
    log.write_text(
        '{"event": "state", "from": "NO_TRACKER", "to": "OK", "time_s": 0.1}\n'
        '{"format": "navigation-status/1", "time_s": 0.1, "frame": 1, "state": "OK", '
        '"trajectory": "L3 left", "entry_offset_mm": 0.2, "angle_deg": 0.1, "depth_mm": -20.0, '
        '"pointer_to_entry_mm": null, "tools": {"Reference": {"age_s": 0.0, "state": "OK"}, '
        '"Stylus": {"age_s": null, "state": "MISSING"}, "RobotMarker": {"age_s": 0.0, '
        '"state": "OK"}}}\n'
    )
    samples["navigation-status/1"] = log
    folder, fifo = tmp_path / "a_folder", tmp_path / "a_fifo"
    folder.mkdir()
    os.mkfifo(fifo)
    probes = 0
    for name, source in samples.items():
        read = _reader(name)
        good = source.read_bytes()
        suffix = (
            "".join(source.suffixes[-2:]) if source.suffix in (".gz", ".mha") else source.suffix
        )
        if source.suffix == ".json" or source.suffix == ".csv":
            suffix = "".join(source.suffixes)
        variants = [b"", b"\xff\xfe\x00garbage\x80\x81", good[: len(good) // 2]]
        variants += [good[: rng.randrange(1, len(good))] for _ in range(4)]
        for _ in range(4):
            flipped = bytearray(good)
            for _ in range(8):
                flipped[rng.randrange(len(flipped))] = rng.randrange(256)
            variants.append(bytes(flipped))
        if suffix.endswith((".json", ".csv", ".jsonl", ".mha")):
            text = good.decode()
            variants += [
                ("[" * 100_000 + "]" * 100_000).encode(),
                text.replace("1", "1" * 5000, 1).encode(),
                text.replace("0.", "1e999", 1).encode(),
                text.encode("utf-16"),
                text.encode().replace(b"a", b"\xe9", 3),
            ]
        for k, data in enumerate(variants):
            corrupt = tmp_path / f"hostile{k}{suffix}"
            corrupt.write_bytes(data)
            _read_or_refuse(read, corrupt, (name, k))
            probes += 1
        for special in (folder, fifo):  # a FIFO must be refused, not read (it would block)
            _read_or_refuse(read, special, (name, special.name))
            probes += 1
    assert probes > 300


def test_check_refuses_a_corrupt_file_of_a_known_name_in_a_folder(tmp_path, capsys):
    """Issue 19: ``check FOLDER`` exited 0 with a corrupt measurements.csv inside (a file whose
    content fits no format was passed over as unknown)."""
    from workflow.cli import main

    (tmp_path / "measurements.csv").write_bytes(b"\x00\xffnot a laser tracker's file")
    (tmp_path / "poses.csv").write_text("pose id;x mm\n0;0\n")
    (tmp_path / "screws.csv").write_text("what,ever\n1,2\n")
    (tmp_path / "notes.txt").write_text("a picture's caption")
    capsys.readouterr()
    assert main(["check", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any("measurements.csv" in line for line in err)
    assert any("poses.csv" in line for line in err)
    assert any("screws.csv" in line for line in err)
    assert "3 of 3 files refused" in err[-1]


def test_review_data_with_mismatched_levels_or_missing_keys_is_refused(phantom_dir, tmp_path):
    import json

    from common.errors import InputError
    from workflow.formats import load_review_data

    source = _json_samples(tmp_path, phantom_dir[0])["review-data/1"]
    good = json.loads(source.read_text())
    assert load_review_data(source)["screws"][0]["name"] == "L3 left"
    cases = [
        (dict(good, levels=["L9"]), "levels of the phantom"),
        (dict(good, levels=["L4"]), "a screw of a listed level"),
        (dict(good, screws=[{k: v for k, v in good["screws"][0].items() if k != "axis"}]), "axis"),
        (dict(good, screws=[dict(good["screws"][0], grade="Z")]), "grade"),
        (dict(good, screws=[dict(good["screws"][0], axis=[0, 0, 2])]), "unit vector"),
        (dict(good, screws=[dict(good["screws"][0], name="L3")]), "<level> <side>"),
    ]
    for bad, words in cases:
        path = tmp_path / "bad_review.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(InputError, match=re.escape(words)):
            load_review_data(path)
