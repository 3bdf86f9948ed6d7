"""Issue 34 (9): the product's files against 3D Slicer's own readers and writers (slicer-core,
in a venv of its own: :mod:`slicer_env`). Recordings (``navigate --record``) and PLUS's own
files load in Slicer's Sequences reader; the plan and point lists the product exports load in
Slicer's markups reader; point lists Slicer's writers save register as the originals do."""

from __future__ import annotations

import json
import socket
import threading
from pathlib import Path

import numpy as np
import pytest
import slicer_env
from live_helpers import navigate_args, run_navigate

from navigation.formats.plus import read_sequence
from navigation.formats.points import read_points, write_points
from robot.transforms import pose_to_matrix, transform_points

DATA = Path(__file__).resolve().parent / "data" / "plus"
F_RAS_LPS = np.array([-1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def slicer():
    """Slicer's interpreter (created on first use); skipped, saying why, when the index has
    no slicer-core."""
    exe, why = slicer_env.ensure()
    if exe is None:
        pytest.skip(why)
    return slicer_env.run_slicer


@pytest.fixture(scope="module")
def world(live_world):
    return live_world


class BurstTracker:
    """A tracker server that sends its frames three at a time in one write (as a tracker
    behind a busy network or a PLUS server catching up does), each frame with its own
    tracker time stamp 1/60 s apart: Reference, Stylus and RobotMarker."""

    def __init__(self, bursts: int = 40) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.bursts = bursts
        self.sent: list[float] = []
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _frame(self, k: int) -> bytes:
        from navigation.formats.igtl import transform_message

        stamp = 5000.0 + k / 60.0
        self.sent.append(stamp)
        poses = {
            "ReferenceToTracker": pose_to_matrix(np.array([10.0, -20.0, 1400.0, 0.1, 0.2, 0.3])),
            "StylusToTracker": pose_to_matrix(np.array([40.0 + 0.5 * k, 0.0, 1350.0, 0.0, 0.4, 0])),
            "RobotMarkerToTracker": pose_to_matrix(np.array([-80.0, 30.0, 1300.0, 0.2, 0, 0.1])),
        }
        return b"".join(transform_message(n, T, stamp) for n, T in poses.items())

    def _run(self) -> None:
        conn, _ = self.listener.accept()
        with conn:
            for b in range(self.bursts):
                conn.sendall(b"".join(self._frame(3 * b + i) for i in range(3)))
                if self.done.wait(0.05):  # the tracker's own pace, 20 bursts a second
                    break
            self.done.wait(10)

    def close(self) -> None:
        self.done.set()
        self.thread.join(15)
        self.listener.close()


@pytest.fixture(scope="module")
def recording(world, tmp_path_factory):
    """``navigate --record`` of a session whose tracker sends frames in bursts."""
    folder = tmp_path_factory.mktemp("recording")
    tracker = BurstTracker()
    try:
        args = navigate_args(
            world,
            "--tracker", f"127.0.0.1:{tracker.port}",
            "--serve", "127.0.0.1:0",
            "--seconds", "4",
            "--out", str(folder / "log"),
            "--record", str(folder / "session.igs.mha"),
        )  # fmt: skip
        p = run_navigate(args)
    finally:
        tracker.close()
    assert p.returncode == 0, p.stderr
    return folder / "session.igs.mha", tracker.sent


@pytest.mark.slow
def test_recordings_load_in_slicers_sequences_reader_as_written(slicer, recording):
    path, _ = recording
    ours = read_sequence(path)
    assert len(ours) >= 30  # the session saw most of the 120 frames sent
    [got] = slicer([{"op": "read_sequence", "path": str(path)}])
    assert got["ok"] and got["index_name"] == "time" and got["n"] >= 1
    first = next(iter(ours[0].transforms))
    assert got["source"] == first  # Slicer names the sequence by the transform
    # Each frame Slicer kept is one of ours (its index is our time stamp to the ms, as
    # Slicer rounds it); the pose is ours as written (full precision, mm).
    by_stamp = {f"{f.timestamp_s:.3f}": f.transforms[first][0] for f in ours}
    for index, matrix in zip(got["index"], got["matrices"], strict=True):
        np.testing.assert_allclose(np.reshape(matrix, (4, 4)), by_stamp[index], atol=1e-9)


@pytest.mark.slow
def test_every_recorded_frame_is_one_slicer_frame(slicer, recording):
    """One Slicer frame per tracker frame: distinct time stamps, the tracker's (PLUS's
    Timestamp), so the Sequences reader merges none (the issue's 238 of 240)."""
    path, sent = recording
    ours = read_sequence(path)
    [got] = slicer([{"op": "read_sequence", "path": str(path)}])
    assert got["n"] == len(ours)
    stamps = [f.timestamp_s for f in ours]
    assert len(set(np.round(stamps, 3))) == len(stamps)
    assert set(np.round(stamps, 6)) <= set(np.round(sent, 6))  # the tracker's own stamps


@pytest.mark.slow
def test_plus_files_load_in_slicer_and_slicers_own_sequences_replay(slicer, tmp_path):
    """Slicer's reader on PLUS's own recordings gives every frame (the reference the check
    above holds ours to), and a sequence Slicer's writer saved (``.seq.mha``) reads back
    in the product as the same poses (to Slicer's six significant digits)."""
    files = ["ReferenceToRASCalibration.igs.mha", "Prostate10_tracker.igs.mha"]
    saved = tmp_path / "FromSlicer.seq.mha"
    jobs = [{"op": "read_sequence", "path": str(DATA / name)} for name in files]
    jobs.append({"op": "write_sequence", "path": str(DATA / files[0]), "out": str(saved)})
    *reads, wrote = slicer(jobs)
    for name, got in zip(files, reads, strict=True):
        ours = read_sequence(DATA / name)
        assert got["ok"] and got["n"] == len(ours), name
        first = next(iter(ours[0].transforms))
        for f, matrix in zip(ours, got["matrices"], strict=True):
            np.testing.assert_allclose(np.reshape(matrix, (4, 4)), f.transforms[first][0])
    assert wrote["ok"]
    back = read_sequence(saved)
    original = read_sequence(DATA / files[0])
    assert len(back) == len(original)
    for a, b in zip(original, back, strict=True):
        assert b.timestamp_s == pytest.approx(a.timestamp_s, abs=5e-4)  # s, Slicer's ms
        T_a, T_b = a.transforms["ReferenceToTracker"][0], b.transforms["ReferenceToTracker"][0]
        np.testing.assert_allclose(T_b[:3, :3], T_a[:3, :3], atol=1e-5)
        np.testing.assert_allclose(T_b[:3, 3], T_a[:3, 3], atol=0.01)  # mm


@pytest.mark.slow
@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_the_products_slicer_exports_load_in_slicers_markups_reader(
    slicer, world, tmp_path, system
):
    from navigation.formats.plan import load_plan
    from navigation.formats.slicer import save_markups, save_point_markups

    plan = load_plan(world / "plan.json")
    lines = save_markups(plan, tmp_path / "plan.mrk.json", system)
    fiducials = {f"F{k}": np.array([10.0 * k, -5.0 * k, 2.5 * k + 1]) for k in range(1, 5)}
    points = save_point_markups(fiducials, tmp_path / "fiducials.mrk.json", system)
    got_lines, got_points = slicer(
        [{"op": "read_markups", "path": str(lines)}, {"op": "read_markups", "path": str(points)}]
    )
    assert got_lines["types"] == ["Line"] * len(plan)
    for t, node in zip(plan, got_lines["nodes"], strict=True):
        assert node["class"] == "vtkMRMLMarkupsLineNode" and node["name"] == t.name
        ras = np.array([p["ras"] for p in node["points"]])  # Slicer's world is RAS
        np.testing.assert_allclose(ras * F_RAS_LPS, [t.entry_ct, t.target_ct], atol=1e-9)
    [node] = got_points["nodes"]
    assert node["class"] == "vtkMRMLMarkupsFiducialNode"
    assert [p["label"] for p in node["points"]] == list(fiducials)
    for p in node["points"]:
        np.testing.assert_allclose(np.array(p["ras"]) * F_RAS_LPS, fiducials[p["label"]])


@pytest.mark.slow
def test_point_lists_slicers_writers_save_register_as_the_originals(slicer, phantom_dir, tmp_path):
    """The phantom's fiducials placed in Slicer and saved by Slicer (``.mrk.json``, ``.fcsv``)
    register to the same T_ref_ct as the product's own CSV of them."""
    from workflow.cli import main

    folder, _ = phantom_dir
    fixed_csv = folder / "fiducials_ct.csv"
    fixed = read_points(fixed_csv)
    rng = np.random.default_rng(34)
    T = pose_to_matrix(np.array([12.0, -40.0, 900.0, 0.4, -0.2, 0.3]))  # mm, rad
    seen = transform_points(T, np.array(list(fixed.values()))) + rng.normal(0, 0.15, (8, 3))
    moving = write_points(tmp_path / "ref.csv", dict(zip(fixed, seen, strict=True)))
    files = {"mrk.json": tmp_path / "from_slicer.mrk.json", "fcsv": tmp_path / "from_slicer.fcsv"}
    ras = {name: (p * F_RAS_LPS).tolist() for name, p in fixed.items()}
    [wrote] = slicer(
        [{"op": "write_points", "points": ras, "json": str(files["mrk.json"]),
          "fcsv": str(files["fcsv"])}]
    )  # fmt: skip
    assert wrote == {"json": True, "fcsv": True}
    registrations = {}
    for name, source in {"csv": fixed_csv, **files}.items():
        out = tmp_path / f"reg_{name.replace('.', '_')}.json"
        assert main(["register", "--fixed", str(source), "--moving", str(moving), "--out",
                     str(out)]) == 0, name  # fmt: skip
        registrations[name] = json.loads(out.read_text())
    reference = np.array(registrations["csv"]["T_moving_fixed"])
    for name in files:
        T_got = np.array(registrations[name]["T_moving_fixed"])
        # Slicer's writers keep about 6 significant digits in .fcsv, all in .mrk.json.
        np.testing.assert_allclose(T_got[:3, 3], reference[:3, 3], atol=1e-3)  # mm
        np.testing.assert_allclose(T_got[:3, :3], reference[:3, :3], atol=1e-6)
        assert registrations[name]["fre_mm"] == pytest.approx(
            registrations["csv"]["fre_mm"], abs=1e-3
        )
