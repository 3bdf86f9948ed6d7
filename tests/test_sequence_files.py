"""Issue 34 (6, 9): the tracked sequences PLUS and 3D Slicer write (``.igs.mha``, ``.igs.nrrd``,
Slicer's ``.seq.mha``) and Slicer's ``.fcsv`` point lists, read as they are; real files from
PLUS's public data set (tests/data/plus, BSD-3, see its README) replay."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from live_helpers import navigate_args, run_navigate

from common.errors import InputError
from navigation.formats.plus import read_header, read_sequence
from navigation.formats.points import read_points, write_points

DATA = Path(__file__).resolve().parent / "data" / "plus"
CALIBRATION = DATA / "ReferenceToRASCalibration.igs.mha"  # PLUS: reference + stylus, 93 frames
PROSTATE = DATA / "Prostate10_tracker.igs.mha"  # PLUS: one tool, a 1x1xN image after the header
NWIRE = DATA / "NwirePhantomFreehand.igs.nrrd"  # PLUS: NRRD, 3 tools, 97 gzipped images


@pytest.fixture(scope="module")
def world(live_world):
    return live_world


def test_plus_metaio_files_read_as_plus_wrote_them():
    frames = read_sequence(CALIBRATION)
    assert len(frames) == 93
    assert set(frames[0].transforms) == {"ReferenceToTracker", "StylusToTracker"}
    assert frames[0].timestamp_s == pytest.approx(196.7208142857271, abs=1e-12)
    assert frames[-1].timestamp_s == pytest.approx(202.8664000000073, abs=1e-12)
    T, status = frames[-1].transforms["StylusToTracker"]
    assert status == "OK"
    np.testing.assert_array_equal(T[:3, 3], [34.23, 88.39, -368.62])  # mm, as written
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    # The image data after ElementDataFile (10 bytes here) is not read as header.
    prostate = read_sequence(PROSTATE)
    assert len(prostate) == 10 and list(prostate[0].transforms) == ["ToolToTracker"]
    assert [f.timestamp_s for f in prostate] == [1.0 + 0.5 * k for k in range(10)]
    assert read_header(PROSTATE)["DimSize"] == "1 1 10"


def test_plus_nrrd_reads_its_per_frame_fields_and_not_its_images():
    frames = read_sequence(NWIRE)
    assert len(frames) == 97
    assert set(frames[0].transforms) == {"ProbeToTracker", "ReferenceToTracker", "StylusToTracker"}
    assert frames[0].timestamp_s == 345.627957 and frames[-1].timestamp_s == 355.783014
    T, status = frames[0].transforms["ReferenceToTracker"]
    assert status == "OK"
    np.testing.assert_array_equal(T[0], [0.260287, 0.964665, 0.0408926, -208.632])
    # The stylus is out of view in this recording: PLUS's INVALID, a near-identity matrix.
    assert {f.transforms["StylusToTracker"][1] for f in frames} == {"INVALID"}
    header = read_header(NWIRE)
    assert header["ultrasound image orientation"] == "MFA" and header["encoding"] == "gz"
    assert not any(k.startswith("Seq_Frame") for k in header)


def _slicer_seq_mha(frames: list[tuple[float, np.ndarray]]) -> str:
    """A transform sequence laid out as Slicer's vtkMRMLLinearTransformSequenceStorageNode
    writes it: no space after ``=`` in a transform line, the status after it, the timestamp as
    the index value (ms), no newline after the last line."""
    lines = [
        "ObjectType = Image", "NDims = 3", "AnatomicalOrientation = RAI", "BinaryData = True",
        "CompressedData = False", f"DimSize = 0 0 {len(frames)}", "ElementSpacing = 1 1 1",
        "Offset = 0 0 0", "TransformMatrix = 1 0 0 0 1 0 0 0 1", "ElementType = MET_UCHAR",
        "Kinds = domain domain list",
    ]  # fmt: skip
    for k, (t, T) in enumerate(frames):
        numbers = " ".join(f"{v:g}" for v in T.ravel())
        lines += [
            f"Seq_Frame{k:04d}_StylusToTrackerTransform ={numbers} ",
            f"Seq_Frame{k:04d}_StylusToTrackerTransformStatus = OK",
            f"Seq_Frame{k:04d}_Timestamp = {t:.3f}",
        ]
    return "\n".join(lines) + "\nElementDataFile = LOCAL"


def test_a_slicer_transform_sequence_reads(tmp_path):
    rng = np.random.default_rng(3)
    frames = []
    for k in range(5):
        T = np.eye(4)
        T[:3, 3] = rng.uniform(-300, 300, 3).round(2)
        frames.append((12.5 + 0.05 * k, T))
    path = tmp_path / "Stylus.seq.mha"
    path.write_text(_slicer_seq_mha(frames))
    back = read_sequence(path)
    assert [f.timestamp_s for f in back] == pytest.approx([t for t, _ in frames], abs=1e-9)
    for f, (_, T) in zip(back, frames, strict=True):
        np.testing.assert_array_equal(f.transforms["StylusToTracker"][0], T)


def _nrrd_header(*lines: str) -> bytes:
    base = ["NRRD0004", "dimension: 3", "encoding: raw", "type: uint8", "sizes: 1 1 1"]
    return ("\n".join(base + list(lines)) + "\n\n").encode() + b"\x00"


GOOD_T = "1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1"


@pytest.mark.parametrize(
    ("content", "field"),
    [
        (b"NRRD0004\ndimension 3\n\n", "NRRD header"),  # a field line without its colon
        (b"NRRDX\ndimension: 3\n\n", "NRRD header"),  # not an NRRD magic line
        (b"NRRD0004\ndimension: 3\n\xff\xfe:=x\n\n", "NRRD header"),  # binary in the header
        (b"NRRD0004\n" + b"a" * 200_000, "header"),  # no line end: data, not a header
        (_nrrd_header("Seq_Frame0000_Timestamp:=soon", f"Seq_Frame0000_AToBTransform:={GOOD_T}"),
         "Seq_Frame0000_Timestamp"),
        (_nrrd_header("Seq_Frame0000_Timestamp:=1.0", "Seq_Frame0000_AToBTransform:=1 0 0"),
         "Seq_Frame0000_AToBTransform"),
        (_nrrd_header(f"Seq_Frame0000_AToBTransform:={GOOD_T}"), "Seq_Frame0000_Timestamp"),
        (_nrrd_header("Seq_Frame0000_Timestamp:=2.0", "Seq_Frame0001_Timestamp:=1.0"),
         "Seq_Frame0001_Timestamp"),
        (_nrrd_header("ultrasound image type:=BRIGHTNESS"), "frames"),
    ],
)  # fmt: skip
def test_bad_nrrd_sequences_are_refused_in_one_line(tmp_path, content, field):
    path = tmp_path / "bad.igs.nrrd"
    path.write_bytes(content)
    with pytest.raises(InputError) as err:
        read_sequence(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and field in message
    assert "expected" in message


def test_a_nrrd_sequence_of_ours_round_trips_through_pynrrd(tmp_path):
    """The reader and pynrrd's writer agree (the key/value pairs PLUS writes, as pynrrd
    writes them: ``key:=value``)."""
    import nrrd

    header = {
        "Seq_Frame0000_Timestamp": "1.25",
        "Seq_Frame0000_StylusToTrackerTransform": GOOD_T,
        "Seq_Frame0000_StylusToTrackerTransformStatus": "OK",
        "Seq_Frame0001_Timestamp": "1.5",
        "Seq_Frame0001_StylusToTrackerTransform": GOOD_T,
        "Seq_Frame0001_StylusToTrackerTransformStatus": "MISSING",
    }
    path = tmp_path / "two.igs.nrrd"
    nrrd.write(str(path), np.zeros((2, 2, 2), np.uint8), header)
    frames = read_sequence(path)
    assert [f.timestamp_s for f in frames] == [1.25, 1.5]
    assert [f.transforms["StylusToTrackerTransform"[:-9]][1] for f in frames] == ["OK", "MISSING"]


# ---- Slicer's .fcsv point lists ----------------------------------------------------------------

FCSV = """# Markups fiducial file version = 5.6
# CoordinateSystem = {system}
# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID
vtkMRMLMarkupsFiducialNode_0,{a},0,0,0,1,1,1,0,F1,,vtkMRMLScalarVolumeNode1
vtkMRMLMarkupsFiducialNode_1,{b},0,0,0,1,1,1,0,"F2, the spinous tip",,
"""


@pytest.mark.parametrize("system", ["LPS", "RAS", "1", "0"])
def test_fcsv_points_read_in_lps(tmp_path, system):
    points = {"F1": np.array([10.5, -20.25, 30.0]), "F2, the spinous tip": np.array([-1, 2, -3.5])}
    ras = system in ("RAS", "0")
    stored = {k: v * (np.array([-1.0, -1.0, 1.0]) if ras else 1.0) for k, v in points.items()}
    path = tmp_path / "f.fcsv"
    path.write_text(
        FCSV.format(
            system=system,
            a=",".join(map(repr, stored["F1"].tolist())),
            b=",".join(map(repr, stored["F2, the spinous tip"].tolist())),
        )
    )
    back = read_points(path)  # register's --fixed reads it so
    assert list(back) == list(points)
    for name, p in points.items():
        np.testing.assert_array_equal(back[name], p)


def test_fcsv_without_its_comment_lines_is_slicers_old_default(tmp_path):
    path = tmp_path / "old.fcsv"
    path.write_text("vtkMRMLMarkupsFiducialNode_0,1,2,3,0,0,0,1,1,1,0,F1,,\n")
    np.testing.assert_array_equal(read_points(path)["F1"], [-1.0, -2.0, 3.0])  # RAS -> LPS


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda t: t.replace("= LPS", "= IJK"), "CoordinateSystem"),
        (lambda t: t.replace("label,desc", "name,desc"), "columns"),
        (lambda t: t.replace("_0,10.5", "_0,ten"), "x"),
        (lambda t: t.replace(",F1,", ",,"), "label"),
        (lambda t: t.replace('"F2, the spinous tip"', "F1"), "label"),
        (lambda t: t.replace(",0,1,1,1,0,F1,,vtkMRMLScalarVolumeNode1", ""), "row"),
        (lambda t: "\n".join(x for x in t.splitlines() if x.startswith("#")), "points"),
        (lambda t: t.replace("_0,10.5", "_0,nan"), "x"),
        (lambda t: t.replace('"F2, the spinous tip"', '"F2\nthe spinous tip"'), "row"),
    ],
)
def test_bad_fcsv_files_are_refused_in_one_line(tmp_path, edit, field):
    good = FCSV.format(system="LPS", a="10.5,1,2", b="3,4,5")
    path = tmp_path / "bad.fcsv"
    path.write_text(edit(good))
    with pytest.raises(InputError) as err:
        read_points(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and f": {field}: expected" in message


def test_check_and_register_read_fcsv_as_they_read_the_csv(phantom_dir, tmp_path, capsys):
    from workflow.cli import main

    folder, _ = phantom_dir
    fixed = read_points(folder / "fiducials_ct.csv")
    lines = ["# CoordinateSystem = RAS"]
    for k, (name, p) in enumerate(fixed.items()):
        x, y, z = (-float(p[0]), -float(p[1]), float(p[2]))
        lines.append(f"vtkMRMLMarkupsFiducialNode_{k},{x!r},{y!r},{z!r},0,0,0,1,1,1,0,{name},,")
    fcsv = tmp_path / "fiducials_ct.fcsv"
    columns = "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,a\n"
    fcsv.write_text(columns + "\n".join(lines))
    assert main(["check", str(fcsv), str(NWIRE), str(CALIBRATION)]) == 0
    printed = capsys.readouterr().out
    assert printed.count(": ok") == 3  # the .fcsv read by the Slicer point-list reader
    from robot.transforms import pose_to_matrix, transform_points

    rng = np.random.default_rng(34)
    T = pose_to_matrix(np.array([12.0, -40.0, 900.0, 0.4, -0.2, 0.3]))  # mm, rad
    seen = transform_points(T, np.array(list(fixed.values()))) + rng.normal(0, 0.15, (8, 3))
    moving = tmp_path / "ref.csv"
    write_points(moving, dict(zip(fixed, seen, strict=True)))
    outs = {}
    for name, source in (("csv", folder / "fiducials_ct.csv"), ("fcsv", fcsv)):
        outs[name] = tmp_path / f"reg_{name}.json"
        code = main(
            ["register", "--fixed", str(source), "--moving", str(moving), "--out", str(outs[name])]
        )
        assert code == 0, capsys.readouterr().err
    a, b = (json.loads(p.read_text())["T_moving_fixed"] for p in outs.values())
    np.testing.assert_allclose(a, b, atol=1e-9)  # mm; the RAS round trip is exact in float


# ---- real PLUS files replay --------------------------------------------------------------------


@pytest.mark.slow  # three navigate processes
@pytest.mark.parametrize("name", [CALIBRATION.name, PROSTATE.name, NWIRE.name])
def test_real_plus_recordings_replay(world, tmp_path, name):
    out = tmp_path / "log"
    p = run_navigate(navigate_args(world, "--replay", str(DATA / name), "--out", str(out)))
    assert p.returncode == 0, p.stderr
    statuses = [json.loads(line) for line in (out / "status.jsonl").read_text().splitlines()]
    frames = read_sequence(DATA / name)
    assert max(s["frame"] for s in statuses) == len(frames)  # every frame was stepped through
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == len(frames)
    tools = {s["tools"]["Reference"]["state"] for s in statuses if s["frame"] > 0}
    if "ReferenceToTracker" in frames[0].transforms:
        assert "OK" in tools
    else:  # PLUS's ToolToTracker is no tool of ours: no reference, said so, not guessed
        assert {s["state"] for s in statuses if s["frame"] > 0} <= {"NO_REFERENCE", "STALE"}
    if name == NWIRE.name:  # the stylus PLUS marked INVALID throughout is never seen
        assert {s["tools"]["Stylus"]["state"] for s in statuses} <= {"MISSING", "STALE"}
