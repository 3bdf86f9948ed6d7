"""The accuracy study at scale: every screw a row with its status, the same rows whatever runs
the trials (this process, a local cluster, a real Dask scheduler with two workers, one of
which dies mid-study), rare-event figures, and the study's bad inputs."""

from __future__ import annotations

import csv
import os
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from navigation.registration.paired_points import RegistrationError
from workflow.cli import main
from workflow.cli.study import run_study
from workflow.study import evaluation
from workflow.study.engine import dask_processes, run_one_trial, world_for
from workflow.study.results import ARMS, STATUSES
from workflow.study.stats import placements_needed, wilson_half_width, wilson_interval


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(path.read_text().splitlines()))


def test_wilson_interval_reference_values():
    # Zero events in 12: the upper bound is z^2 / (n + z^2) (z = 1.95996).
    z2 = 1.959964**2
    low, high = wilson_interval(0, 12)
    assert low == 0.0 and high == pytest.approx(z2 / (12 + z2), rel=1e-5)
    # 4 of 12: Wilson's interval (13.81 %, 60.94 %), by hand from the score formula.
    low, high = wilson_interval(4, 12)
    assert (low, high) == (pytest.approx(0.13812, abs=1e-4), pytest.approx(0.60935, abs=1e-4))
    assert wilson_half_width(4 / 12, 12) == pytest.approx((high - low) / 2, rel=1e-9)


@pytest.mark.parametrize("p", [0.002, 0.03, 0.3])
def test_placements_needed_is_the_smallest_that_reaches_the_precision(p):
    n = placements_needed(p)
    assert wilson_half_width(p, n) <= 0.25 * p < wilson_half_width(p, n - 1)
    # With no event: the Wilson upper bound after n placements is just below 1 %.
    n0 = placements_needed(0.0)
    assert wilson_interval(0, n0)[1] <= 0.01 < wilson_interval(0, n0 - 1)[1]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Three trials of seed 1 with one phantom, in this process: the rows to match."""
    out = tmp_path_factory.mktemp("study") / "in-process"
    run_study(out, 3, 1, phantoms=1, workers=1, progress=lambda m: None)
    return (out / "screws.csv").read_text()


@pytest.mark.slow
def test_every_screw_is_a_row_with_a_status(reference, tmp_path):
    rows = list(csv.DictReader(reference.splitlines()))
    assert len(rows) == 3 * 12 * len(ARMS)
    assert {r["status"] for r in rows} <= set(STATUSES)
    keys = [(r["arm"], r["trial"], r["level"], r["side"]) for r in rows]
    assert len(set(keys)) == len(keys)
    for r in rows:
        assert (r["status"] == "placed") == (r["reason"] == "")


@pytest.mark.slow
def test_unplannable_and_refused_screws_are_rows_not_the_end(monkeypatch):
    case = world_for(1, 1)["cases"][0]  # the case the trials of seed 1 use
    # A pedicle the planner found no screw for: every arm reports it, with the reason.
    dropped = case.plans[3].name
    monkeypatch.setattr(case, "plans", [t for t in case.plans if t.name != dropped])
    monkeypatch.setattr(case, "unplannable", {dropped: "no room for the shortest screw"})
    rows = run_one_trial(1, 1, 0)
    mine = [r for r in rows if f"{r.level} {r.side}" == dropped]
    assert [r.status for r in mine] == ["unplannable"] * 3
    assert mine[0].reason == "no room for the shortest screw"
    assert len(rows) == 12 * 3 and sum(r.status == "placed" for r in rows) >= 30

    # A registration the checks refuse: the trial's screws are refused-by-check, not lost.
    def refuse(*_args, **_kwargs):
        raise RegistrationError("FRE 2.10 mm beyond the bound 0.93 mm")

    monkeypatch.setattr(evaluation, "register_trial", refuse)
    rows = run_one_trial(1, 1, 1)
    assert {r.status for r in rows if f"{r.level} {r.side}" != dropped} == {"refused-by-check"}
    assert "FRE 2.10 mm" in rows[0].reason


@pytest.mark.slow
def test_placement_beyond_the_limits_is_refused_by_limits(tmp_path):
    from workflow.study.engine import trial_seed
    from workflow.study.world import robot_case

    w = world_for(1, 1)
    robot = robot_case(w["nominal"], trial_seed(1, 0), w["poses"], tmp_path)
    # The holding arm left 60 mm and 40 deg off: the robot cannot reach most trajectories.
    rows = evaluation.run_trial(
        0, w["nominal"], w["cases"][0], robot, seed=5, placement_mm=60.0, placement_deg=40.0
    )
    assert "refused-by-limits" in {r.status for r in rows}
    assert all(np.isnan(r.tip_error_mm) for r in rows if r.status != "placed")


@pytest.mark.slow
def test_output_folder_that_exists_is_refused_unless_overwrite(reference, tmp_path, capsys):
    out = tmp_path / "ev"
    out.mkdir()
    (out / "keep.txt").write_text("a previous study")
    args = ["evaluate", "--trials", "1", "--phantoms", "1", "--workers", "1", "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "no marker" in err and len(err.strip().splitlines()) == 1
    # Issue 19: --overwrite never deletes what the study did not write (a user's file).
    assert main([*args, "--overwrite"]) == 2
    assert (out / "keep.txt").exists() and not (out / "screws.csv").exists()
    (out / "keep.txt").unlink()
    assert main(args) == 0  # an empty folder is used
    assert main(args) == 2 and "--overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0  # a previous study of its own: replaced
    assert (out / "screws.csv").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ev"]  # no temporary folder left behind


def test_unreachable_scheduler_is_one_line_within_ten_seconds(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens there once closed
    t0 = time.monotonic()
    out = tmp_path / "ev"
    code = main(
        ["evaluate", "--trials", "1", "--scheduler", f"tcp://127.0.0.1:{port}", "--out", str(out)]
    )
    assert code == 2 and time.monotonic() - t0 < 10.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scheduler" in err[0] and not out.exists()
    assert main(["evaluate", "--scheduler", "no such address", "--out", str(out)]) == 2


def test_a_scheduler_address_that_answers_http_is_refused_within_ten_seconds(tmp_path, capsys):
    """Issue 19: Dask's own connect waited minutes on a server that is not a scheduler."""
    import http.server
    import threading

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        port = server.server_address[1]
        out = tmp_path / "ev"
        t0 = time.monotonic()
        code = main(
            [
                "evaluate",
                "--trials",
                "1",
                "--scheduler",
                f"tcp://127.0.0.1:{port}",
                "--out",
                str(out),
            ]
        )
        assert code == 2 and time.monotonic() - t0 < 10.0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "not a Dask scheduler" in err[0] and not out.exists()
    finally:
        server.shutdown()
        server.server_close()


@pytest.fixture
def users_dask():
    """Dask's default ports (scheduler 8786, dashboard 8787) taken, as a user's own Dask takes
    them; a port another program holds already is the same condition. The only fixed ports
    the tests bind: to show that the product binds none."""
    held = []
    for port in (8786, 8787):
        s = socket.socket()
        try:
            s.bind(("127.0.0.1", port))
            s.listen(1)
            held.append(s)
        except OSError:
            s.close()
    yield
    for s in held:
        s.close()


@pytest.fixture
def cluster(users_dask):
    """A real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1."""
    with dask_processes(2) as (address, workers):
        yield address, workers


@pytest.mark.slow
def test_a_real_cluster_gives_the_same_rows_even_when_a_worker_dies(reference, cluster, tmp_path):
    """A real scheduler and two workers, one killed as soon as the first trial is in: its
    trial is re-run on the other, and the rows are the in-process study's."""
    address, workers = cluster
    killed = []

    def kill_one(done: int, total: int) -> None:
        if not killed:
            os.killpg(workers[0].pid, signal.SIGKILL)
            killed.append(done)

    out = tmp_path / "cluster-killed"
    study = run_study(
        out, 3, 1, phantoms=1, scheduler=address, progress=lambda m: None, on_trial=kill_one
    )
    assert study["meta"]["engine"] == "dask scheduler"  # its workers counted at the end: one
    assert killed and workers[0].wait(timeout=10) != 0
    assert (out / "screws.csv").read_text() == reference


@pytest.mark.slow
@pytest.mark.parametrize("seed", [9])
def test_studies_of_other_seeds_complete(seed, tmp_path):
    """A study on a phantom no other test builds (seed 9's, 900) completes. One seed: each
    costs ~30 CPU-s (its phantom built and planned); the phantom's own tests vary the seed."""
    out = tmp_path / "ev"
    study = run_study(out, 1, seed, phantoms=1, workers=1, progress=lambda m: None)
    rows = _rows(out / "screws.csv")
    assert len(rows) == 12 * 3
    counts = {k: sum(study["arms"][a]["status"][k] for a in ARMS) for k in STATUSES}
    assert sum(counts.values()) == len(rows) and counts["placed"] > 0


@pytest.mark.slow
def test_local_cluster_of_two_workers_gives_the_same_rows(reference, users_dask, tmp_path):
    """Beside a user's own Dask (ports 8786 and 8787 taken): Dask's warning that a port is in
    use would fail the test (warnings are errors)."""
    out = tmp_path / "local"
    study = run_study(out, 3, 1, phantoms=1, workers=2, progress=lambda m: None)
    assert study["meta"]["engine"] == "dask local cluster" and study["meta"]["workers"] == 2
    assert (out / "screws.csv").read_text() == reference
    assert len(_rows(out / "screws.csv")) == 3 * 12 * 3


def test_a_refusal_reason_is_kept_whole_on_one_line():
    """A long reason (a limit's numbers at its end) reaches screws.csv whole: cut at a fixed
    width it lost the figures ("reasons cut mid-number")."""
    from robot.errors import LimitError
    from workflow.study.results import refused_row

    reason = "tube orientation " + "beyond the limit, " * 12 + "\n  beta 23.417 deg > 20.000 deg"
    row = refused_row("calibrated", 0, "L3 left", LimitError(reason, []))
    assert row.status == "refused-by-limits" and "\n" not in row.reason
    assert row.reason.endswith("beta 23.417 deg > 20.000 deg") and len(row.reason) > 200


def test_each_error_source_has_its_own_stream():
    """One named stream per error source (SeedSequence.spawn): the as-built robot's errors,
    the laser session and the optical tracker's field of the same trial are uncorrelated over
    300 trial seeds (they were the same draws: every one default_rng(trial seed)), and drawing
    more from one source, or none, leaves the others' draws unchanged."""
    from phantoms.as_built import make_as_built
    from phantoms.error_sources import TrackerErrorModel
    from phantoms.streams import ErrorStreams
    from robot.default import default_robot

    nominal = default_robot()
    robot, laser, field = [], [], []
    for s in range(300):
        seed = 10_000 + s
        as_built = make_as_built(nominal, ErrorStreams.seed_of(seed, "robot"))
        robot.append(as_built.truth.params.base_joints[0, 0] - nominal.params.base_joints[0, 0])
        laser.append(np.random.default_rng(ErrorStreams.seed_of(seed, "laser")).normal())
        field.append(TrackerErrorModel.sample(ErrorStreams.from_seed(seed).tracker).phases[0])
    corr = np.corrcoef([robot, laser, field])
    assert np.abs(corr[np.triu_indices(3, 1)]).max() < 0.2  # |r| of 300 independent: < 0.2
    a, b = ErrorStreams.from_seed(3), ErrorStreams.from_seed(3)
    a.registration.normal(size=1000)  # one source draws more (or a source is added)...
    assert a.tracking.normal() == b.tracking.normal()  # ...the others are unchanged
    # New sources go at the end (imaging was added after camera_rig), so the earlier sources
    # keep the streams they had with ten: their spawn keys do not depend on the count.
    earlier = ("robot", "laser", "tracker", "room", "registration", "setup", "tools")
    earlier += ("tracking", "drilling", "camera_rig")
    assert ErrorStreams.names()[: len(earlier)] == earlier
    with_ten = np.random.SeedSequence(3).spawn(len(earlier))[1]
    assert ErrorStreams.seed_of(3, "laser") == int(with_ten.generate_state(1, np.uint32)[0])
    assert ErrorStreams.seed_of(3, "robot") != ErrorStreams.seed_of(3, "laser")


@pytest.mark.parametrize("value", ["0", "-0.5", "6", "nan", "half"])
def test_a_planning_margin_out_of_range_is_one_line(value, tmp_path, capsys):
    code = main(["evaluate", "--margin-mm", value, "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--margin-mm" in err[0]
    assert not (tmp_path / "ev").exists()
