"""The demo's pre-operative C-arm stage (issue 35), from the command line as a user runs it:
the tracked C-arm calibrated on its bead phantom (``carm-phantom``, ``carm --phantom``,
``carm-calibrate``), a tracked AP and lateral of the patient before any screw (``carm --frame
ref --calibration``: the C-arm as built takes them, ``P`` from the calibration and the
tracker), and the CT registered to them (``register --fluoro``, from the fiducial
registration), beside the fiducial registration, both measured against the truth at the
middle level's planned screws.

Run in a process of its own beside the guidance (it reads only files and arrays, and runs the
commands from inside the demo's folder, so that the files they record name one another as the
user's own run in that folder would)."""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path

import numpy as np

from common.files import write_json
from navigation.formats import REGISTRATION
from robot.transforms import transform_points

CALIBRATION_SHOTS = 3


def preop_section(out: Path, phantom: Path, truth: dict, T_ref_ct: np.ndarray, seed: int) -> dict:
    """Write ``preop/`` and return the report's figures.

    Parameters
    ----------
    out : the demo's folder being built (``plan.json``, ``registration.json`` in it).
    phantom : the phantom's folder (its meshes, ``truth`` its truth).
    T_ref_ct : (4, 4) the phantom's true pose in ref (the simulator's truth).
    seed : the demo's seed (this stage draws from streams of its own).
    """
    here, phantom = Path.cwd(), Path(phantom).resolve()
    os.chdir(out)
    try:
        return _preop(phantom, truth, T_ref_ct, seed)
    finally:
        os.chdir(here)


def _preop(phantom: Path, truth: dict, T_ref_ct: np.ndarray, seed: int) -> dict:
    """The stage, run inside the demo's folder."""
    from navigation.formats.mesh import load_mesh
    from navigation.formats.plan import load_plan, save_plan
    from phantoms.ct import phantom_ct, write_ct

    out, folder = Path("."), Path("preop")
    folder.mkdir()
    log: list[str] = []
    cal = _calibrate(folder, seed, log)
    plans = load_plan(out / "plan.json")
    levels = sorted({t.name.split()[0] for t in plans})
    meshes = [
        (lvl, load_mesh(phantom / f"{lvl}_outer.stl"), load_mesh(phantom / f"{lvl}_inner.stl"))
        for lvl in levels
    ]
    fiducials = {f["name"]: np.array(f["center_mm"]) for f in truth["fiducials"]}
    rng = np.random.default_rng(seed + 3501)
    write_ct(phantom_ct(meshes, fiducials, truth["base_plate"]["top_y_mm"], rng), folder)
    middle = levels[len(levels) // 2]
    level = [t for t in plans if t.name.split()[0] == middle]
    save_plan(level, folder / "targets.json")
    pose = write_json(
        folder / "patient_pose_truth.json",
        {"format": REGISTRATION, "T_moving_fixed": T_ref_ct.tolist(), "method": "simulated truth"},
    )
    targets = np.array([p for t in level for p in (t.entry_ct, t.tip_ct)])
    iso = ",".join(f"{v:.2f}" for v in targets.mean(axis=0))
    ct = str(folder / "ct.nii.gz")
    shots = []
    for k, view in enumerate(("ap", "lateral")):
        png = str(folder / f"{view}.png")
        args = ["carm", "--ct", ct, "--view", view, "--frame", "ref", "--registration", str(pose)]
        args += ["--calibration", str(cal), f"--isocentre={iso}", "--seed", str(seed + 3510 + k)]
        _run([*args, "--out", png], log)
        shots.append(png)
    args = ["register", "--ct", ct, "--fluoro", *shots, "--init", str(out / "registration.json")]
    args += ["--targets", str(folder / "targets.json"), "--out", str(folder / "registration.json")]
    code = _run(args, log, allowed=(0, 2))
    (folder / "log.txt").write_text("\n".join(log) + "\n")
    return _figures(out, folder, code, targets, T_ref_ct, middle, log)


def _calibrate(folder: Path, seed: int, log: list[str]) -> Path:
    """The C-arm's calibration from shots of its phantom (``preop/carm_calibration.json``)."""
    beads = folder / "beads.json"
    _run(["carm-phantom", "--out", str(beads)], log)
    shots = []
    for k in range(CALIBRATION_SHOTS):
        png = str(folder / f"calibration_{k + 1}.png")
        _run(["carm", "--phantom", str(beads), "--seed", str(seed + 3520 + k), "--out", png], log)
        shots.append(png)
    cal = folder / "carm_calibration.json"
    _run(["carm-calibrate", "--shots", *shots, "--phantom", str(beads), "--out", str(cal)], log)
    return cal


def _run(argv: list[str], log: list[str], allowed: tuple[int, ...] = (0,)) -> int:
    """Run a ``spine-nav`` command, its output kept in ``log``; a code not ``allowed`` is the
    demo's failure."""
    from workflow.cli import main

    text = io.StringIO()
    with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
        code = main(argv)
    log += [f"$ spine-nav {' '.join(argv)}", text.getvalue().rstrip(), f"(exit {code})"]
    if code not in allowed:
        raise RuntimeError(f"spine-nav {argv[0]} failed in the demo: {text.getvalue().strip()}")
    return code


def _figures(out, folder, code, targets, T_ref_ct, level, log) -> dict:
    """Both registrations' errors at the level's planned screws (mm, against the truth)."""
    import json

    from navigation.formats.carm import read_calibration
    from navigation.formats.registration import read_registration_file

    def tre(path: Path) -> float:
        T, _, _ = read_registration_file(path)
        moved = transform_points(T, targets) - transform_points(T_ref_ct, targets)
        return float(np.linalg.norm(moved, axis=1).max())

    cal = read_calibration(folder / "carm_calibration.json")
    figures = {
        "level": level,
        "calibration_rms_px": cal.rms_px,
        "sid_mm": cal.sid_mm,
        "fiducial_tre_mm": tre(out / "registration.json"),
        "fluoro_status": "registered" if code == 0 else "refused",
    }
    if code == 0:
        data = json.loads((folder / "registration.json").read_text())
        figures |= {"fluoro_tre_mm": tre(folder / "registration.json")}
        figures |= {"similarity": data["similarity"]}
    else:
        figures["refusal"] = log[-2].splitlines()[-1]
    return figures
