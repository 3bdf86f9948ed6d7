"""Issue 19: a fault-injection suite that drives every command as a hostile tester would.

Each command starts from a valid invocation on files written as devices and the product write
them; each probe breaks one thing: an option value (generated from the parser itself: NaN, inf,
text, an empty value, beyond its stated range), an input file (missing, a folder, a FIFO,
empty, binary, cut short, bytes flipped, not UTF-8, nested 100,000 deep, another format's file),
an output (an input, a FIFO, a device, an existing folder, the current folder, a folder of the
user's files) or an option where it cannot apply. Every probe must exit 2 or 3 with one line
on stderr, no traceback, and write nothing (the session folder is compared before and after).
The class sizes are printed (``pytest -s``) and quoted in the README's safety section.
"""

from __future__ import annotations

import json
import os
import signal
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from guide_helpers import guide_inputs, planned_scene
from robot.transforms import pose_to_matrix
from workflow.cli import build_parser, main

T_REF_CT = pose_to_matrix(np.array([0, -30, -120, 0.05, -0.1, 0.2]))
PROBE_SECONDS = 60  # a probe that hangs (a FIFO read, a scheduler that never answers) fails
SIZES: Counter = Counter()


@pytest.fixture(scope="module")
def session(phantom_dir, robot, tmp_path_factory):
    """Valid inputs of every command, and the valid invocation of each."""
    from navigation.formats.ndi import write_ndi_poses
    from navigation.formats.points import read_points, write_points
    from workflow.formats import write_review_data

    phantom, _ = phantom_dir
    folder = tmp_path_factory.mktemp("hostile")
    inputs = folder / "in"
    inputs.mkdir()
    out = folder / "out"
    out.mkdir()
    scene = planned_scene(phantom, robot, inputs, T_REF_CT)
    guide = guide_inputs(scene, robot, inputs, np.random.default_rng(0))
    (inputs / "reg.json").write_text(
        json.dumps({"format": "registration/1", "T_moving_fixed": T_REF_CT.tolist()})
    )
    assert main(["simulate-calibration", "--out", str(inputs / "sim"), "--shots", "2"]) == 0
    fixed = read_points(phantom / "fiducials_ct.csv")
    rng = np.random.default_rng(3)
    moving = {
        n: p @ T_REF_CT[:3, :3].T + T_REF_CT[:3, 3] + rng.normal(0, 0.1, 3)
        for n, p in fixed.items()
    }
    write_points(inputs / "fiducials_ref.csv", moving)
    tip = np.array([0.0, -160.0, 0.0])
    poses = []
    for _ in range(30):
        R = pose_to_matrix(np.array([0, 0, 0, *rng.uniform(-0.5, 0.5, 3)]))[:3, :3]
        poses.append(
            np.block([[R, (np.array([5.0, 6.0, 900.0]) - R @ tip)[:, None]], [0, 0, 0, 1]])
        )
    write_ndi_poses(inputs / "pivot.csv", np.array(poses))
    write_review_data(inputs / "review_data.json", ["L3"], [], str(phantom))
    from live_helpers import world_folder

    world = world_folder(phantom, inputs / "world")
    plus = Path(__file__).resolve().parent / "data" / "plus" / "StylusPivot.igs.mha"
    session = [f"--{k}" for k in ("plan", "registration", "tool", "pointer")]
    session = [x for k in session for x in (k, str(world / f"{k[2:]}.json"))]
    R = str(inputs / "robot.json")
    sim = inputs / "sim"
    valid = {
        "robot ik": ["robot", "ik", "--robot", R, "--pose", "1,0,0,0,0,0"],
        "robot fk": ["robot", "fk", "--robot", R, "--legs", "1,0,0,0,0,0"],
        "robot default": ["robot", "default", "--out", str(out / "r.json")],
        "check": ["check", R],
        "phantom": ["phantom", "--out", str(out / "ph"), "--levels", "L3"],
        "simulate-calibration": ["simulate-calibration", "--robot", R, "--out", str(out / "sim")],
        "calibrate": [
            "calibrate", "--robot", R, "--poses", str(sim / "poses.csv"),
            "--measurements", str(sim / "measurements.csv"), "--out", str(out / "cal.json"),
        ],
        "plan": [
            "plan", "--mesh", str(phantom / "L4_outer.stl"), "--auto", "--out", str(out / "p.json"),
        ],
        "register": [
            "register", "--fixed", str(phantom / "fiducials_ct.csv"),
            "--moving", str(inputs / "fiducials_ref.csv"), "--out", str(out / "reg.json"),
        ],
        "guide": [*guide, "--out", str(out / "cmd.json")],
        "calibrate-tool": [
            "calibrate-tool", "--pivot", str(inputs / "pivot.csv"), "--out", str(out / "ptr.json"),
        ],
        "evaluate": ["evaluate", "--trials", "1", "--workers", "1", "--out", str(out / "ev")],
        "review": [
            "review", "--data", str(inputs / "review_data.json"), "--html", str(out / "r.html"),
        ],
        "demo": ["demo", "--out", str(out / "demo")],
        "navigate": ["navigate", *session, "--replay", str(plus), "--out", str(out / "nav")],
        "tracker-sim": [
            "tracker-sim", "--world", str(world), "--port", "0", "--seconds", "0.1",
        ],
    }  # fmt: skip
    return folder, inputs, out, valid


def _snapshot(folder: Path) -> dict:
    return {
        p.relative_to(folder).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if not p.is_fifo()
    }


def _timeout(_signum, _frame):
    raise TimeoutError(f"a probe ran longer than {PROBE_SECONDS} s")


def probe(session, capsys, kind: str, argv: list[str], needle: str = "") -> None:
    """Run one hostile invocation: exit 2 or 3, one line (holding ``needle``), no traceback,
    nothing written."""
    folder = session[0]
    before = _snapshot(folder)
    capsys.readouterr()
    previous = signal.signal(signal.SIGALRM, _timeout)
    signal.alarm(PROBE_SECONDS)
    try:
        code = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code in (2, 3), (kind, argv, code, captured.err[-300:])
    assert len(lines) == 1 and needle in lines[0], (kind, argv, lines[-5:])
    assert "Traceback" not in captured.err + captured.out, (kind, argv)
    assert _snapshot(folder) == before, (kind, argv, "wrote something")
    SIZES[kind] += 1


# ---- bad option values, generated from the parser ---------------------------------------------


def _typed_options(command: str) -> list[tuple[str, tuple]]:
    """``(option, (lo, hi, lo_open))`` of every numeric option of a command, from its parser."""
    parser = build_parser(command.split()[0])
    sub = next(a for a in parser._actions if a.dest == "command").choices[command.split()[0]]
    if " " in command:
        sub = next(a for a in sub._actions if a.dest == "robot_command").choices[command.split()[1]]
    return [
        (a.option_strings[0], a.type.range)
        for a in sub._actions
        if a.option_strings and hasattr(a.type, "range")
    ]


def _bad_values(bounds: tuple) -> list[str]:
    lo, hi, lo_open = bounds
    values = ["nan", "inf", "-inf", "NaN", "abc", "", "1e999", "1" * 5000]
    if lo is not None:
        values.append(repr(lo) if lo_open else repr(lo - 1))
    if hi is not None:
        values.append(repr(hi * 10 + 1))
    if isinstance(lo, int) and not isinstance(lo, bool):
        values += [f"{lo + 0.5}", "1e3"]
    return values


def test_every_numeric_option_refuses_what_is_not_in_its_range(session, capsys):
    valid = session[3]
    count = 0
    for command, argv in valid.items():
        for option, bounds in _typed_options(command):
            for value in _bad_values(bounds):
                probe(session, capsys, "option values", [*argv, f"{option}={value}"], option)
                count += 1
    assert count > 150 and {c for c in valid if _typed_options(c)} >= {
        "phantom", "simulate-calibration", "calibrate", "plan", "register", "guide",
        "evaluate", "review", "demo",
    }  # fmt: skip


def test_numeric_lists_refuse_what_is_not_their_numbers(session, capsys):
    valid = session[3]
    cases = {
        "robot ik": ("--pose", ["nan,0,0,0,0,0", "1,2,3", "a,b,c,d,e,f", "1e999,0,0,0,0,0", ""]),
        "robot fk": ("--legs", ["inf,0,0,0,0,0", "1,2", "0,0,0,0,0,0,0", "-500,0,0,0,0,0"]),
        "guide": ("--legs", ["nan,0,0,0,0,0", "1,2,3", "x"]),
    }
    for command, (option, values) in cases.items():
        for value in values:
            probe(session, capsys, "option values", [*valid[command], f"{option}={value}"], option)


# ---- bad input files --------------------------------------------------------------------------


def _variants(folder: Path, source: Path) -> list[Path]:
    """Broken copies of an input file, as people and programs break them."""
    variants = folder / "variants" / source.name
    variants.mkdir(parents=True, exist_ok=True)
    good = source.read_bytes()
    out = {
        "missing": None,
        "folder": b"",
        "empty": b"",
        "binary": bytes(range(256)) * 8,
        "half": good[: good.find(b",", len(good) // 2) + 1 or len(good) // 2],  # mid-row
        "flipped": bytes(b ^ 0x5A if k % 7 == 3 else b for k, b in enumerate(good)),
        "latin1": good.replace(b"m", b"\xe9", 5) if b"m" in good else b"\xe9\xff",
        "utf16": good.decode("latin-1").encode("utf-16"),
    }
    if source.suffix == ".json":
        out |= {
            "deep": b"[" * 100_000 + b"]" * 100_000,
            "nan": good.replace(b"0.0", b"NaN", 1).replace(b", 0", b", NaN", 1),
            "digits": good.replace(b"1", b"1" * 5000, 1),
            "not-an-object": b"[1, 2, 3]",
        }
    if source.suffix == ".csv":
        out |= {"semicolons": good.replace(b",", b";"), "header-only": good.splitlines()[0]}
    paths = []
    for name, data in out.items():
        if data == good:  # nothing to replace in this file: not a broken copy
            continue
        path = variants / f"{name}{''.join(source.suffixes)}"
        if name == "folder":
            path.mkdir(exist_ok=True)
        elif name == "missing":
            path = variants / f"no-such-file{''.join(source.suffixes)}"
        else:
            path.write_bytes(data)
        paths.append(path)
    fifo = variants / f"fifo{''.join(source.suffixes)}"
    if not fifo.exists():
        os.mkfifo(fifo)
    return [*paths, fifo]


FILE_OPTIONS = {
    "robot ik": ("--robot",),
    "robot fk": ("--robot",),
    "simulate-calibration": ("--robot",),
    "calibrate": ("--robot", "--poses", "--measurements"),
    "plan": ("--mesh",),
    "register": ("--fixed", "--moving"),
    "guide": ("--robot", "--plan", "--registration", "--tracking", "--tool"),
    "calibrate-tool": ("--pivot",),
    "review": ("--data",),
    "navigate": ("--plan", "--registration", "--tool", "--pointer", "--replay"),
}


def test_every_file_input_refuses_a_broken_file(session, capsys):
    folder, _, _, valid = session
    swaps = valid["guide"]  # one file of another format, for every option
    other = {
        "--robot": swaps[swaps.index("--plan") + 1],
        "default": swaps[swaps.index("--robot") + 1],
    }
    for command, options in FILE_OPTIONS.items():
        for option in options:
            argv = list(valid[command])
            k = argv.index(option) + 1
            source = Path(argv[k])
            wrong_format = Path(other["--robot"] if option == "--robot" else other["default"])
            for broken in [*_variants(folder, source), wrong_format]:
                argv[k] = str(broken)
                probe(session, capsys, "input files", argv)
    for broken in _variants(folder, Path(valid["check"][1])):
        probe(session, capsys, "input files", ["check", str(broken)])


# ---- outputs that would destroy, replace or mix -------------------------------------------------


FILE_OUTPUTS = {
    "robot default": "--out",
    "calibrate": "--out",
    "plan": "--out",
    "register": "--out",
    "guide": "--out",
    "calibrate-tool": "--out",
    "review": "--html",
}
FOLDER_OUTPUTS = ("phantom", "simulate-calibration", "evaluate", "demo", "navigate")


def test_no_output_destroys_replaces_or_mixes_what_the_command_did_not_write(
    session, capsys, monkeypatch
):
    folder, inputs, out, valid = session
    fifo = out / "fifo.json"
    if not fifo.exists():
        os.mkfifo(fifo)
    notes = out / "notes.json"
    notes.write_text("the user's notes")
    users = out / "users"
    users.mkdir(exist_ok=True)
    (users / "data.csv").write_text("the user's data")
    for command, option in FILE_OUTPUTS.items():
        argv = list(valid[command])
        k = argv.index(option) + 1
        inputs_of = [a for a in argv if Path(a).is_file() and str(inputs) in a]
        for target in [*inputs_of[:3], fifo, "/dev/null", out, notes]:
            argv[k] = str(target)
            probe(session, capsys, "outputs", argv)
    monkeypatch.chdir(users)
    for command in FOLDER_OUTPUTS:
        argv = list(valid[command])
        k = argv.index("--out") + 1
        for target, extra in (
            (".", ["--overwrite"]),
            (str(out), ["--overwrite"]),
            (str(users), []),
            (str(users), ["--overwrite"]),
            (str(notes), []),
            (str(folder), ["--overwrite"]),
        ):
            argv[k] = target
            probe(session, capsys, "outputs", [*argv, *extra])
    argv = [*valid["plan"], "--figures", str(users), "--overwrite"]
    probe(session, capsys, "outputs", argv)
    argv = [*valid["calibrate"], "--report", str(inputs), "--overwrite"]
    probe(session, capsys, "outputs", argv)
    assert (users / "data.csv").read_text() == "the user's data"
    assert notes.read_text() == "the user's notes"


# ---- options where they cannot apply ----------------------------------------------------------


def test_an_option_that_cannot_apply_is_an_error_never_ignored(session, capsys):
    valid = session[3]
    cases = [
        ("calibrate", ["--pso-particles", "100"], "--pso-particles"),
        ("calibrate", ["--pso-iterations", "100"], "--pso-iterations"),
        ("calibrate", ["--overwrite"], "--overwrite"),
        ("plan", ["--label", "L3"], "--label"),
        ("plan", ["--label-scheme", "verse"], "--label-scheme"),
        ("plan", ["--diameter-mm", "5"], "--diameter-mm"),
        ("plan", ["--length-mm", "40"], "--length-mm"),
        ("plan", ["--allow-breach"], "--allow-breach"),
        ("plan", ["--coordinate-system", "RAS"], "--coordinate-system"),
        ("plan", ["--overwrite"], "--overwrite"),
        ("register", ["--max-tre-mm", "1.5"], "--max-tre-mm"),
        ("register", ["--surface", valid["register"][2]], "--surface/--mesh"),
        ("guide", ["--pointer", valid["guide"][2]], "--tube-check/--pointer"),
        ("guide", ["--max-tool-error-mm", "0.5"], "--max-tool-error-mm"),
        ("guide", ["--max-reference-shift-mm", "0.5"], "--max-reference-shift-mm"),
        ("guide", ["--check-measured", valid["register"][2]], "without any"),
        ("guide", ["--trajectory", "L9 left"], "trajectory"),
        ("calibrate-tool", ["--pointer", valid["guide"][2]], "--pointer"),
        ("calibrate-tool", ["--design", valid["guide"][2]], "--design"),
        ("calibrate-tool", ["--tube", valid["calibrate-tool"][2]], "--pivot/--tube"),
        ("evaluate", ["--scheduler", "tcp://127.0.0.1:9", "--workers", "2"], "--workers"),
        ("review", ["--seconds", "3"], "--seconds"),
        ("review", ["--serve"], "--html/--serve"),
        ("review", ["--view", "axis"], "--view"),
        ("review", ["--screw", "L9 left"], "--screw"),
        ("navigate", ["--record", "x.igs.mha"], "--record"),
        ("navigate", ["--tracker", "127.0.0.1:1"], "--tracker"),
        ("navigate", ["--serve", "127.0.0.1:0"], "--serve"),
        ("navigate", ["--seconds", "3"], "--seconds"),
        ("navigate", ["--legs", "0,0,0,0,0,0"], "--legs"),
        ("navigate", ["--command-out", "c.json"], "--command-out"),
        ("navigate", ["--trajectory", "L9 left"], "trajectory"),
        ("tracker-sim", ["--fault", "hide:Nobody:1:2"], "--fault"),
        ("tracker-sim", ["--fault", "bump:100:1"], "--fault"),
        ("tracker-sim", ["--host", "0.0.0.0"], "--allow-remote"),
        ("tracker-sim", ["--trajectory", "L9 left"], "trajectory"),
    ]
    for command, extra, needle in cases:
        probe(session, capsys, "options that cannot apply", [*valid[command], *extra], needle)
    for argv in (["plan"], ["guide"], ["nonsense"], ["robot"], ["register", "--fixed"]):
        probe(session, capsys, "options that cannot apply", argv)


def test_zz_report_the_suite(capsys, request):
    """The size of the suite by class (quoted in the README; shown with ``pytest -s``); runs
    after the others."""
    total = sum(SIZES.values())
    if request.config.getoption("capture") != "no":
        assert total == 0 or total > 400
        return
    with capsys.disabled():
        print(
            f"\nhostile suite: {total} probes, all refused (exit 2 or 3, one line, nothing written)"
        )
        for kind, n in sorted(SIZES.items()):
            print(f"  {kind}: {n}")
    assert total == 0 or total > 400
