"""The demo's closing shots, as the seed's pig experiment ended ("the result from C-arm", its
Fig. 12b): the phantom's CT, AP and lateral shots of the placed screws from a tracked C-arm, and
the post-operative check measured on them (``spine-nav postop``'s own function): each screw
against its plan, and, since the demo knows where every screw truly is, the measurement's own
error."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navigation.formats.mesh import load_mesh
from navigation.formats.postop import postop_to_dict, save_postop
from navigation.imaging.postop_figures import write_postop_figures
from phantoms.ct import phantom_ct, write_ct
from phantoms.fluoroscopy import take_shots
from workflow.cli.postop import postop_check


def postop_section(
    out: Path, case, placed: list[dict], T_ref_ct: np.ndarray, reg, rng: np.random.Generator
) -> dict:
    """Write ``postop/`` (the CT and label map, ``ap``/``lateral`` shots as carm-shot/1 in ref,
    their overlays and one a screw (:mod:`navigation.imaging.postop_figures`, as ``spine-nav postop
    --figures`` writes them), ``postop.json``) and return the report's figures.

    Parameters
    ----------
    case : workflow.study.world.PhantomCase
    placed : the review's entries of the placed screws (``entry_mm``, ``axis``, ``length_mm``,
        ``diameter_mm``: where each truly is, ct).
    T_ref_ct : (4, 4) the phantom's true pose in ref (the tracked C-arm's frame).
    reg : the demo's registration (its ``T_moving_fixed`` brings the shots into the CT).
    rng : the imaging stream (scanner noise, the shots' isocentres and quantum noise).
    """
    folder = out / "postop"
    folder.mkdir()
    levels = sorted({t.name.split()[0] for t in case.plans})
    # The outer surfaces as the case read them (the same files); the inner ones read here.
    meshes = [(lvl, case.outer[lvl], load_mesh(case.folder / f"{lvl}_inner.stl")) for lvl in levels]
    fiducials = {f["name"]: np.array(f["center_mm"]) for f in case.truth["fiducials"]}
    ct = phantom_ct(meshes, fiducials, case.truth["base_plate"]["top_y_mm"], rng)
    write_ct(ct, folder)
    rows, previews = _checked(folder, case, placed, ct, reg, rng, T_ref_ct)
    return {"rows": rows, "previews": previews}


def _checked(folder: Path, case, placed, ct, reg, rng, T_ref_ct) -> tuple[list[dict], list]:
    """The shots taken, checked (``postop.json``) and drawn: the report's rows and previews."""
    truth = {
        p["name"]: (
            np.array(p["entry_mm"]),
            np.array(p["entry_mm"]) + p["length_mm"] * np.array(p["axis"]),
            p["diameter_mm"],
        )
        for p in placed
    }
    shots = take_shots(ct, list(truth.values()), rng, folder, T_ref_ct=T_ref_ct)
    measured, planned, aligned = postop_check(
        ct.hu, ct.affine, "postop/ct.nii.gz", case.plans, shots, reg.T_moving_fixed
    )
    sources = {"shots": [f"postop/{p.name}" for p in shots], "ct": "postop/ct.nii.gz"}
    save_postop(
        folder / "postop.json", postop_to_dict(measured, planned, sources | {"plan": "plan.json"})
    )
    pictures = write_postop_figures(folder, aligned, case.plans, measured)
    previews = pictures[: len(aligned)]  # the shots' overlays; then one a screw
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
    return rows, previews
