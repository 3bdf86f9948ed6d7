"""The 2D/3D registration tests' patient: the scanned phantom's L3 planned, tracked C-arm
shots of it in ref (exact ``P``), and registration starts a given distance off the truth."""

from __future__ import annotations

import json
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy.spatial.transform import Rotation

from common.files import write_json
from navigation.formats import REGISTRATION
from navigation.formats.carm import write_shot
from navigation.formats.plan import load_plan
from navigation.imaging.carm import CArm, attenuation, fluoroscope, render_drr, shot_at
from robot.transforms import invert_transform, make_transform, transform_points
from workflow.cli import main


def tracked_patient(folder: Path, ph: Path, views: tuple[str, ...], seed: int):
    """(phantom folder, plan, T_ref_ct, targets_ct (N, 3) mm, {view: shot PNG}): L3 planned on
    the phantom's label map and one 256 px tracked shot per view, quantum noise from ``seed``."""
    plan = folder / "plan.json"
    args = ["plan", "--seg", str(ph / "labels.nii.gz"), "--levels", "L3", "--auto"]
    assert main([*args, "--out", str(plan)]) == 0
    truth = json.loads((ph / "truth.json").read_text())
    T_ct_ref = np.array(truth["ref"]["T_ct_ref"])
    img = nib.load(str(ph / "ct.nii.gz"))
    mu = attenuation(np.asarray(img.dataobj))
    targets = np.array([p for t in load_plan(plan) for p in (t.entry_ct, t.tip_ct)])
    rng = np.random.default_rng(seed)
    shots = {}
    for view in views:
        s = shot_at(CArm(pixels=256), view, targets.mean(axis=0))
        L = fluoroscope(render_drr(mu, img.affine, s, pixels=256), 20000, rng)
        png = folder / f"{view.replace(':', '')}.png"
        source_ref = transform_points(invert_transform(T_ct_ref), s.source_ct[None])[0]
        window = (float(L.min()), float(L.max()))
        write_shot(png, L, s.P @ T_ct_ref, source_ref, view, 1000.0, 300.0 / 256, window, "ref")
        shots[view] = png
    return ph, plan, invert_transform(T_ct_ref), targets, shots


def start_file(folder: Path, T_ref_ct: np.ndarray, mm: float, deg: float, seed: int) -> Path:
    """A ``registration/1`` start ``mm`` and ``deg`` off ``T_ref_ct`` in directions from
    ``seed``."""
    rng = np.random.default_rng(seed)
    d, r = rng.normal(size=3), rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(deg) * r / np.linalg.norm(r)).as_matrix()
    T = T_ref_ct @ make_transform(R, mm * d / np.linalg.norm(d))
    path = folder / f"init_{mm:g}.json"
    write_json(path, {"format": REGISTRATION, "T_moving_fixed": T.tolist()})
    return path
