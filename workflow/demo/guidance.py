"""The demo's guidance stage: what it keeps of each screw the calibrated robot places (the
tools as calibrated, the tracked alignment before and after the correction, the row, the
review entry and the section pictures drawn beside it in a second process)."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from navigation.formats.tool import write_pointer, write_tool
from navigation.live.guidance import DEFAULT_STANDOFF_MM, measure_alignment
from navigation.planning.autoplan import PlanSettings
from robot.transforms import invert_transform
from workflow.study.evaluation import ScrewPlacement


class GuidedScrews:
    """The guidance stage's record, filled by :func:`workflow.study.evaluation.place_screws`'s
    callbacks (:meth:`tools`, :meth:`measure`, :meth:`placed`).

    Parameters
    ----------
    out : the demo's folder being written.
    case : the phantom case (its folder, plans).
    T_moving_fixed : (4, 4) the registration (ct -> ref).
    T_tracker_ct : (4, 4) the patient in the tracker (tracker <- ct).
    retrack : callable (scene, q) -> TrackedScene, the tracker's view after a move.
    drawing : a process pool drawing the section pictures.
    advance : callable (done, total), the progress bar's.
    """

    def __init__(self, out: Path, case, T_moving_fixed, T_tracker_ct, retrack, drawing, advance):
        self.out, self.case, self.drawing, self.advance = out, case, drawing, advance
        self.T_moving_fixed, self.T_tracker_ct, self.retrack = T_moving_fixed, T_tracker_ct, retrack
        self.alignments: dict[str, dict] = {}
        self.results: list = []
        self.extras: list[dict] = []
        self.review: list[dict] = []
        self.section_jobs: list = []

    def tools(self, T_rmg: np.ndarray, tip: np.ndarray) -> None:
        """The tools as calibrated through the tracker (pointer pivot, then the tube)."""
        write_tool(self.out / "tool.json", T_rmg, {"source": "simulated tube calibration"})
        write_pointer(
            self.out / "pointer.json",
            {"tip_mm": tip.tolist(), "source": "simulated pivot calibration"},
        )

    def measure(self, scene, traj, T_rmg, q, seen) -> None:
        """The tracked alignment after the move and after the correction."""
        self.alignments[traj.name] = {
            "first": measure_alignment(seen, self.T_moving_fixed, T_rmg, traj, DEFAULT_STANDOFF_MM),
            "final": measure_alignment(
                self.retrack(scene, q), self.T_moving_fixed, T_rmg, traj, DEFAULT_STANDOFF_MM
            ),
        }

    def placed(self, result: ScrewPlacement) -> None:
        """A screw's row, and (placed) its extras, its section pictures and its review entry."""
        self.results.append(result.row)
        self.advance(len(self.results), len(self.case.plans))
        if result.placement is None:
            self.extras.append({})
            return
        traj, placement = result.traj, result.placement
        first, final = self.alignments[traj.name]["first"], self.alignments[traj.name]["final"]
        m = placement.margins
        self.extras.append(
            {
                "tracked_entry_error_before_mm": first.entry_error_mm,
                "tracked_angle_error_before_deg": first.angle_error_deg,
                "tracked_entry_error_after_mm": final.entry_error_mm,
                "screw": traj.screw.name,
                # Planned beside achieved: the plan's margin and the one it had to keep.
                "planned_margin_mm": float(traj.info["margins"]["margin_mm"]),
                "required_margin_mm": float(traj.info["margin_required_mm"]),
            }
        )
        entry, axis, tip_error = placement.entry_ct, placement.axis_ct, placement.tip_error_mm
        text = f"placed: grade {m.grade}, margin {m.margin_mm:.2f} mm, tip {tip_error:.2f} mm off"
        surface = self.case.folder / f"{traj.name.split()[0]}_outer.stl"
        self.section_jobs.append(
            self.drawing.submit(section_pictures, surface, traj, entry, axis, text, self.out)
        )
        self.review.append(self._review_entry(result))

    def _review_entry(self, result: ScrewPlacement) -> dict:
        """The screw as the 3D review shows it (planned and placed, the robot where it was)."""
        traj, placement, scene = result.traj, result.placement, result.scene
        m = placement.margins
        return {
            "name": traj.name,
            "planned_entry_mm": traj.entry_ct.tolist(),
            "planned_tip_mm": traj.tip_ct.tolist(),
            "entry_mm": placement.entry_ct.tolist(),
            "axis": placement.axis_ct.tolist(),
            "length_mm": traj.screw.length_mm,
            "diameter_mm": traj.screw.diameter_mm,
            "grade": m.grade,
            "margin_mm": m.margin_mm,
            "breach_mm": m.breach_mm,
            "tip_error_mm": placement.tip_error_mm,
            "legs_mm": placement.q_mm.tolist(),
            "T_ct_base": (invert_transform(self.T_tracker_ct) @ scene.T_tracker_base).tolist(),
        }

    def sections(self) -> list[Path]:
        """The section pictures drawn (waits for the drawing process)."""
        return [path for job in self.section_jobs for path in job.result()]


@functools.lru_cache(maxsize=8)
def _true_cortex(path: Path):
    from navigation.formats.mesh import load_mesh

    return load_mesh(path)


def section_pictures(surface: Path, traj, entry, axis, text: str, out: Path) -> list[Path]:
    """The placed screw's axial and sagittal sections over the plan, on the true cortex
    (``surface``), into ``out/sections`` (run in a drawing process beside the guidance)."""
    from navigation.planning.plan_figures import write_section_figures

    folder = out / "sections"
    folder.mkdir(exist_ok=True)
    T = np.array(traj.info["vertebra_frame"]["T_ct_vertebra"])
    return write_section_figures(
        _true_cortex(surface),
        traj,
        T[:3, :3].T,
        folder,
        PlanSettings().margin_mm,
        (entry, axis),
        text,
    )
