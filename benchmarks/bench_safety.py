"""Safety benchmarks (issue 10): the fault table and the pivot calibration's accuracy.

Every fault is simulated 200 times (seeded) the way it happens in theatres; the detection rate
is the fraction refused (or, for an outlier, the right fiducial excluded), the false-alarm rate
the fraction of good data refused. The tracker is :class:`TrackerErrorModel` (Polaris Vega
data sheet), the pointer's FLE 0.25 mm.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from benchmarks.common import print_table
from common.errors import SafetyCheckError
from navigation.interlocks import check_reference
from navigation.registration.fle import PLAUSIBLE
from navigation.registration.paired_points import RegistrationError, register
from navigation.registration.tool_calibration import tube_check_error
from navigation.tolerances import TOL
from phantoms.error_sources import TrackerErrorModel
from phantoms.markers import PLATE_FIDUCIALS_MM, ROBOT_MARKERS_MM
from phantoms.tool_sim import POINTER_MARKERS_MM, POINTER_TIP_MM, simulate_pivot, simulate_tube
from robot.errors import LimitError
from robot.transforms import pose_to_matrix, transform_points

TRIALS = 200
FLE_MM = 0.25
PLATE = np.array(PLATE_FIDUCIALS_MM)


def _sets(rng, points=PLATE, fle=FLE_MM):
    T = pose_to_matrix(np.concatenate([rng.uniform(-100, 100, 3), rng.uniform(-np.pi, np.pi, 3)]))
    s = fle / np.sqrt(6.0)  # half the variance in each set
    fixed = {f"F{k}": p + rng.normal(0, s, 3) for k, p in enumerate(points)}
    moving = {
        f"F{k}": transform_points(T, p[None])[0] + rng.normal(0, s, 3) for k, p in enumerate(points)
    }
    return fixed, moving


def _register(fixed, moving, fle=FLE_MM):
    """The product's registration: its outcome, or None when refused."""
    try:
        return register(fixed, moving, fle)
    except RegistrationError:
        return None


def _outcome(fixed, moving, fle=FLE_MM):
    reg = _register(fixed, moving, fle)
    return None if reg is None else reg.outliers


def _row_good(rng, trials: int) -> float:
    return float(np.mean([_outcome(*_sets(rng)) is None for _ in range(trials)]))


def _row_good_excluded(rng, trials: int) -> float:
    kept = [g for g in (_outcome(*_sets(rng)) for _ in range(trials)) if g is not None]
    return float(np.mean([bool(g) for g in kept]))


def _row_swapped(rng, trials: int) -> float:
    hits = []
    for _ in range(trials):
        fixed, moving = _sets(rng)
        i, j = rng.choice(len(PLATE), 2, replace=False)
        moving[f"F{i}"], moving[f"F{j}"] = moving[f"F{j}"], moving[f"F{i}"]
        hits.append(_outcome(fixed, moving) is None)
    return float(np.mean(hits))


def _row_mirrored(rng, trials: int) -> float:
    """The CT's slice order reversed: the fixed points mirrored through their own mid-plane
    (the plate's fiducials span 166 mm in z: a set a mirror can be told from)."""
    hits = []
    for _ in range(trials):
        fixed, moving = _sets(rng)
        mid = np.mean([p[2] for p in fixed.values()])
        mirrored = {n: np.array([p[0], p[1], 2 * mid - p[2]]) for n, p in fixed.items()}
        hits.append(_outcome(mirrored, moving) is None)
    return float(np.mean(hits))


def _coplanar(rng, off_plane_mm: float):
    plate = np.column_stack([rng.uniform(-60, 60, 8), rng.uniform(-40, 40, 8), np.zeros(8)])
    plate[:, 2] = rng.choice([-off_plane_mm, off_plane_mm], 8)
    return _sets(rng, plate)


def _row_coplanar(off_plane_mm: float):
    def row(rng, trials: int) -> float:
        return float(
            np.mean([_outcome(*_coplanar(rng, off_plane_mm)) is None for _ in range(trials)])
        )

    return row


def _row_outlier(mm: float):
    def row(rng, trials: int) -> float:
        hits = []
        for _ in range(trials):
            fixed, moving = _sets(rng)
            k = int(rng.integers(len(PLATE)))
            d = rng.normal(size=3)
            moving[f"F{k}"] = moving[f"F{k}"] + mm * d / np.linalg.norm(d)
            out = _outcome(fixed, moving)
            hits.append(out is None or out == [f"F{k}"])
        return float(np.mean(hits))

    return row


def _row_misstated(factor: float, what: str):
    """Good sets whose true FLE is ``factor`` times the stated 0.25 mm: refused, a fiducial
    excluded, or the stated FLE named implausible (the product's FLE estimate)."""

    def row(rng, trials: int) -> float:
        regs = [_register(*_sets(rng, fle=factor * FLE_MM)) for _ in range(trials)]
        if what == "refused":
            return float(np.mean([r is None for r in regs]))
        kept = [r for r in regs if r is not None]
        if what == "excluded":
            return float(np.mean([bool(r.outliers) for r in kept]))
        return float(np.mean([r.fle_estimate.verdict != PLAUSIBLE for r in kept]))

    return row


def _row_bumped(bump: float, limit_mm: float = TOL.max_reference_shift_mm):
    """The check point re-touched with the pointer (FLE) after a bump of the reference, through
    the product's surveillance (:func:`navigation.interlocks.check_reference`)."""

    def row(rng, trials: int) -> float:
        alarms = []
        for _ in range(trials):
            d = rng.normal(size=3)
            at_reg = {"C1": rng.normal(0, FLE_MM / np.sqrt(3), 3)}
            now = {"C1": bump * d / np.linalg.norm(d) + rng.normal(0, FLE_MM / np.sqrt(3), 3)}
            try:
                check_reference(at_reg, now, limit_mm)
                alarms.append(False)
            except SafetyCheckError:
                alarms.append(True)
        return float(np.mean(alarms))

    return row


def fault_rows() -> dict[str, Callable]:
    """Every registration and surveillance row: name -> ``row(rng, trials)`` (a rate), each
    through the product's own function (a test checks that every row calls it)."""
    rows = {
        "good: refused": _row_good,
        "good: a fiducial excluded": _row_good_excluded,
        "swapped names": _row_swapped,
        "mirrored set (reversed slice order)": _row_mirrored,
        "good coplanar set (plate at z = 0): refused by design": _row_coplanar(0.0),
        "good set 5 mm off its plane: refused": _row_coplanar(5.0),
    }
    for mm in (2.0, 4.0):
        rows[f"{mm:.0f} mm outlier (excluded by name, or refused)"] = _row_outlier(mm)
    for factor in (0.5, 1.25, 1.5, 2.0):
        for what in ("refused", "excluded", "named"):
            label = {
                "refused": "good set refused",
                "excluded": "a good fiducial excluded",
                "named": "stated FLE named implausible",
            }[what]
            rows[f"true FLE {factor:g}x the stated: {label}"] = _row_misstated(factor, what)
    rows["FLE 8x the stated"] = _row_misstated(8.0, "refused")
    for bump in (0.0, 0.5, 1.0, 2.0):
        rows[f"bumped reference {bump:.1f} mm"] = _row_bumped(bump)
    return rows


def registration_faults(rng, trials: int = TRIALS) -> dict[str, float]:
    return {name: row(rng, trials) for name, row in fault_rows().items()}


def tool_errors(rng, limit_mm: float = 0.75) -> tuple[dict[str, float], np.ndarray]:
    """Pivot accuracy over 200 pointers, and the tube check against a wrong calibration."""
    tip_errors, alarms = [], {"good": [], "1 mm": [], "1 deg": []}
    robot_geometry = np.array(ROBOT_MARKERS_MM)
    for _ in range(TRIALS):
        tracker = TrackerErrorModel.sample(rng)
        where = [*rng.uniform(-150, 150, 2), rng.uniform(1200, 1700)]
        T_rm = pose_to_matrix(np.array([*where, *rng.uniform(-0.5, 0.5, 2), rng.uniform(-3, 3)]))
        T_rmg = pose_to_matrix(np.array([-40.0, 10.0, 120.0, 0.1, -0.2, 0.3]))
        pivot = simulate_pivot(tracker, rng, T_rm[:3, 3] + rng.uniform(-60, 60, 3))
        tip_errors.append(np.linalg.norm(pivot.tip_mm - POINTER_TIP_MM))
        tube = simulate_tube(tracker, rng, T_rm, T_rmg, pivot.tip_mm)
        wrong = {
            "good": tube.T_robot_marker_guide,
            "1 mm": tube.T_robot_marker_guide @ pose_to_matrix(np.array([1.0, 0, 0, 0, 0, 0])),
            # 1 deg about a point 40 mm up the tube: the tip moves 0.7 mm sideways
            "1 deg": tube.T_robot_marker_guide
            @ pose_to_matrix(np.array([0, 0.7, 0, 0, 0, np.deg2rad(1.0)])),
        }
        # The check: the pointer slid down the real tube again, through the same tracker.
        pts, rms = [], []
        for depth in np.linspace(-40.0, 0.0, 6):
            T_tg = T_rm @ T_rmg
            R = T_tg[:3, :3] @ pose_to_matrix(np.array([0, 0, 0, -np.pi / 2, 0, 0]))[:3, :3]
            Tp = np.eye(4)
            Tp[:3, :3] = R
            Tp[:3, 3] = T_tg[:3, 3] + depth * T_tg[:3, 2] - R @ POINTER_TIP_MM
            pts.append(tracker.pose(Tp, POINTER_MARKERS_MM, rng, 10))
            rms.append(tracker.pose(T_rm, robot_geometry, rng, 10))
        for name, T in wrong.items():
            err = tube_check_error(pivot.tip_mm, np.array(pts), np.array(rms), T)
            alarms[name].append(err > limit_mm)
    res = {
        "tool calibration correct: tube check alarms": float(np.mean(alarms["good"])),
        "tool calibration 1 mm off": float(np.mean(alarms["1 mm"])),
        "tool calibration 1 deg off": float(np.mean(alarms["1 deg"])),
    }
    return res, np.array(tip_errors)


ROLL_TRIALS = 50


def tube_roll(rng, trials: int = ROLL_TRIALS) -> dict[str, tuple[float, float]]:
    """Guidance with a tube calibration whose roll about the tube nobody measured (a random
    roll, as ``calibrate-tool --tube`` without ``--design`` leaves it): the tube's entry offset
    and angle from the plan after the move and after one tracked correction, p95 over
    ``trials`` seeded placements, with the roll taken as the tool file says (before issue 19:
    ``robot.marker`` unknown) and from the robot's marker array (now). Noise-free tracking, so
    only the roll differs."""
    import dataclasses

    from navigation.live.guidance import command_for, goal_guide_ct
    from navigation.screws import Screw, Trajectory
    from phantoms.as_built import make_as_built
    from phantoms.surgical_scene import place_robot_over
    from robot.default import default_robot

    robot = default_robot()
    as_built = make_as_built(robot, 3)
    info = {"margins": {"grade": "A", "margin_mm": 1.2}}
    errors: dict[str, list] = {k: [] for k in ("file", "robot")}
    for _ in range(trials):
        entry = rng.uniform(-20, 20, 3)
        d = np.array([*rng.uniform(-0.3, 0.3, 2), -1.0])
        traj = Trajectory(
            "L3 left", entry, entry + 40.0 * d / np.linalg.norm(d), Screw(5, 40), info
        )
        T_ref_ct = pose_to_matrix(np.array([*rng.uniform(-50, 50, 3), *rng.uniform(-0.3, 0.3, 3)]))
        T_tracker_ref = pose_to_matrix(np.array([0, 0, 1400, *rng.uniform(-0.2, 0.2, 3)]))
        offset = np.concatenate([rng.normal(0, 5.0, 3), np.deg2rad(rng.normal(0, 4.0, 3))])
        start = goal_guide_ct(traj, 20.0) @ pose_to_matrix(offset)
        scene = place_robot_over(robot, as_built, start, T_tracker_ref, T_ref_ct)
        roll = rng.uniform(-np.pi, np.pi)
        c, s_ = np.cos(roll), np.sin(roll)
        T_rmg = scene.T_robot_marker_guide.copy()
        T_rmg[:3, :3] = T_rmg[:3, :3] @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
        for source, model in (("file", dataclasses.replace(robot, marker=None)), ("robot", robot)):
            q, stages = np.zeros(6), []
            for _step in range(2):  # the move, then one tracked correction
                seen = scene.tracked(q, rng)
                try:
                    q = command_for(model, q, seen, T_ref_ct, T_rmg, traj).q_mm
                except LimitError:  # the goal it computed lies beyond the robot's reach
                    stages += [(np.nan, np.nan)] * (2 - len(stages))
                    break
                T_ct_guide = scene.true_guide_ct(q, rng)
                tip, axis = T_ct_guide[:3, 3], T_ct_guide[:3, 2]
                offset_mm = float(np.linalg.norm(np.cross(traj.entry_ct - tip, axis)))
                angle = float(np.degrees(np.arccos(np.clip(axis @ traj.direction, -1, 1))))
                stages.append((offset_mm, angle))
            errors[source].append(stages)
    out = {}
    for source, values in errors.items():
        v = np.array(values)  # (trials, stage, [mm, deg]); NaN: refused by the limits
        for k, stage in enumerate(("after the move", "after the correction")):
            out[f"{source}: {stage}"] = (
                float(np.nanpercentile(v[:, k, 0], 95)),
                float(np.nanpercentile(v[:, k, 1], 95)),
                int(np.isnan(v[:, k, 0]).sum()),
            )
    return out


def run() -> dict[str, float]:
    rng = np.random.default_rng(2026)
    res = registration_faults(rng)
    tools, tips = tool_errors(rng)
    res |= tools
    res["pivot_tip_median_mm"] = float(np.median(tips))
    res["pivot_tip_p95_mm"] = float(np.percentile(tips, 95))
    rows = []
    for name, v in res.items():
        if name.startswith("pivot"):
            continue
        good = (
            name.startswith("good")
            or "correct" in name
            or "0.0 mm" in name
            or ("true FLE" in name and "named" not in name)
        )
        rows.append((name, f"{100 * v:.1f} %", "false alarms" if good else "detected", ""))
    rows.append(
        (
            "pivot calibration tip error, 200 simulated pointers",
            f"median {res['pivot_tip_median_mm']:.3f} mm, p95 {res['pivot_tip_p95_mm']:.3f} mm",
            "60 poses, Vega-class tracker",
            "",
        )
    )
    print_table(f"Safety: fault detection over {TRIALS} trials each (issue 10)", rows)
    roll = tube_roll(rng)
    print_table(
        f"Safety: a tube calibrated without its roll (random roll), p95 of {ROLL_TRIALS} "
        "placements (issue 19)",
        [
            (
                f"roll from the {'tool file (before)' if k.startswith('file') else 'robot (now)'}"
                f", {k.split(': ')[1]}",
                f"{mm:.2f} mm / {deg:.2f} deg",
                "entry offset / angle",
                f"{refused} refused by the limits",
            )
            for k, (mm, deg, refused) in roll.items()
        ],
    )
    res |= {f"roll {k}": v for k, v in roll.items()}
    return res


if __name__ == "__main__":
    run()
