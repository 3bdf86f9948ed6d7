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
    assert fmt.kind in ("json", "csv", "mesh", "nifti")
    assert (fmt.kind in ("mesh", "nifti")) == bool(fmt.suffixes)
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

    from workflow.evaluation import ScrewResult
    from workflow.formats import CSV_COLUMNS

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
    """One file of each JSON format the product reads, written by its writer."""
    import numpy as np

    from navigation.formats.plan import save_plan
    from navigation.formats.points import read_points
    from navigation.formats.registration import save_registration
    from navigation.formats.slicer import save_markups
    from navigation.formats.stereo import save_rig
    from navigation.formats.tool import write_tool
    from navigation.formats.tracked import write_tracked
    from navigation.registration import register
    from navigation.screws import Screw, Trajectory
    from navigation.stereo import default_rig
    from robot.default import default_robot
    from robot.formats import save_robot
    from workflow.formats import write_review_data, write_unplannable

    T = np.eye(4)
    T[:3, 3] = [10.0, -20.0, 1400.0]
    plan = [Trajectory("L3 left", [20, 39, 10], [11, -5, 7], Screw(6.5, 45.0), {"grade": "A"})]
    fiducials = read_points(phantom / "fiducials_ct.csv")
    catalogue = folder / "catalogue.json"
    catalogue.write_text(
        '{"format": "screw-catalogue/1", "diameters_mm": [5.0, 6.5], "lengths_mm": [40, 45]}'
    )
    return {
        "stewart-robot/1": save_robot(default_robot(), folder / "robot.json"),
        "screw-plan/1": save_plan(plan, folder / "plan.json"),
        "screw-catalogue/1": catalogue,
        "registration/1": save_registration(
            register(fiducials, fiducials, 0.25), folder / "reg.json"
        ),
        "tracked-poses/1": write_tracked(folder / "tracked.json", T, T),
        "tool-calibration/1": write_tool(folder / "tool.json", np.eye(4)),
        "stereo-camera/1": save_rig(default_rig(), folder / "rig.json"),
        "3D Slicer Markups (.mrk.json)": save_markups(plan, folder / "plan.mrk.json"),
        "phantom-truth/1": phantom / "truth.json",
        "marker-geometry/1": phantom / "ref_geometry.json",
        "review-data/1": write_review_data(
            folder / "review.json", ["L3"], [{"name": "L3 left"}], str(phantom), "robot.json"
        ),
        "unplannable/1": write_unplannable(folder / "unplannable.json", {"L1 left": "narrow"}),
    }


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


@pytest.mark.filterwarnings("error")
def test_readers_answer_every_corrupted_field_with_an_input_error(phantom_dir, tmp_path):
    """Each field of each JSON format replaced by a wrong type or value, or deleted (seeded):
    the reader reads it or refuses it in one line, never another exception or a warning."""
    import copy
    import json
    import random

    from common.errors import InputError

    rng = random.Random(13)
    readers = {f.name: f.resolve("reader") for f in all_formats() if f.reader}
    samples = _json_samples(tmp_path, phantom_dir[0])
    assert set(samples) == {f.name for f in all_formats() if f.kind == "json" and f.reader} - {
        "robot-command/1"  # written by guide only: its reader is tested on guide's output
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
            try:
                readers[name](corrupt)
            except InputError as exc:
                assert str(corrupt) in str(exc) and "\n" not in str(exc), (name, path)
