"""The demo's closing shots, as the seed's pig experiment ended ("the result from C-arm", its
Fig. 12b): the phantom's CT, AP and lateral shots of the placed screws from a tracked C-arm, and
the post-operative check measured on them (``spine-nav postop``'s own function): each screw
against its plan, and, since the demo knows where every screw truly is, the measurement's own
error."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import atomic_write
from navigation.formats.mesh import load_mesh
from navigation.formats.postop import postop_to_dict, save_postop
from phantoms.ct import phantom_ct, write_ct
from phantoms.fluoroscopy import take_shots
from workflow.commands_postop import postop_check

PLAN_BGR, MEASURED_BGR = (255, 160, 40), (60, 220, 60)


def postop_section(
    out: Path, case, placed: list[dict], T_ref_ct: np.ndarray, reg, rng: np.random.Generator
) -> dict:
    """Write ``postop/`` (the CT and label map, ``ap``/``lateral`` shots as carm-shot/1 in ref,
    their annotated previews, ``postop.json``) and return the report's figures.

    Parameters
    ----------
    case : workflow.world.PhantomCase
    placed : the review's entries of the placed screws (``entry_mm``, ``axis``, ``length_mm``,
        ``diameter_mm``: where each truly is, ct).
    T_ref_ct : (4, 4) the phantom's true pose in ref (the tracked C-arm's frame).
    reg : the demo's registration (its ``T_moving_fixed`` brings the shots into the CT).
    rng : the imaging stream (scanner noise, the shots' isocentres and quantum noise).
    """
    folder = out / "postop"
    folder.mkdir()
    levels = sorted({t.name.split()[0] for t in case.plans})
    meshes = [
        (
            lvl,
            load_mesh(case.folder / f"{lvl}_outer.stl"),
            load_mesh(case.folder / f"{lvl}_inner.stl"),
        )
        for lvl in levels
    ]
    fiducials = {f["name"]: np.array(f["center_mm"]) for f in case.truth["fiducials"]}
    ct = phantom_ct(meshes, fiducials, case.truth["base_plate"]["top_y_mm"], rng)
    write_ct(ct, folder)
    truth = {
        p["name"]: (
            np.array(p["entry_mm"]),
            np.array(p["entry_mm"]) + p["length_mm"] * np.array(p["axis"]),
            p["diameter_mm"],
        )
        for p in placed
    }
    shots = take_shots(ct, list(truth.values()), rng, folder, T_ref_ct=T_ref_ct)
    measured, planned, _ = postop_check(
        ct.hu, ct.affine, "postop/ct.nii.gz", case.plans, shots, reg.T_moving_fixed
    )
    sources = {"shots": [f"postop/{p.name}" for p in shots], "ct": "postop/ct.nii.gz"}
    save_postop(
        folder / "postop.json", postop_to_dict(measured, planned, sources | {"plan": "plan.json"})
    )
    previews = [_preview(png, reg.T_moving_fixed, case.plans, measured) for png in shots]
    rows = []
    for m in measured:
        row = {"name": m.name, "status": m.status}
        if m.status == "measured" and m.name in truth:
            head, tip, _ = truth[m.name]
            w, w_true = m.tip_ct - m.head_ct, tip - head
            cos = w @ w_true / (np.linalg.norm(w) * np.linalg.norm(w_true))
            row |= {
                "entry_deviation_mm": m.entry_deviation_mm,
                "tip_deviation_mm": m.tip_deviation_mm,
                "angle_deg": float(np.degrees(m.angle_rad)),
                "on_plan": m.on_plan,
                "head_error_mm": float(np.linalg.norm(m.head_ct - head)),
                "tip_error_mm": float(np.linalg.norm(m.tip_ct - tip)),
                "axis_error_deg": float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))),
            }
        rows.append(row)
    return {"rows": rows, "previews": previews}


def _preview(png: Path, T_ref_ct: np.ndarray, plans, measured) -> Path:
    """An 8-bit copy of a shot with each planned axis (blue) and each measured one (green)
    drawn on it, where the registration puts them (``NAME_check.png``)."""
    import cv2

    from navigation.carm import project
    from navigation.formats.carm import read_shot

    L, g = read_shot(png)
    lo, hi = g["window"]
    image = np.clip((L - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    P_ct = g["P"] @ T_ref_ct
    for t in plans:
        a, b = np.rint(project(P_ct, np.array([t.entry_ct, t.tip_ct]))).astype(int)
        cv2.line(bgr, tuple(map(int, a)), tuple(map(int, b)), PLAN_BGR, 1, cv2.LINE_AA)
    for m in measured:
        if m.status == "measured":
            a, b = np.rint(project(P_ct, np.array([m.head_ct, m.tip_ct]))).astype(int)
            cv2.line(bgr, tuple(map(int, a)), tuple(map(int, b)), MEASURED_BGR, 1, cv2.LINE_AA)
    # Radiological orientation, stated on the picture: in the AP the patient's left is on the
    # image's right; in the lateral, posterior; cranial up in both.
    left, right = ("R", "L") if g["view"] == "ap" else ("A", "P")
    h, w = bgr.shape[:2]
    font, white = cv2.FONT_HERSHEY_SIMPLEX, (255, 255, 255)
    cv2.putText(bgr, f"{g['view'].upper()}: plan blue, measured green", (8, 20), font, 0.5, white)
    cv2.putText(bgr, left, (6, h // 2), font, 0.6, white)
    cv2.putText(bgr, right, (w - 18, h // 2), font, 0.6, white)
    cv2.putText(bgr, "cranial up", (8, h - 10), font, 0.45, white)
    ok, encoded = cv2.imencode(".png", bgr)
    if not ok:
        raise InputError(str(png), "image", "an image OpenCV can encode as PNG", "refused")
    path = png.with_name(f"{png.stem}_check.png")
    return atomic_write(path, lambda f: f.write(encoded.tobytes()), binary=True)
