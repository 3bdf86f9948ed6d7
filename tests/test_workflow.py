"""The workflow end to end: demo, evaluation, meshcat review (rendered in real Chromium)."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from PIL import Image

from calib_helpers import slicer_schema_path
from workflow.cli import main

pytestmark = pytest.mark.slow  # end to end: the demo, a study, the browser, the live server
SCHEMA = slicer_schema_path()
CHROMIUM = shutil.which("chromium")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_a_killed_demo_leaves_the_previous_complete_output(demo, tmp_path):
    """Issue 19: the demo wrote straight into --out; killed half way, it left seed 2's robot
    beside seed 1's plan. It builds in a temporary sibling now, swapped in when complete."""
    out = tmp_path / "demo"
    shutil.copytree(demo, out)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "workflow.cli",
            "demo",
            "--out",
            str(out),
            "--seed",
            "2",
            "--overwrite",
        ],
        cwd=Path(__file__).resolve().parents[1],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # until it has written part of its new output
        if any(p.name == "robot.json" for p in tmp_path.glob(".demo.spine-nav-*/*")):
            break
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # the previous complete output, nothing of seed 2 mixed in
    assert main(["check", str(out)]) == 0


def test_demo_writes_the_whole_workflow(demo):
    for name in (
        "report.md",
        "screws.csv",
        "plan.json",
        "plan.mrk.json",
        "review.html",
        "registration.json",
        "calibrated_robot.json",
        "calibration/report.md",
        "calibration/translation_error.png",
        "review_data.json",
        "pointer.json",
        "live/status.jsonl",
        "live/events.jsonl",
        "live/trace.png",
    ):
        assert (demo / name).exists(), name
    rows = list(csv.DictReader((demo / "screws.csv").read_text().splitlines()))
    assert len(rows) == 12 and {r["level"] for r in rows} == {f"L{i}" for i in range(1, 7)}
    placed = [r for r in rows if r["status"] == "placed"]
    assert len(placed) >= 10
    assert all(r["grade"] in "AB" for r in placed)
    assert np.mean([float(r["tip_error_mm"]) for r in placed]) < 0.5  # mm
    jsonschema.validate(
        json.loads((demo / "plan.mrk.json").read_text()), json.loads(SCHEMA.read_text())
    )
    report = (demo / "report.md").read_text()
    assert "## Calibration" in report and "Grade A" in report
    # The rank against the model's own parameter count, as the calibration report states it.
    calibration = (demo / "calibration" / "report.md").read_text()
    rank, of = re.search(r"identifiable rank: (\d+) of (\d+) parameters", calibration).groups()
    assert f"rank {rank} of {of}," in report and "/48" not in report
    # Planned and achieved margins side by side, in the report and in screws.csv.
    assert "margin mm, planned / achieved" in report
    assert all(float(r["planned_margin_mm"]) >= float(r["required_margin_mm"]) for r in placed)
    # The live session (tracker-sim and navigate over OpenIGTLink) ran and is in the report.
    assert "## Live navigation (OpenIGTLink)" in report and "live/trace.png" in report
    live = json.loads((demo / "live" / "summary.json").read_text())
    assert live["frames"] > 200 and live["statuses_by_state"].get("OK", 0) > 0
    assert live["corrections"] >= 1  # the scripted tube stopped off the plan first
    html = (demo / "review.html").read_text()
    assert html.startswith("<!DOCTYPE html>") or "<html" in html[:200]


def test_demo_ends_with_the_post_operative_c_arm_check(demo, tmp_path, capsys):
    # As the seed's experiment did: AP and lateral shots of the placed screws, each screw
    # measured on them; every placed screw measured within 0.5 mm of where it truly went, every
    # screw not placed absent.
    report = (demo / "report.md").read_text()
    assert "## Post-operative check (C-arm)" in report and "postop/ap_check.png" in report
    lines = (demo / "screws.csv").read_text().splitlines()
    rows = {r["level"] + " " + r["side"]: r for r in csv.DictReader(lines)}
    check = json.loads((demo / "postop" / "postop.json").read_text())
    review = {r["name"]: r for r in json.loads((demo / "review_data.json").read_text())["screws"]}
    for screw in check["screws"]:
        if rows[screw["name"]]["status"] != "placed":
            assert screw["status"] == "absent", screw["name"]
            continue
        truth = review[screw["name"]]
        head = np.array(truth["entry_mm"])
        tip = head + truth["length_mm"] * np.array(truth["axis"])
        assert np.linalg.norm(np.array(screw["head_mm"]) - head) < 0.5, screw["name"]
        assert np.linalg.norm(np.array(screw["tip_mm"]) - tip) < 0.5, screw["name"]
        assert screw["on_plan"]
    assert main(["check", *(str(demo / "postop" / n) for n in ("postop.json", "ap.json"))]) == 0
    # The user's own run of the check on the demo's files gives the same measurement.
    out = tmp_path / "check.json"
    args = ["postop", "--ct", str(demo / "postop" / "ct.nii.gz"), "--plan", str(demo / "plan.json")]
    args += ["--shots", str(demo / "postop" / "ap.png"), str(demo / "postop" / "lateral.png")]
    args += ["--registration", str(demo / "registration.json"), "--out", str(out)]
    assert main(args) == 0
    again = json.loads(out.read_text())["screws"]
    for a, b in zip(check["screws"], again, strict=True):
        assert a["status"] == b["status"]
        # The files hold the CT's affine in float32 and the registration and plan as written:
        # inputs a few nanometres from the demo's own, which move the fits' stopping points by
        # some 10 um. 50 um is twice that, and a tenth of the check's own error against the
        # truth (0.09-0.11 mm median, bench_postop): a different pipeline (another shot, no
        # registration, another plan) moves the result by far more.
        if a["status"] == "measured":
            assert np.allclose(a["head_mm"], b["head_mm"], atol=0.05)
            assert np.allclose(a["tip_mm"], b["tip_mm"], atol=0.05)
    capsys.readouterr()


def test_demo_registers_pre_operative_tracked_shots(demo, capsys):
    """Issue 35: before any screw, the demo calibrates its tracked C-arm on the bead phantom,
    takes a tracked AP and lateral (P from the calibration and the tracker) and registers the
    CT to them with register --fluoro, beside the fiducial registration: both within 1 mm of
    the truth at the middle level's planned screws, through files the user can check."""
    from navigation.formats.plan import load_plan
    from navigation.formats.registration import read_registration_file
    from robot.transforms import transform_points

    preop = demo / "preop"
    names = ("carm_calibration.json", "beads.json", "ap.json", "lateral.json", "registration.json")
    assert main(["check", *(str(preop / n) for n in names)]) == 0
    log = (preop / "log.txt").read_text()
    assert (
        "$ spine-nav carm-calibrate" in log and "$ spine-nav register --ct preop/ct.nii.gz" in log
    )
    data = json.loads((preop / "registration.json").read_text())
    assert data["method"] == "2d3d" and data["shots"] == ["preop/ap.png", "preop/lateral.png"]
    truth, _, _ = read_registration_file(preop / "patient_pose_truth.json")
    targets = np.array(
        [p for t in load_plan(preop / "targets.json") for p in (t.entry_ct, t.tip_ct)]
    )
    for path in (preop / "registration.json", demo / "registration.json"):
        T, _, _ = read_registration_file(path)
        error = transform_points(T, targets) - transform_points(truth, targets)
        assert np.linalg.norm(error, axis=1).max() < 1.0, path  # mm
    report = (demo / "report.md").read_text()
    assert "## Pre-operative C-arm (2D/3D registration)" in report
    capsys.readouterr()


def test_evaluate_three_arms(tmp_path, capsys):
    """The command's outputs, in this process (``--workers 1``): a local cluster's rows are
    the same (test_study's local and real clusters); run alone, this test took 88.6 CPU-s with
    one (the default for two trials on two cores) and 40.8 without."""
    out = tmp_path / "ev"
    args = ["evaluate", "--trials", "2", "--phantoms", "1", "--workers", "1", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "nominal" in text and "corrected" in text
    rows = list(csv.DictReader((out / "screws.csv").read_text().splitlines()))
    assert len(rows) == 2 * 12 * 3
    need = {
        "arm",
        "trial",
        "level",
        "side",
        "entry_error_mm",
        "tip_error_mm",
        "angle_error_deg",
        "breach_mm",
        "grade",
    }
    assert need <= set(rows[0])
    assert {r["arm"] for r in rows} == {"nominal", "calibrated", "corrected"}
    summary = json.loads((out / "summary.json").read_text())["arms"]
    assert (
        summary["calibrated"]["tip_error_mm"]["mean"] < summary["nominal"]["tip_error_mm"]["mean"]
    )
    for name in ("report.md", "report.html", "errors_by_arm.png", "errors_by_level_and_tilt.png"):
        assert (out / name).exists()
    assert "94-98 %" in (out / "report.md").read_text()


def test_bad_inputs_of_the_workflow_commands(tmp_path, capsys):
    assert main(["evaluate", "--trials", "0", "--out", str(tmp_path / "e")]) == 2
    assert "--trials" in capsys.readouterr().err
    assert main(["review", "--data", str(tmp_path / "missing.json"), "--html", "x.html"]) == 2
    (tmp_path / "bad.json").write_text(json.dumps({"format": "review-data/1"}))
    assert main(["review", "--data", str(tmp_path / "bad.json"), "--html", "x.html"]) == 2
    assert "phantom_folder" in capsys.readouterr().err


def screenshot(html: Path, png: Path) -> np.ndarray:
    profile = tempfile.mkdtemp()
    subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--enable-unsafe-swiftshader",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={profile}",
            "--window-size=1200,900",
            "--virtual-time-budget=10000",
            f"--screenshot={png}",
            html.as_uri(),
        ],
        capture_output=True,
        timeout=120,
        check=False,
    )
    shutil.rmtree(profile, ignore_errors=True)
    return np.asarray(Image.open(png).convert("RGB")).astype(int)


def seen(png: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What a person sees: screw pixels (the grade-A green, any shade) and bone pixels (the
    bone's beige, lit or shaded; not the blue background, not the white label)."""
    r, g, b = png[..., 0], png[..., 1], png[..., 2]
    screw = (g > r + 40) & (g > b + 20)
    bone = (r > 120) & (g > 110) & (r > b + 15) & (r >= g - 5)
    return screw, bone


@pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"),
    reason="Debian's chromium is not installed (make venv installs it as root)",
)
def test_review_shows_bone_and_screws_in_chromium(demo, tmp_path):
    from workflow.formats import load_review_data
    from workflow.review.scene import write_html

    assert CHROMIUM is not None, "CI must have chromium (Makefile system-deps)"
    data = load_review_data(demo / "review_data.json")
    first = next(s for s in data["screws"] if s["grade"] == "A")
    name = first["name"]
    shots = {}
    for key, kwargs in {
        "overview": {},
        "axis": {"screw": name, "view": "axis"},
        "side": {"screw": name, "view": "side"},
        "axis-no-bone": {"screw": name, "view": "axis", "show_bone": False},
    }.items():
        html = write_html(data, tmp_path / f"{key}.html", **kwargs)
        shots[key] = screenshot(html, tmp_path / f"{key}.png")
        assert shots[key].shape == (900, 1200, 3)
    h, w = 900, 1200
    for key in ("overview", "axis", "side"):
        screw, bone = seen(shots[key])
        assert bone.mean() > 0.03, key  # the vertebrae fill the view, not a corner of it
        assert screw.mean() > 0.001, key  # the screws are visible against them
    for key in ("axis", "side"):  # a screw's view is centred on the screw
        ys, xs = np.nonzero(seen(shots[key])[0])
        assert abs(xs.mean() / w - 0.5) < 0.15 and abs(ys.mean() / h - 0.5) < 0.15, key
        assert seen(shots[key])[0].mean() > 0.003, key
    # Down the axis, the pedicle's cut ring of bone surrounds the screw (a grade-A screw):
    # bone pixels just outside the screw's disk on all four sides.
    screw, bone = seen(shots["axis"])
    ys, xs = np.nonzero(screw)
    cy, cx, radius = int(ys.mean()), int(xs.mean()), np.sqrt(screw.sum() / np.pi)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        steps = np.arange(int(1.05 * radius), int(1.35 * radius) + 1)
        assert bone[cy + dy * steps, cx + dx * steps].any(), (dy, dx)
    # Without the bone, the bone pixels go: they were the vertebra's, not the background's.
    assert seen(shots["axis-no-bone"])[1].mean() < 0.2 * seen(shots["axis"])[1].mean()
    # The grade and margin are in the view: the label panel (near-white) in the upper left.
    panel = (shots["axis"][:150, :600] > 235).all(axis=2)
    assert panel.mean() > 0.2


def listening_addresses(port: int) -> set[str]:
    """IPv4/IPv6 addresses with a listening TCP socket on a port (from /proc/net/tcp*)."""
    out = set()
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state != "0A" or int(p, 16) != port:
                continue
            if len(addr) == 8:
                out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
            else:
                out.add("::" if int(addr, 16) == 0 else addr)
    return out


@pytest.mark.parametrize("inherited", ["default", "ignored"])
def test_serve_listens_on_loopback_only_and_stops_on_ctrl_c(demo, inherited):
    """Ctrl-C stops the viewer, also when the launcher left SIGINT ignored (nohup and some
    process managers do; Python then raises no KeyboardInterrupt)."""
    first = json.loads((demo / "review_data.json").read_text())["screws"][0]["name"]
    disposition = signal.SIG_IGN if inherited == "ignored" else signal.SIG_DFL
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "workflow.cli",
            "review",
            "--data",
            str(demo / "review_data.json"),
            "--serve",
            "--screw",
            first,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, disposition),
    )
    try:
        line = ""
        deadline = time.monotonic() + 180  # a liveness guard (a slow, busy machine: 60 s seen)
        while "meshcat review at" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
        assert "127.0.0.1" in line
        port = int(line.split("127.0.0.1:")[1].split("/")[0])
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
        addresses = listening_addresses(port)
        assert addresses and addresses <= {"127.0.0.1"}, addresses
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=90)  # waits and closes the pipes
    assert proc.returncode == 0
    time.sleep(0.5)
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=2).close()


def test_a_moved_demo_output_reviews_from_another_folder(demo, tmp_path, monkeypatch):
    import shutil

    moved = tmp_path / "copied" / "elsewhere"
    shutil.copytree(demo, moved)
    data = json.loads((moved / "review_data.json").read_text())
    assert not Path(data["phantom_folder"]).is_absolute() and not Path(data["robot"]).is_absolute()
    third = tmp_path / "third"
    third.mkdir()
    monkeypatch.chdir(third)
    out = third / "review.html"
    assert main(["review", "--data", str(moved / "review_data.json"), "--html", str(out)]) == 0
    assert out.stat().st_size > 100_000
    # The phantom part is small: decimated display meshes, not the full surfaces.
    size = sum(p.stat().st_size for p in (moved / "phantom").iterdir())
    assert size < 8_000_000


def test_review_views_need_the_right_options(demo, tmp_path, capsys):
    data = str(demo / "review_data.json")
    out = str(tmp_path / "r.html")
    assert main(["review", "--data", data, "--html", out, "--view", "axis"]) == 2
    assert "--screw" in capsys.readouterr().err
    name = json.loads((demo / "review_data.json").read_text())["screws"][0]["name"]
    args = ["review", "--data", data, "--html", out, "--screw", name]
    assert main([*args, "--view", "overview"]) == 2
    assert main([*args, "--view", "side"]) == 0 and (tmp_path / "r.html").exists()
    assert main(["review", "--data", data, "--html", out, "--no-robot"]) == 0


def test_a_grade_a_screw_under_the_required_margin_says_why():
    """Grade A counts breaches; a screw that keeps less than the required margin is still A,
    and the report says so and why (the placement's error), not a bare A."""
    from workflow.demo.report import _grade

    row = {"grade": "A", "margin_mm": 0.62, "required_margin_mm": 1.0, "planned_margin_mm": 1.21}
    text = _grade(row)
    assert text.startswith("A (no breach; 0.62 mm") and "required 1.0 mm" in text
    assert "planned 1.21" in text
    assert _grade({**row, "margin_mm": 1.3}) == "A"
    assert _grade({**row, "grade": "B", "margin_mm": -0.5}) == "B"
